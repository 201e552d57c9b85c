"""The shooting fit's result: `ShootingFit`, its outcomes (`RESULTS`) and the sentence that
says why a fit failed."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..._model.effects import Effect
from ..._model.model import PARAM_NAMES, FurutaParams, Model
from .. import lm as lm
from ..result import Fit, std_of
from ..unknowns import DELAY
from .layout import Layout

#: Names of the quantities the shooting fit can estimate besides effects (the six parameters
#: and the delay).
SHOOTING_NAMES: tuple[str, ...] = (*PARAM_NAMES, DELAY)


class RESULTS(lm.RESULTS):  # pyright: ignore
    """How a shooting fit ended (`ShootingFit.result`; `RESULTS[item]` says it in words): the
    solver's outcomes (`lm.RESULTS`) and two that the fit adds."""

    worse_than_start = "the result predicts the held-out windows worse than its start does"
    diverged = ("a parameter ran away from its start by more than a factor e^10 (a damping "
                "only upwards): the model does not describe these data, or they do not "
                "determine it")


#: The outcomes by their code, the integer `ShootingFit.details()["result"]` (the fit's
#: JSON) gives.
CODES: tuple[RESULTS, ...] = (RESULTS.successful, RESULTS.max_steps_reached,
                              RESULTS.stagnation, RESULTS.nonfinite,
                              RESULTS.worse_than_start, RESULTS.diverged)


def code_of(result: RESULTS) -> int:
    """The code of an outcome (its index in `CODES`)."""
    return next(k for k, item in enumerate(CODES) if bool(item == result))


def as_result(result: RESULTS | lm.RESULTS | int) -> RESULTS:
    """A fit's outcome from a `RESULTS` item, the solver's (`lm.RESULTS`) or a code."""
    if isinstance(result, RESULTS):
        return result
    if isinstance(result, lm.RESULTS):
        return RESULTS.promote(result)
    if isinstance(result, int) and 0 <= result < len(CODES):
        return CODES[result]
    raise TypeError(f"`result` must be a `RESULTS` item or a code 0..{len(CODES) - 1}, got "
                    f"{result!r}.")


class ConvergenceError(RuntimeError):
    """The shooting fit's solver did not converge. `fit` is the result it reached."""

    def __init__(self, message: str, fit=None):
        super().__init__(message)
        self.fit = fit


