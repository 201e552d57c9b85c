"""The command line: `sysid-jax demo | simulate | fit | ports | record | validate | diagnose |
design | identifiability | export` (console script `sysid-jax`, `sysid_jax.cli:main`).

One module per command, each with `add(subparsers)` and `run(args) -> int`; only the standard
library is imported at module level. A command's `ValueError`/`OSError` is printed on one line
with status 2 (`--debug` adds the traceback); Ctrl-C is one line and status 130.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import warnings

from .common import PROG, WRITTEN, CliError, check_outputs, one_line, out_of_memory
from .flags import error_in_flags, in_flags
from .parser import build_parser, parse
from .pulse import heartbeat, log_compiles

__all__ = ["CliError", "build_parser", "main"]


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"{PROG}: warning: {in_flags(' '.join(str(message).split()))}", file=sys.stderr)


def _enable_x64() -> None:
    """float64, and JAX's persistent compilation cache (`cache_dir`): the second run of a
    command on a machine loads what the first compiled instead of compiling it again."""
    import jax

    jax.config.update("jax_enable_x64", True)
    use_compilation_cache()


def use_compilation_cache() -> bool:
    """Point JAX's persistent compilation cache at `cache_dir` (programs that took at least
    1 s to compile); False when it is off."""
    import jax

    where = cache_dir()
    if where is None:
        return False
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return True


def cache_dir():
    """Where the command line keeps JAX's compiled programs: `$SYSID_JAX_CACHE`, else
    `$XDG_CACHE_HOME/sysid_jax/jax` (default `~/.cache/sysid_jax/jax`); None when
    `SYSID_JAX_CACHE` is `off`."""
    import os
    from pathlib import Path

    env = os.environ.get("SYSID_JAX_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("off", "0", "no", "") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sysid_jax" / "jax"


def _interrupted_message() -> str:
    left = f"wrote only {', '.join(WRITTEN)}" if WRITTEN else "nothing written"
    return f"{PROG}: interrupted; {left}"


def _exit_now(signum, frame) -> None:
    """Ctrl-C during computation: one line, status 130, at once. A KeyboardInterrupt would
    be raised wherever Python happens to be, and JAX runs Python callbacks (its garbage
    collection hook) that swallow it, so the work would go on; tearing the interpreter down
    under XLA's threads can also crash. Outputs are written atomically, so none is half
    written: only the temporary files of writes in progress are removed."""
    files = sys.modules.get("sysid_jax._data.files")
    if files is not None:
        files.discard_pending()
    print(_interrupted_message(), file=sys.stderr, flush=True)
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    os._exit(130)


@contextlib.contextmanager
def _ctrl_c_exits(command: str, debug: bool):
    """`_exit_now` on SIGINT while a computing command runs (not `record`, which zeroes the
    motor on KeyboardInterrupt, nor with `--debug`); the previous handler afterwards."""
    if command in ("record", "ports") or debug:
        yield
        return
    try:
        previous = signal.signal(signal.SIGINT, _exit_now)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def main(argv: list[str] | None = None) -> int:
    """Run the command line with `argv` (default `sys.argv[1:]`).

    **Arguments:**

    - `argv`: the arguments after the program name.

    **Returns:** the exit status: 0, 2 for a failure (one line on stderr), 130 for Ctrl-C.
    """
    args = parse(argv)
    WRITTEN.clear()
    try:
        check_outputs(args)  # before any work: a bad path costs no minutes
    except CliError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    # Progress goes to a terminal by default; --progress sends it to a log too.
    args.show_progress = not args.quiet and (args.progress or sys.stderr.isatty())
    if args.show_progress and args.command not in ("ports", "record"):
        print(f"{PROG} {args.command}: starting (loading JAX; the first run also compiles)",
              file=sys.stderr, flush=True)
    beat = args.show_progress and args.command not in ("ports", "record")
    try:
        with warnings.catch_warnings(), _ctrl_c_exits(args.command, args.debug), \
                heartbeat(f"{PROG} {args.command}", beat):
            if not args.debug:
                warnings.showwarning = _show_warning
            _enable_x64()
            if beat:
                log_compiles()
            return int(args.func(args) or 0)
    except (ValueError, OSError) as e:
        _traceback(args.debug)
        print(f"{PROG}: error: {error_in_flags(e, one_line(e))}", file=sys.stderr)
        return 2
    except Exception as e:  # out of memory outside a fit (`fit` says more: fit_failures)
        if not out_of_memory(e):
            raise
        _traceback(args.debug)
        print(f"{PROG}: error: out of memory ({type(e).__name__}): give fewer or shorter "
              "files", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _traceback(args.debug)
        # Outputs are written at the end (JSON and trajectories atomically), so an interrupt
        # during the work leaves none.
        print(_interrupted_message(), file=sys.stderr)
        return 130


def _traceback(debug: bool) -> None:
    """With `--debug`, the traceback of the exception being handled, before its one line
    (the exit status does not change)."""
    if debug:
        import traceback

        traceback.print_exc(file=sys.stderr)
