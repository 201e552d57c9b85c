"""The diagnosis's settings (`EffectSearch`, passed to `diagnose` as `search=`): which effects
are tried, how the data are split and judged. Final; it checks its values on construction, and
the defaults live here, once."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx

from .._model.effects import EFFECTS, Effect, get_effect, with_values


def _candidates(x: Sequence[str | Effect] | None) -> tuple[str | Effect, ...] | None:
    return None if x is None else tuple(x)


class EffectSearch(eqx.Module):
    """How `diagnose` searches for the unmodelled effect. Final.

    **Fields:**

    - `candidates`: effects to consider (names or `Effect` instances); None for every
      built-in one (`sysid_jax.effects.EFFECTS`).
    - `holdout`: fraction held out in time when there is one experiment.
    - `horizon`, `observe`: k-step prediction horizon and state-estimation window [s].
    - `alpha`, `min_reduction`, `min_param_z`, `group_z`: the evidence thresholds
      (docs/design/judging.md, diagnose step 5).
    - `max_effects`: most effects forward selection adds.
    - `screen_top`: how many candidates, by score, are refitted in the first round (one fewer
      in later rounds, at least one).
    - `discover_top`: how many feature families, by score, are refitted per discovery pass.
    - `segment`: the shooting fits' segment length [s], or "auto" (`fit_shooting`'s: the
      nominal fit is the one `fit_shooting` makes by default).
    """

    candidates: tuple[str | Effect, ...] | None = eqx.field(default=None, converter=_candidates)
    holdout: float = eqx.field(static=True, default=1 / 3)
    horizon: float = eqx.field(static=True, default=0.2)
    observe: float = eqx.field(static=True, default=0.05)
    alpha: float = eqx.field(static=True, default=0.05)
    min_reduction: float = eqx.field(static=True, default=0.1)
    min_param_z: float = eqx.field(static=True, default=3.0)
    group_z: float = eqx.field(static=True, default=2.0)
    max_effects: int = eqx.field(static=True, default=3)
    screen_top: int = eqx.field(static=True, default=3)
    discover_top: int = eqx.field(static=True, default=3)
    segment: float | str = eqx.field(static=True, default="auto")

    def __check_init__(self):
        if not 0 < self.holdout < 1:
            raise ValueError(f"`holdout` must be between 0 and 1, got {self.holdout}.")
        self.effects()  # unknown, empty or repeated candidates raise here

    def effects(self) -> tuple[Effect, ...]:
        """The candidate effects at zero parameters (whatever an instance carries): together
        the union model, whose nominal model is the union at zero and from which each
        candidate's fit starts."""
        cands = [with_values(e, [0.0] * len(e.param_names)) for e in
                 map(get_effect, self.candidates if self.candidates is not None else EFFECTS)]
        if not cands:
            raise ValueError("`candidates` is empty: give at least one effect to test.")
        names = [c.name for c in cands]
        if len(set(names)) != len(names):
            raise ValueError(f"`candidates` names repeat: {names}.")
        return tuple(cands)


__all__ = ["EffectSearch"]
