"""What a check found, as data: a cause's text and the settings it suggests.

A layer below the command line says what to change in the library's own argument names
(`Setting("arm_sign", -1)`), never in flags. `Cause` keeps the text and the settings apart, so
that each caller spells the settings its own way: `str(cause)` in Python words
(`` `arm_sign=-1` ``), and `sysid_jax.cli.flags` as the command line's flags.
"""

from __future__ import annotations

import string
from collections.abc import Callable, Sequence

import equinox as eqx

#: The library call each `Setting("command", ...)` names, in Python words.
CALLS = {"diagnose": "diagnose", "fit": "fit_energy"}
#: The fit each `Setting("method", ...)` names, in Python words.
METHODS = {"energy": "fit_energy", "shooting": "fit_shooting"}


class Setting(eqx.Module):
    """One library argument and the value suggested for it.

    - `argument`: the library's name for it (`"arm_sign"`, `"pendulum_zero"`, `"columns"`,
      `"method"`, `"effects"`), or `"command"`, whose `value` names a call (`"diagnose"`).
    - `value`: the suggested value; None where the advice is the argument itself (check it,
      or try its other value).
    - `function`: the library function that takes `argument` (`"read_trajectory"`), if one.
    """

    argument: str
    value: object = None
    function: str | None = None


class Cause(eqx.Module):
    """A likely reason for what a check saw, with the settings that would address it.

    - `text`: the reason, with one `{}` per entry of `settings`, where that entry is said.
    - `settings`: per `{}`, the settings said together there (one call or one assignment).

    `str(cause)` says the settings in Python words; `render` takes another speller.
    """

    text: str
    settings: tuple[tuple[Setting, ...], ...] = ()

    def __check_init__(self):
        fields = sum(f is not None for _, f, _, _ in string.Formatter().parse(self.text))
        if fields != len(self.settings):
            raise ValueError(f"`text` has {fields} `{{}}` for {len(self.settings)} groups of "
                             f"`settings`: {self.text!r}.")

    def render(self, spell: Callable[[Sequence[Setting]], str]) -> str:
        """The text with each group of settings as `spell` says it."""
        return self.text.format(*(spell(group) for group in self.settings))

    def __str__(self) -> str:
        return self.render(python_words)


def cause(text: str, *settings: Setting | Sequence[Setting]) -> Cause:
    """A `Cause` whose `text` is literal apart from its `{}`s (braces of its own are kept),
    one per setting or group of settings."""
    groups = tuple((s,) if isinstance(s, Setting) else tuple(s) for s in settings)
    pieces = text.split("{}")
    safe = "{}".join(p.replace("{", "{{").replace("}", "}}") for p in pieces)
    return Cause(safe, groups)


def python_words(group: Sequence[Setting]) -> str:
    """A group of settings in Python words: `` `arm_sign=-1` of `read_trajectory` ``,
    `` `columns` ``, or a call
    (`` `fit_shooting` with the effects `input_delay` and `coulomb_arm` ``)."""
    values = {s.argument: s.value for s in group}
    if "command" in values or "method" in values:
        call = (METHODS[values["method"]] if "method" in values
                else CALLS[values["command"]])
        rest = [s for s in group if s.argument not in ("command", "method")]
        return f"`{call}`" + ("" if not rest else " with " + ", ".join(
            _python_setting(s) for s in rest))
    return ", ".join(_python_setting(s) for s in group)


def _python_setting(s: Setting) -> str:
    if s.argument == "effects" and s.value is not None:
        names = [f"`{n}`" for n in s.value]
        return ("the effect " if len(names) == 1 else "the effects ") + (
            names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1])
    said = f"`{s.argument}`" if s.value is None else f"`{s.argument}={_python_value(s.value)}`"
    return said if s.function is None else f"{said} of `{s.function}`"


def _python_value(value: object) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_python_value(k)}: {_python_value(v)}"
                               for k, v in value.items()) + "}"
    return repr(value)
