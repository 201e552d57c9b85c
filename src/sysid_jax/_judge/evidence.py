"""The diagnosis's evidence: how a model is refitted on the fitting part and judged on the
held-out windows (docs/design/judging.md, diagnose steps 3-5), shared by the selection of library
effects (`selection`) and the dictionary search (`discover`).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import numpy as np

from .._estimate.covariance import newey_west
from .._estimate.shooting import MultipleShooting, ShootingFit, fit_shooting
from .._model.advice import Cause, cause
from .._model.effects import Effect
from .._model.model import PARAM_NAMES, Model
from .._model.trajectory import Trajectory
from .._simulate.predict import Windows, kstep_errors, nrmse
from .findings import READ_CONTINUOUS, Finding

JOINTS = ("arm", "pendulum")

#: Largest input delay the fits support [s]; sets the windows' input margin.
MAX_DELAY = 0.05

#: Physical bounds of the library effects' parameters: (effect, parameter) that no rig has
#: negative, with what a negative estimate suggests instead.
BOUNDS: dict[tuple[str, str], Cause] = {
    ("input_delay", "input_delay"): cause(
        "no rig has a negative delay: an input that is continuous between samples read as "
        "held ({}), or the input column logged a sample late", READ_CONTINUOUS),
    ("coulomb_arm", "friction_arm"): cause(
        "negative friction adds energy: the arm damping is overestimated (a friction the "
        "linear damping absorbs), or the input's or the arm's sign is flipped"),
    ("coulomb_pendulum", "friction_pendulum"): cause(
        "negative friction adds energy: the pendulum damping is overestimated, or the "
        "pendulum's sign is flipped"),
    ("deadzone", "deadzone"): cause(
        "a negative deadzone is a motor that does more than the model at small voltages: "
        "look for a saturation at large ones (the dictionary's), or an input scale error"),
}


@dataclass(frozen=True)
class Bench:
    """The held-out prediction windows and how a model is scored on them.

    **Fields:**

    - `windows`: k-step prediction windows on the held-out part.
    - `zoh`: whether the input is held between samples.
    - `dt`: sample interval [s]; `margin`: input samples kept before each window.
    - `horizon`, `observe`: prediction horizon and state-estimation window [s].
    """

    windows: Windows
    zoh: bool
    dt: float
    margin: int
    horizon: float
    observe: float

    def errors(self, model: Model) -> np.ndarray:
        """k-step errors [rad] of `model` on the windows, (windows, horizon, 2)."""
        return kstep_errors(model, self.windows, zoh=self.zoh)

    def nrmse(self, err: np.ndarray) -> dict[str, float]:
        """Per-joint NRMSE of the errors `err`."""
        return dict(zip(JOINTS, map(float, nrmse(err, self.windows))))


@dataclass(frozen=True)
class Criteria:
    """The evidence thresholds (docs/design/judging.md, diagnose step 5) and the noise floor
    they judge against.

    `z_critical` is the one-sided normal quantile of `alpha` over the number of candidates;
    `floor` the k-step MSE [rad^2] a perfect model would leave (`diagnose._noise_floor`).
    """

    alpha: float
    z_critical: float
    min_reduction: float
    min_param_z: float
    group_z: float
    floor: float

    def reduction(self, before: float, after: float) -> float:
        """Fraction of the gap (the k-step MSE above the noise floor) that is removed."""
        excess = before - self.floor
        if excess <= 0.05 * self.floor:  # nothing above noise to explain
            return 0.0
        return float(1.0 - max(after - self.floor, 0.0) / excess)


@dataclass(frozen=True)
class Refit:
    """Shooting fits of the union model on the fitting part (one compiled solver for all),
    with `fit_shooting`'s own settings: the diagnosis's nominal fit is `fit`'s."""

    data: list[Trajectory]
    effects: tuple[Effect, ...]
    segment: float | str

    def __call__(self, active: list[str], start: Model | ShootingFit | None, **settings
                 ) -> ShootingFit:
        """The fit with `active` estimated, from `start`; `settings`: other fields of its
        `MultipleShooting`."""
        solver = MultipleShooting(active=active, segment=self.segment, max_delay=MAX_DELAY,
                                  throw=False, **settings)
        return fit_shooting(self.data, start, solver=solver, effects=self.effects)

    def retried(self, active: list[str], start: Model, base: ShootingFit
                ) -> tuple[ShootingFit, bool]:
        """A refit from `start` without warm-up; one that does not converge is tried once
        more from the segment states of the fit `base` (the model it extends), with twice
        the steps. Returns the fit and whether it was retried."""
        fit = self(active, start, warmup=None)
        if fit.converged:
            return fit, False
        continued = eqx.tree_at(lambda f: f.model, base, start)  # start, on base's states
        again = self(active, continued, max_steps=200)
        return (again if again.converged or again.cost <= fit.cost else fit), True


