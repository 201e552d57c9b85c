"""The excitation design's settings: what the rig allows (`Limits`) and how the input is
designed (`InputDesign`, passed to `design_excitation` as `method=`). Both are final and
check their values on construction; the defaults live here, once."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import numpy as np

from .._signals.quantise import COUNTS_PER_REV

#: The estimators a design can be for.
FITS = ("shooting", "energy")
#: The design criteria (docs/design/design-of-experiments.md, `sysid_jax._design.design`).
CRITERIA = ("worst", "A", "D")
#: Relative slack in the checks of the voltage and slew limits (rounding of the input).
_LIMIT_SLACK = 1e-9


def _names(x: str | Sequence[str]) -> tuple[str, ...]:
    return (x,) if isinstance(x, str) else tuple(x)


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

    def __check_init__(self):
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


__all__ = ["Limits", "InputDesign", "FITS", "CRITERIA"]
