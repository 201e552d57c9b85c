"""Library argument names as the command line spells them: the convention's flags, and the
rewriting of a library message's argument names into flags (`in_flags`).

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