@dataclass(frozen=True)
class Base:
    """A model the candidates are tried on top of: its fit, its held-out k-step errors [rad]
    and the names it estimates besides the six parameters."""

    fit: ShootingFit
    err: np.ndarray
    active: list[str]

    @property
    def mse(self) -> np.ndarray:
        """Mean square k-step error per window [rad^2]."""
        return np.mean(self.err**2, axis=(1, 2))


@dataclass(frozen=True)
class Verdict:
    """How a refit compares with the model it extends, on the held-out windows.

    **Fields:**

    - `err`, `mse`: the refit's k-step errors [rad] and their mean square per window.
    - `reduction`: fraction of the base's gap above the noise floor removed; `mse_reduction`:
      fraction of the held-out MSE removed.
    - `z`: HAC z score of the mean per-window log ratio of the MSEs (base / refit).
    """

    err: np.ndarray
    mse: np.ndarray
    reduction: float
    mse_reduction: float
    z: float

    def beyond_chance(self, criteria: Criteria) -> bool:
        """The held-out part of the evidence: z above the critical value and the MSE down by
        at least `min_reduction`."""
        return self.z > criteria.z_critical and self.mse_reduction >= criteria.min_reduction


def compare(model: Model, base: Base, bench: Bench, criteria: Criteria) -> Verdict:
    """`model` (a refit of `base` with more freed) against `base` on the held-out windows."""
    err = bench.errors(model)
    m = np.mean(err**2, axis=(1, 2))
    m_base = base.mse
    # Per-window log ratio: the windows' errors differ by orders of magnitude (a swing
    # through upright against a slow stretch), the ratio much less, so the test is
    # not carried by a few windows.
    return Verdict(err=err, mse=m,
                   reduction=criteria.reduction(float(m_base.mean()), float(m.mean())),
                   mse_reduction=float(1.0 - m.sum() / m_base.sum()),
                   z=hac_z(np.log(m_base / m)))


def hac_z(d: np.ndarray, lags: int = 4) -> float:
    """Mean of `d` over its Newey-West standard error (Bartlett weights)."""
    d = np.asarray(d, dtype=float)
    n = d.size
    var = float(newey_west((d - d.mean())[None, :, None], lags)[0, 0]) / n
    se = np.sqrt(max(var, 1e-300) / n)
    return float(d.mean() / se)


def shift(fit, reference) -> dict:
    """Relative change of each of the six parameters from `reference` to `fit`."""
    return {n: float(a / b - 1) for n, a, b in
            zip(PARAM_NAMES, np.asarray(fit.params.to_vector()),
                np.asarray(reference.params.to_vector()), strict=True)}


def active_names(effect: Effect) -> list[str]:
    """The names a fit frees for `effect` (the delay for the input-delay marker)."""
    return ["input_delay"] if effect.shifts_input else list(effect.param_names)


def effect_params(fit: ShootingFit, effect: Effect) -> dict:
    """`{parameter: {"value", "std"}}` of `effect` in a fit of the union model (the delay for
    the input-delay marker); std is the HAC one, None where undetermined."""
    model = fit.model
    # fit.names: the six parameters, "input_delay", then each effect's parameters in
    # model.effects order; keyed by (effect, parameter) since two effects may share a name.
    keys = [("input_delay", "input_delay")] + [(e.name, n) for e in model.effects
                                               for n in e.param_names]
    if [k[1] for k in keys] != list(fit.names[6:]):
        raise ValueError(f"the fit's `names` {list(fit.names[6:])} do not follow its model's "
                         f"effects {[k[1] for k in keys]}.")
    std = dict(zip(keys, np.asarray(fit.std_hac)[6:], strict=True))
    if effect.shifts_input:
        values = {"input_delay": float(model.delay)}
    else:
        values = next(e for e in model.effects if e.name == effect.name).values()
    out = {}
    for n, value in values.items():
        s = float(std[("input_delay" if effect.shifts_input else effect.name, n)])
        out[n] = {"value": value, "std": s if np.isfinite(s) else None}
    return out


def out_of_bounds(effect: Effect, params: dict) -> Finding | None:
    """The "out_of_bounds" finding of a negative estimate of a bounded parameter, with what it
    suggests (`BOUNDS`); None when every parameter of `effect` is within its bounds."""
    for n, p in params.items():
        why = BOUNDS.get((effect.name, n))
        if why is not None and p["value"] < 0:
            return Finding("out_of_bounds", effect.name,
                           {"parameter": n, "value": p["value"], "reason": why},
                           why.settings[0][0] if why.settings else None)
    return None


def param_z(params: dict) -> float:
    """The largest |value| / std of a candidate's parameters (0 where undetermined)."""
    return max(((abs(p["value"]) / p["std"]) if p["std"] else 0.0) for p in params.values())


__all__ = ["Bench", "Criteria", "Refit", "Base", "Verdict", "compare", "hac_z", "shift",
           "active_names", "effect_params", "out_of_bounds", "param_z", "BOUNDS",
           "MAX_DELAY", "JOINTS"]