class ShootingFit(Fit):
    """Result of `fit_shooting` (the `Fit` protocol). Final.

    **Fields:**

    - `model`: the identified `Model` (parameters, delay, effects with their parameters).
    - `covariance`: `Float[np.ndarray, "names names"]`, covariance of the quantities in
      `names` (the six parameters, the delay, the effects' parameters), marginalised over the
      segment initial states (with the prior's information, when there is one); zero rows for
      held quantities, infinite diagonal for combinations the data cannot determine.
    - `covariance_hac`: the same with a Newey-West (Bartlett) correction for serially
      correlated angle residuals (quantisation error is correlated when the rig moves slowly).
    - `std_kind`: which of the two `std` reports: "hac" where the residuals fail a test of
      whiteness (`covariance.white`), else "iid" (the two then agree, and "iid" is the more
      precise estimate of the same thing).
    - `segment_states`: (segments, 4) fitted initial states, all experiments concatenated.
    - `cost`, `residual_rms` (angles [rad]), `continuity_rms` (largest defect, scaled units).
    - `n_steps`, `result` (a `RESULTS` item: `RESULTS.successful`, or why not; a code of
      `CODES` is converted), `message` (`RESULTS[result]`, with the details).
    - `estimated`: names of the estimated quantities; `weak`: descriptions of the combinations
      that the data cannot determine (empty when all are determined).
    - `names`: names of every covariance row.
    - `barely`: names of the parameters the data barely determine (their whole effect on the
      angles is below the residuals' RMS; `covariance.BARELY`): their standard
      deviations are widened to a factor e.
    - `objective`: "linked" (multiple shooting, continuity enforced) or "prediction error"
      (unlinked segments, each from its own fitted state).
    - `stationarity`: the cost reduction a Gauss-Newton step would still promise, in units of
      one angle residual's variance (a stationary point has next to none).
    - `held_out`: the 0.2 s-ahead prediction of the windows the fit kept out, from its start
      and from its result (`{"windows", "start": {...}, "result": {...}}`, NRMSE per joint
      and their sum of squares `score`); empty when the data are too short to keep any out.
    - `start`: where the start came from ("given", "energy fit", "equations of motion").
    - `prior`: the prior on the parameters (`{"center": {...}, "spread": ...}`), or None.
    - `notes`: sentences about the result (a bound pressed, the objective changed).
    - `layout`: the segments and held-out windows (`Layout`).
    """

    model: Model
    covariance: Float[np.ndarray, "names names"] = eqx.field(converter=np.asarray)
    covariance_hac: Float[np.ndarray, "names names"] = eqx.field(converter=np.asarray)
    segment_states: Float[Array, "segments 4"]
    cost: Float[Array, ""]
    residual_rms: Float[Array, ""]
    continuity_rms: Float[Array, ""]
    n_steps: int = eqx.field(static=True)
    result: RESULTS = eqx.field(converter=as_result)
    message: str = eqx.field(static=True)
    estimated: tuple[str, ...] = eqx.field(static=True)
    weak: tuple[str, ...] = eqx.field(static=True)
    segment_samples: int = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True, default=SHOOTING_NAMES)
    barely: tuple[str, ...] = eqx.field(static=True, default=())
    objective: str = eqx.field(static=True, default="linked")
    stationarity: float = eqx.field(static=True, default=0.0)
    held_out: dict = eqx.field(static=True, default_factory=dict)
    start: str = eqx.field(static=True, default="given")
    prior: dict | None = eqx.field(static=True, default=None)
    notes: tuple[str, ...] = eqx.field(static=True, default=())
    std_kind: str = eqx.field(static=True, default="iid")
    layout: Layout | None = eqx.field(static=True, default=None)
    method: ClassVar[str] = "shooting"

    @property
    def params(self) -> FurutaParams:
        return self.model.params

    @property
    def delay(self) -> Float[Array, ""]:
        return self.model.delay

    @property
    def effects(self) -> tuple[Effect, ...]:
        return self.model.effects

    @property
    def effect_params(self) -> Float[Array, " k"]:
        """The effects' parameters, in the order of `names[7:]`."""
        leaves = [getattr(e, n) for e in self.model.effects for n in e.param_names]
        return jnp.stack(leaves) if leaves else jnp.zeros(0)

    @property
    def converged(self) -> bool:
        return bool(self.result == RESULTS.successful)

    @property
    def theta(self) -> Float[Array, " 6"]:
        return self.params.to_vector()

    @property
    def std_iid(self) -> Float[np.ndarray, " names"]:
        """From `covariance`: residuals taken as independent."""
        return std_of(self.covariance)

    @property
    def std_hac(self) -> Float[np.ndarray, " names"]:
        """From `covariance_hac`: serially correlated residuals allowed for."""
        return std_of(self.covariance_hac)

    @property
    def reported_covariance(self) -> Float[np.ndarray, "names names"]:
        """`covariance_hac` or `covariance`, by `std_kind`: `std` is its diagonal's root."""
        return np.asarray(self.covariance_hac if self.std_kind == "hac" else self.covariance,
                          dtype=float)

    @property
    def std_label(self) -> str:
        return f"std ({'HAC' if self.std_kind == 'hac' else 'white residuals'})"

    def details(self) -> dict:
        """The solver's outcome, residuals, both stds by name (`std` is `std_kind`'s), what
        was estimated."""
        fin = lambda x: [float(v) if np.isfinite(v) else None for v in np.asarray(x)]  # noqa: E731
        out = {
            "result": code_of(self.result),
            "message": self.message,
            "n_steps": self.n_steps,
            "cost": float(self.cost),
            "residual_rms": float(self.residual_rms),
            "continuity_rms": float(self.continuity_rms),
            "estimated": list(self.estimated),
            "std_kind": self.std_kind,
            "std_iid": dict(zip(self.names, fin(self.std_iid), strict=True)),
            "std_hac": dict(zip(self.names, fin(self.std_hac), strict=True)),
            "undetermined": list(self.weak),
            "barely_determined": list(self.barely),
            "segment_samples": self.segment_samples,
            "objective": self.objective,
            "stationarity": self.stationarity,
            "held_out": self.held_out,
            "start": self.start,
            "notes": list(self.notes),
        }
        if self.prior is not None:
            out["prior"] = self.prior
        return out


def why(reason: str, r_ang, w, where, names, log, z, steps) -> str:
    """Which segments fit worst and which quantity is least settled: one paragraph."""
    per = np.sqrt(np.sum(r_ang**2, axis=(1, 2)) / np.maximum(2 * w.sum(axis=1), 1))
    worst = np.argsort(-per)[:3]
    med = float(np.median(per))
    segs = ", ".join(f"experiment {where[i][0]} at {where[i][1]:.2f} s ({per[i]:.2g} rad)"
                     for i in worst)
    z = np.asarray(z)
    moved = ""
    if z.size:
        k = int(np.argmax(np.abs(z)))
        how = (f"x{float(np.exp(z[k])):.3g}" if log[k]
               else f"{float(z[k]):.3g} units of its scale")
        moved = f"; the quantity furthest from its start is {names[k]} ({how})"
    return (f"{reason} after {steps} steps. Worst-fitting segments: {segs} (median {med:.2g} "
            f"rad){moved}.")


__all__ = ["ShootingFit", "ConvergenceError", "SHOOTING_NAMES", "RESULTS", "CODES", "code_of",
           "as_result", "why"]
