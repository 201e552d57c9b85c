"""The parser: one subparser per command module (`COMMANDS`), the global flags on either
side of the command's name, and errors with the command's usage and the closest flag.

Standard library only (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import argparse

from . import (
    demo,
    design,
    diagnose,
    export,
    fit,
    identifiability,
    ports,
    record,
    simulate,
    validate,
)
from .common import PROG

#: One module per subcommand, in the order `--help` lists them.
COMMANDS = (demo, simulate, fit, ports, record, validate, diagnose, design, identifiability,
            export)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sysid_jax")
    except PackageNotFoundError:  # running from a source tree
        return "0.0.0"


#: The flags every command takes, before or after its name: (flag, help).
GLOBAL_FLAGS = (
    ("--debug", "show the full traceback on errors (the exit status stays the same)"),
    ("--quiet", "no progress on stderr (errors and warnings still show)"),
    ("--progress", "progress on stderr even when it is not a terminal (a log, a pipe)"),
    ("--mkdir", "create the folders of output files that do not exist yet"),
)

EPILOG = ("exit status: 0 done, 2 a usage or data error (one line on stderr), 130 "
          "interrupted (Ctrl-C); the same with --debug.")


class _Parser(argparse.ArgumentParser):
    """An `ArgumentParser` whose "unrecognized arguments" error names the closest flag."""

    def error(self, message: str):
        if message.startswith("unrecognized arguments:"):
            message = near_misses(self, message)
        super().error(message)


def near_misses(parser: argparse.ArgumentParser, message: str) -> str:
    """`message` ("unrecognized arguments: ...") with "did you mean --X?" for each unknown
    flag close to one of `parser`'s."""
    import difflib

    known = [s for a in parser._actions for s in a.option_strings if s.startswith("--")]
    hints = []
    for word in message.split(":", 1)[1].split():
        flag = word.split("=", 1)[0]
        close = difflib.get_close_matches(flag, known, n=1, cutoff=0.7) if \
            flag.startswith("--") else []
        if close:
            hints.append((flag, close[0]))
    if len(hints) == 1:
        return f"{message} (did you mean {hints[0][1]}?)"
    return message if not hints else \
        f"{message} (did you mean {', '.join(f'{b} for {a}' for a, b in hints)}?)"


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (standard library only: no JAX is imported)."""
    parser = _Parser(
        prog=PROG,
        description="Identify the physics of a motor-driven Furuta pendulum from data.",
        epilog=EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    for flag, text in GLOBAL_FLAGS:
        parser.add_argument(flag, action="store_true", help=text)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                       parser_class=_Parser)
    for command in COMMANDS:
        command.add(subparsers)
    for sub in subparsers.choices.values():  # also after the command's name, listed there
        group = sub.add_argument_group("global options (also before the command)")
        for flag, text in GLOBAL_FLAGS:
            group.add_argument(flag, action="store_true", default=argparse.SUPPRESS,
                               help=text)
        sub.epilog = sub.epilog or EPILOG
    parser.subcommands = subparsers.choices
    return parser


def parse(argv: list[str] | None) -> argparse.Namespace:
    """`argv` parsed; an error in a command's flags shows that command's usage."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        parser.subcommands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    return args
