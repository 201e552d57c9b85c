"""The shooting fit's settings: one configured object, passed as `fit_shooting(data,
solver=MultipleShooting(...))`, as `optx.LevenbergMarquardt(rtol, atol)` configures a solve.

The defaults live here, once. Fields are checked when the object is built.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx

from ..._model.model import FurutaParams, Model
from ..._signals.velocity import DEFAULT_VELOCITY, AbstractVelocitySetting, as_setting
from .sharding import as_devices

#: The share of each experiment the fit keeps out by default.
HOLDOUT = 0.15
#: The objectives the fit knows.
OBJECTIVES = ("auto", "linked", "prediction")


class MultipleShooting(eqx.Module):
    """How `fit_shooting` fits: segments, solver tolerances, stages, objective, prior, delay.
    Final.

    **Fields:**

    - `segment`: segment length [s]; "auto" (at most 0.25 s and at least 16 samples, shorter
      where the model amplifies errors by more than e: the pendulum near upright; tried once
      more on segments of 0.1 s when the fit on those fails, except with `active`); None fits
      each experiment by single shooting.
    - `continuity_weight`: weight of the continuity defects, relative to one segment's worth
      of angle residuals (larger enforces continuity more tightly).
    - `rtol`, `atol`: the solve has stalled when an accepted step lowers the cost by less
      than `rtol` relative and moves no parameter by more than `atol` relative (the delay by
      `atol` samples, an effect parameter by `atol` of its scale).
    - `max_steps`: Levenberg-Marquardt steps per stage.
    - `warmup`: (segment length [s], segments per experiment) of a first fit on short
      unlinked segments that brings a poor start near the optimum; None to skip.
    - `restarts`: how often a solve that stops away from a stationary point is restarted.
    - `substeps`: solver steps per sample interval (default `substeps_for(dt)`).
    - `objective`: "linked" (multiple shooting), "prediction" (unlinked segments, each from
      its own fitted state) or "auto" (linked, else the prediction error where linking does
      not reach a stationary point; `fit.objective` says which).
    - `weak_threshold`: relative singular value below which a direction counts as
      undetermined (infinite standard deviation, a warning).
    - `hac_lags`: bandwidth [samples] of the Newey-West correction in `covariance_hac`.
    - `velocity`: estimator of the initial segment velocities: a method name or a
      `VelocitySetting` (or the `VelocityChoice` of `choose_velocity`), as `fit_energy` takes
      it.
    - `holdout`: the share of each experiment kept out of the fit, in windows of 0.25 s,
      that the result must predict no worse than its start (0: none).
    - `prior`, `prior_spread`: a log-normal prior on the six parameters, centred on `prior`
      (`FurutaParams`, a `Model` or a fit), standard deviation `prior_spread` in log units.
    - `delay`: input delay [s] to start from (default: the start's, else 0).
    - `estimate_delay`: estimate the delay, within [0, `max_delay`].
    - `max_delay`: the largest delay supported [s].
    - `active`: names of the effect parameters (and "input_delay") to estimate, the others
      held; unlike `fixed`, changing it reuses the compiled solver. Default (None): all.
    - `throw`: raise `ConvergenceError` when the fit fails (else return its result code).
    - `allow_unphysical`: keep a result no real rig can have (labelled `fit.physical`
      False) instead of raising `UnphysicalFitError`. Implied by `throw=False`.
    - `devices`: where the segments are simulated and linearised: None (the default device),
      "all" (`jax.devices()`: every process's after `jax.distributed.initialize`) or a
      sequence of jax devices. With several, the segments are split evenly over them (padded
      with empty ones to a multiple of their number) and XLA sums the parameter-sized parts
      of each step over the devices; the result is the one-device fit's up to the order of
      those sums (round-off).
    """

    segment: float | str | None = "auto"
    continuity_weight: float = 10.0
    rtol: float = 1e-8
    atol: float = 1e-6
    max_steps: int = 100
    warmup: tuple[float, int] | None = (0.1, 25)
    restarts: int = 2
    substeps: int | None = None
    objective: str = "auto"
    weak_threshold: float = 1e6
    hac_lags: int = 20
    velocity: AbstractVelocitySetting | str = eqx.field(default=DEFAULT_VELOCITY,
                                                        converter=as_setting)
    holdout: float = HOLDOUT
    prior: FurutaParams | Model | None = None
    prior_spread: float = 0.5
    delay: float | None = None
    estimate_delay: bool = False
    max_delay: float = 0.05
    active: Sequence[str] | None = None
    throw: bool = True
    allow_unphysical: bool = False
    devices: str | tuple | None = eqx.field(default=None, static=True, converter=as_devices)

    def __check_init__(self):
        segment = self.segment
        if segment is not None and segment != "auto" and not (
                isinstance(segment, int | float) and segment > 0):
            raise ValueError(
                f"`segment` must be a positive length in seconds, 'auto' or None, got "
                f"{segment!r}.")
        if not self.max_steps >= 1:
            raise ValueError(f"`max_steps` must be at least 1, got {self.max_steps}.")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"`objective` must be 'auto', 'linked' or 'prediction', got "
                             f"{self.objective!r}.")
        if not 0 <= self.holdout < 0.5:
            raise ValueError(f"`holdout` must be in [0, 0.5), got {self.holdout}.")
        if not self.prior_spread > 0:
            raise ValueError(f"`prior_spread` must be positive, got {self.prior_spread}.")


__all__ = ["MultipleShooting", "HOLDOUT"]
