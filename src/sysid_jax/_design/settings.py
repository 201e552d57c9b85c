"""The excitation design's settings: what the rig allows (`Limits`) and how the input is
designed (`InputDesign`, passed to `design_excitation` as `method=`). Both are final and
check their values on construction; the defaults live here, once."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import numpy as np

from .._signals.quantise import COUNTS_PER_REV
from .._signals.velocity import DEFAULT_VELOCITY, AbstractVelocitySetting, as_setting

#: The estimators a design can be for.
FITS = ("shooting", "energy")
#: The design criteria (docs/design/design-of-experiments.md, `sysid_jax._design.design`).
CRITERIA = ("worst", "A", "D")
#: Relative slack in the checks of the voltage and slew limits (rounding of the input).
_LIMIT_SLACK = 1e-9


def _names(x: str | Sequence[str]) -> tuple[str, ...]:
    return (x,) if isinstance(x, str) else tuple(x)


#: The six parameters' order (`sysid_jax.PARAM_NAMES`), by index of `Spread.scales`' columns.
_ARM_DAMPING, _PENDULUM_DAMPING, _SIX = 4, 5, 6


def _two_level(n: int) -> np.ndarray:
    """(runs, n) of +-1: an orthogonal two-level array (the columns of a Sylvester Hadamard
    matrix after the first), the fewest runs (a power of two above n) whose columns are
    balanced and pairwise orthogonal."""
    from scipy.linalg import hadamard

    runs = 2 ** math.ceil(math.log2(n + 1))
    return hadamard(runs)[:, 1:n + 1].astype(float)


def _rows(x) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(np.asarray(x, float)))


class Spread(eqx.Module):
    """The models a design must serve when the rig's parameters are not known well: each a
    factor on each of the nominal model's six parameters. Final.

    The robust criterion is the mean over the members of each one's criterion (log 1 / std),
    and every limit must hold for every member (docs/design/design-of-experiments.md).

    **Fields:**

    - `scales`: one row per member, six factors on the parameters (`sysid_jax.PARAM_NAMES`'
      order); the first row is the nominal model (all ones).
    - `source`: what the spread stands for, in words (for reports).

    Build one with `Spread.box` (factors a rig's datasheet cannot pin down) or `Spread.of_std`
    (a fit's standard deviations); `Spread.nominal()` is the model alone.
    """

    scales: tuple[tuple[float, ...], ...] = eqx.field(static=True, converter=_rows)
    source: str = eqx.field(static=True, default="")

    def __check_init__(self):
        s = np.asarray(self.scales)
        if s.ndim != 2 or s.shape[1] != _SIX or not s.shape[0]:
            raise ValueError(f"`scales` must be (members, 6) factors on the six parameters, got "
                             f"shape {s.shape}.")
        if not (np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ValueError("`scales` must be positive finite factors.")
        if not np.allclose(s[0], 1.0):
            raise ValueError("the first row of `scales` must be the nominal model (all ones).")

    @property
    def size(self) -> int:
        return len(self.scales)

    @classmethod
    def nominal(cls) -> Spread:
        """The nominal model alone: the plain (local) design."""
        return cls(np.ones((1, _SIX)), "the nominal model")

    @classmethod
    def box(cls, gain: float = 1.25, arm_damping: float = 3.0,
            pendulum_damping: float = 10.0) -> Spread:
        """The nominal model and the corners of a box in (motor gain, arm damping, pendulum
        damping), each from 1/factor to factor times the nominal, in a balanced two-level
        fraction (4 corners for the 3 factors; a factor of 1 drops out).

        The defaults: the motor gain k = kt / Rm is on the datasheet but Rm drifts with the
        winding's temperature (copper: +0.39 %/K, so about 25 % over 60 K); published viscous
        damping values disagree by more than 10x between sources (`qube_servo2`), the
        pendulum's most. The six parameters are each divided by the gain, so a gain factor g
        scales all six by 1/g."""
        factors = {"gain": gain, "arm_damping": arm_damping,
                   "pendulum_damping": pendulum_damping}
        for name, f in factors.items():
            if not (np.isfinite(f) and f >= 1):
                raise ValueError(f"`{name}` must be a factor >= 1 (the box spans 1/{name} to "
                                 f"{name} times the nominal), got {f!r}.")
        used = [(n, f) for n, f in factors.items() if f > 1]
        if not used:
            return cls.nominal()
        signs = _two_level(len(used))
        log = np.zeros((signs.shape[0], _SIX))
        for j, (name, f) in enumerate(used):
            step = signs[:, j] * math.log(f)
            if name == "gain":
                log -= step[:, None]
            else:
                log[:, _ARM_DAMPING if name == "arm_damping" else _PENDULUM_DAMPING] += step
        words = ", ".join(f"{n.replace('_', ' ')} x/{f:g}" for n, f in used)
        return cls(np.vstack([np.ones(_SIX), np.exp(log)]), f"a box: {words}")

    @classmethod
    def of_std(cls, values, std, width: float = 2.0) -> Spread:
        """The nominal model and `width` standard deviations either way of each parameter (a
        fit's `std` at its `values`), in a balanced two-level fraction (8 members for 6
        parameters); log-normal, so that no member has a negative parameter."""
        values, std = np.asarray(values, float), np.asarray(std, float)
        if values.shape != (_SIX,) or std.shape != (_SIX,):
            raise ValueError(f"`values` and `std` must be the six parameters' (6,), got "
                             f"{values.shape} and {std.shape}.")
        if not (np.all(np.isfinite(std)) and np.all(std >= 0)):
            raise ValueError("`std` must be finite and non-negative (a fit that determined every "
                             "parameter).")
        rel = np.log1p(width * std / np.abs(values))
        signs = _two_level(_SIX)
        return cls(np.vstack([np.ones(_SIX), np.exp(signs * rel[None, :])]),
                   f"a fit's spread: +-{width:g} std of each parameter")


class Limits(eqx.Module):
    """What the rig allows. Final.

    **Fields:**

    - `voltage`: the largest |v| [V].
    - `arm_range`: the largest |q1| [rad] from the start (a cable, an end stop).
    - `full_turns`: whether the pendulum may swing over the top (False keeps it within
      `turn_margin` of a half turn from hanging).
    - `slew`: the largest |dv/dt| [V/s], or None.
    - `margin`: the share of each limit the design aims inside it (0.93: 7 % to spare for
      the solve's coarser grid and what the design's model gets wrong); `turn_margin`: the
      share of a half turn the pendulum may swing without `full_turns`.
    """

    voltage: float = eqx.field(static=True)
    arm_range: float = eqx.field(static=True)
    full_turns: bool = eqx.field(static=True, default=True)
    slew: float | None = eqx.field(static=True, default=None)
    margin: float = eqx.field(static=True, default=0.93)
    turn_margin: float = eqx.field(static=True, default=0.9)

    def __check_init__(self):
        if not (np.isfinite(self.voltage) and self.voltage > 0):
            raise ValueError(f"`limits.voltage` must be a positive voltage, got {self.voltage!r}.")
        if not (np.isfinite(self.arm_range) and self.arm_range > 0):
            raise ValueError(f"`limits.arm_range` must be a positive angle [rad], got "
                             f"{self.arm_range!r}.")
        if self.slew is not None and not self.slew > 0:
            raise ValueError(f"`limits.slew` must be a positive rate [V/s] or None, got "
                             f"{self.slew!r}.")
        if not 0 < self.margin <= 1:
            raise ValueError(f"`limits.margin` must be in (0, 1], got {self.margin!r}.")

    def violations(self, t: np.ndarray, q: np.ndarray, v: np.ndarray) -> list[str]:
        """What a simulated record (lab angles `q`, input `v`) breaks, in words."""
        out = []
        arm = float(np.max(np.abs(q[:, 0] - q[0, 0])))
        if arm > self.arm_range:
            out.append(f"the arm reaches {arm:.3f} rad, beyond the range {self.arm_range:g}")
        if not self.full_turns:
            swing = float(np.max(np.abs(q[:, 1] - math.pi)))
            if swing >= math.pi:
                out.append("the pendulum swings over the top")
        if float(np.max(np.abs(v))) > self.voltage * (1 + _LIMIT_SLACK):
            out.append(f"the input reaches {np.max(np.abs(v)):.3f} V, beyond {self.voltage:g}")
        if self.slew is not None and len(t) > 1:
            rate = float(np.max(np.abs(np.diff(v) / np.diff(t))))
            if rate > self.slew * (1 + _LIMIT_SLACK):
                out.append(f"the input slews at {rate:.4g} V/s, beyond {self.slew:g}")
        return out


class InputDesign(eqx.Module):
    """How `design_excitation` designs an input (`method=InputDesign(...)`). Final.

    **Fields:**

    - `effects`: names of effects (`sysid_jax.effects.EFFECTS`) whose parameters join the
      criterion (at the model's values, zero if it lacks them), e.g. ("coulomb_arm",
      "deadzone") for an input that tells the two apart.
    - `estimate_delay`: whether the input delay joins the criterion.
    - `counts_per_rev`: encoder counts per revolution (the rounding noise).
    - `bandwidth`: the highest harmonic [Hz].
    - `design_rate`, `energy_rate`: the grids [Hz] of the solve's trajectory and energy-fit
      terms (at most the record's rate; the final predictions are at that rate).
    - `max_steps`: BFGS steps per round; `rounds`: most penalty rounds; `seed`: of the start.
    - `fits`: the estimators the input is designed for: "shooting" (the information: the
      efficient estimate's bound) and "energy" (the energy fit's own scatter); with both,
      the objective is the sum.
    - `criterion`: "worst" (a power mean of the relative variances that the least
      determined parameter dominates), "A" (their mean) or "D" (the log-determinant: the
      D-optimal design).
    - `spread`: the models the design must serve (a `Spread`): the criterion is averaged
      over them and every limit holds for each; None is the model alone.
    - `energy_velocity`: the velocity estimator the energy fit's criterion assumes (a method
      name or a `VelocitySetting`: savgol, or kalman with a `cutoff`), e.g.
      `VelocitySetting("kalman", {"cutoff": 20.0})`, what `choose_velocity` picks for 2048
      counts/rev at 1 kHz.
    """

    effects: tuple[str, ...] = eqx.field(static=True, default=(), converter=_names)
    estimate_delay: bool = eqx.field(static=True, default=False)
    counts_per_rev: int = eqx.field(static=True, default=COUNTS_PER_REV)
    bandwidth: float = eqx.field(static=True, default=4.0)
    design_rate: float = eqx.field(static=True, default=125.0)
    energy_rate: float = eqx.field(static=True, default=250.0)
    max_steps: int = eqx.field(static=True, default=150)
    rounds: int = eqx.field(static=True, default=3)
    seed: int = eqx.field(static=True, default=0)
    fits: tuple[str, ...] = eqx.field(static=True, default=FITS, converter=_names)
    criterion: str = eqx.field(static=True, default="worst")
    spread: Spread | None = eqx.field(static=True, default=None)
    energy_velocity: AbstractVelocitySetting = eqx.field(
        static=True, default=DEFAULT_VELOCITY, converter=as_setting)

    def __check_init__(self):
        if self.spread is not None and not isinstance(self.spread, Spread):
            raise TypeError(f"`spread` must be a sysid_jax.Spread or None, got "
                            f"{type(self.spread).__name__}.")
        if self.energy_velocity.method not in ("savgol", "kalman"):
            raise ValueError(f"`energy_velocity` must be savgol or kalman (a linear, "
                             f"time-symmetric estimator), got {self.energy_velocity.method!r}.")
        bad = sorted(set(self.fits) - set(FITS))
        if bad or not self.fits:
            raise ValueError(f"`fits` must name 'shooting' and/or 'energy', got "
                             f"{list(self.fits)}.")
        if self.criterion not in CRITERIA:
            raise ValueError(f"`criterion` must be 'worst', 'A' or 'D', got {self.criterion!r}.")
        if not self.counts_per_rev > 0:
            raise ValueError(f"`counts_per_rev` must be a positive number of encoder counts "
                             f"per revolution, got {self.counts_per_rev!r}.")
        for name in ("bandwidth", "design_rate", "energy_rate"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be a positive frequency [Hz], got {value!r}.")
        for name in ("max_steps", "rounds"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 1):
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")


def velocity_of_fit(fit) -> AbstractVelocitySetting:
    """The velocity estimator an energy fit used (`EnergyFit.velocity_choice`), as
    `InputDesign.energy_velocity`: a design for the fit a pilot record was given; the default
    where the criterion cannot model it (given velocities, or an estimator other than savgol
    and kalman with a `cutoff`)."""
    choice = getattr(fit, "velocity_choice", ())
    if not choice:
        return DEFAULT_VELOCITY
    method, options = choice
    options = dict(options)
    if method == "savgol" or (method == "kalman" and "cutoff" in options):
        return as_setting(method, options)
    return DEFAULT_VELOCITY


__all__ = ["Limits", "InputDesign", "Spread", "FITS", "CRITERIA", "velocity_of_fit"]
