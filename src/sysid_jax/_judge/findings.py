"""What the diagnosis found besides its verdict, as data: a cause, its evidence and, where one
helps, the setting to change (`sysid_jax._model.advice.Setting`). The words are the report's
(`sysid_jax._report.diagnosis_text`): the command line says a setting as a flag, Python as an
argument."""

from __future__ import annotations

import equinox as eqx

from .._model.advice import Setting

#: The causes a `Finding` names.
CAUSES = ("not_converged", "out_of_bounds", "replaced", "dropped", "continuous_input")


#: An input continuous between samples (a simulation, an analogue drive), read as held.
READ_CONTINUOUS = Setting("hold", "continuous", "read_trajectory")


class Finding(eqx.Module):
    """One thing the diagnosis found. Final.

    **Fields:**

    - `cause`: one of `CAUSES`:
      - "not_converged": the refit with `effect` did not converge, even retried (evidence:
        `message`, the solver's first words);
      - "out_of_bounds": `effect`'s estimate is outside its physical bound (evidence:
        `parameter`, `value`, and `reason`, a `sysid_jax._model.advice.Cause`: what a value
        there suggests, with the settings it names);
      - "replaced": `effect` was refitted as the simpler `instead`, once `after` was in the
        model;
      - "dropped": `effect` was dropped again once `after` was in the model;
      - "continuous_input": the input delay's estimate `delay` [s] is about minus half a
        sample `dt` [s]: a continuous input read as held.
    - `effect`: the effect it is about.
    - `evidence`: the numbers and names behind it (above).
    - `setting`: the setting it suggests, or None.
    """

    cause: str = eqx.field(static=True)
    effect: str = eqx.field(static=True)
    evidence: dict
    setting: Setting | None = None

    def __check_init__(self):
        if self.cause not in CAUSES:
            raise ValueError(f"`cause` must be one of {CAUSES}, got {self.cause!r}.")


def repairs(selection, criteria) -> list[Finding]:
    """What the selection could not judge or would not select: refits that did not converge
    after their retry, estimates outside their physical bounds that would otherwise improve
    the held-out error, effects the backward step dropped or simplified."""
    out, seen = [], set()
    for rnd in selection.rounds:
        for c in rnd.tests:
            if not c.refitted or c.name in seen:
                continue
            if not c.fit.converged:
                seen.add(c.name)
                out.append(Finding("not_converged", c.name,
                                   {"message": c.fit.message.split(":")[0]}))
            elif c.bound is not None and c.verdict.beyond_chance(criteria):
                seen.add(c.name)
                out.append(c.bound)
        for m in rnd.removals:
            if m.dropped and m.instead:
                out.append(Finding("replaced", m.name,
                                   {"instead": m.instead, "after": rnd.selected.name}))
            elif m.dropped:
                out.append(Finding("dropped", m.name, {"after": rnd.selected.name}))
    return out


def continuous_input(tests, dt: float, zoh: bool) -> Finding | None:
    """The finding when the input delay's estimate (among the first round's `tests`) sits
    near minus half a sample: the mark of an input that was continuous (linear between
    samples) but is read as held. None otherwise."""
    test = next((c for c in tests if c.name == "input_delay"), None)
    if test is None or not zoh:
        return None
    first = next(iter(test.params.values()), None)  # {"value": ..., "std": ...}
    delay = None if first is None else first["value"]
    if delay is None or not -0.75 * dt <= delay <= -0.25 * dt:
        return None
    return Finding("continuous_input", "input_delay", {"delay": delay, "dt": dt},
                   READ_CONTINUOUS)


__all__ = ["Finding", "CAUSES", "READ_CONTINUOUS", "repairs", "continuous_input"]
