"""Library argument names as the command line spells them: the convention's flags, the
settings of a library `Cause` as flags (`flag_words`, `cause_in_flags`), and the rewriting of
a library message's argument names into flags (`in_flags`).

Standard library only (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import re

#: The convention's parts and their flags.
CONVENTION_FLAGS = {"pendulum_zero": "--pendulum-zero", "arm_sign": "--arm-sign",
                    "pendulum_sign": "--pendulum-sign"}


# Library argument names as the command line spells them, for messages raised below it.
_FLAG_PATTERNS = (
    (re.compile(r"`columns=\{'(\w+)': '?([^'}]*)'?\}`"),
     lambda m: f"--columns {m[1]}={'NAME' if m[2].strip() == '...' else m[2]}"),
    (re.compile(r"`counts_per_rev=[^`]*`"), "--counts-per-rev N"),
    (re.compile(r"`check_units=False`"), "--no-unit-check"),
)
_FLAG_WORDS = (
    ("`time_unit='ms'`", "--time-unit ms"), ("`time_unit='us'`", "--time-unit us"),
    ("`check_units=False` to keep them", "--no-unit-check to keep them"),
    ("`degrees=True`", "--degrees"), ("`counts_per_rev=`", "--counts-per-rev"),
    ("`counts_per_rev`", "--counts-per-rev"), ("`columns`", "--columns"),
    ("`allow_unphysical=True`", "--allow-unphysical"), ("`pendulum_zero`", "--pendulum-zero"),
    ("`arm_sign`", "--arm-sign"), ("`pendulum_sign`", "--pendulum-sign"), ("`hold`", "--hold"),
    ("`fixed` names", "--fix names"), ("`fixed`", "--fix"), ("`start`", "--start"),
    ("`segment`", "--segment"), ("`max_steps`", "--max-steps"),
    ("`prior_spread`", "--prior-spread"), ("`prior`", "--prior"),
    ("hold='continuous'", "--hold continuous"),
)


def in_flags(message: str) -> str:
    """A library message with its argument names replaced by the command line's flags."""
    for python, flag in _FLAG_WORDS:
        message = message.replace(python, flag)
    for pattern, flag in _FLAG_PATTERNS:
        message = pattern.sub(flag, message)
    return message


#: The command-line words of a `Setting("command", ...)`.
COMMANDS = {"diagnose": "sysid-jax diagnose FILE", "fit": "fit"}


def flag_words(group) -> str:
    """A group of library `Setting`s (`sysid_jax._model.advice`) as the command line's words:
    `Setting("arm_sign", -1)` is `--arm-sign -1`, `Setting("pendulum_zero")` `--pendulum-zero`,
    the effect `input_delay` `--estimate-delay`. Duck-typed, so that this module needs no JAX."""
    words = []
    for s in group:
        arg, value = s.argument, s.value
        if arg == "command":
            words.append(COMMANDS[value])
            continue
        flag = CONVENTION_FLAGS.get(arg, "--" + arg.replace("_", "-"))
        if arg == "effects" and value is not None:
            if "input_delay" in value:
                words.append("--estimate-delay")
            value = [n for n in value if n != "input_delay"]
            if not value:
                continue
        if value is None or value is True:
            words.append(flag)
        elif isinstance(value, dict):
            words.append(f"{flag} " + ",".join(f"{k}={v}" for k, v in value.items()))
        elif isinstance(value, (list, tuple)):
            words.append(f"{flag} " + ",".join(str(v) for v in value))
        else:
            words.append(f"{flag} {value}")
    return " ".join(words)


def cause_in_flags(cause, quote: str = "`") -> str:
    """A library `Cause` with its settings said as flags, each group between `quote`s."""
    return cause.render(lambda group: quote + flag_words(group) + quote)


def plausibility_in_flags(report) -> str:
    """A `Plausibility`'s `describe()`, its causes' settings said as flags."""
    return report.describe(lambda group: "`" + flag_words(group) + "`")


def error_in_flags(exc: BaseException, line: str) -> str:
    """`line`, the one-line message of `exc` raised below the command line, as the command
    line says it: the settings of the `Cause` it carries (`ConventionError.cause`) or of its
    `Plausibility` (`UnphysicalFitError.plausibility`) as flags, other argument names by
    `in_flags`."""
    cause, report = getattr(exc, "cause", None), getattr(exc, "plausibility", None)
    pairs = []
    if cause is not None and hasattr(cause, "render"):
        pairs.append((str(cause), cause_in_flags(cause, quote="")))
    if report is not None and hasattr(report, "describe"):
        pairs.append((report.describe(), plausibility_in_flags(report)))
    for python, flags in pairs:
        line = line.replace(" ".join(python.split()), " ".join(flags.split()))
    return in_flags(line)
