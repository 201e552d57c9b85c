"""Is an identified parameter set physically possible? The gate every fit passes.

`check_physical` returns a `Plausibility`: positive inertias, coupling and gravity moment,
non-negative damping, a mass matrix positive definite at every visited angle (lab convention),
and for a violation its likely `Cause`s (a convention flip, an unmodelled effect) with the
settings they suggest, in the library's argument names. NumPy only, without JAX.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import numpy as np
from jaxtyping import Float

from .advice import Cause, Setting, cause

PARAMS = ("arm_inertia", "pendulum_inertia", "coupling", "gravity_moment", "arm_damping",
          "pendulum_damping")

#: The function whose arguments set the data's convention and columns.
READ = "read_trajectory"

#: The sign each convention flip gives an otherwise exact energy fit's six parameters.
FLIP_SIGNS = {
    "arm_sign": np.array([-1.0, -1.0, 1.0, -1.0, -1.0, -1.0]),
    "pendulum_zero": np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0]),
    "pendulum_sign": np.array([1.0, 1.0, -1.0, 1.0, 1.0, 1.0]),
}


class Violation(eqx.Module):
    """One broken physical law: which `quantity`, its `value` and what it means."""

    quantity: str
    value: float
    meaning: str


class Plausibility(eqx.Module):
    """The result of `check_physical`: `violations` (empty when the parameters are physical)
    and `causes`, the likely reasons for what was seen (`Cause`s), most likely first."""

    violations: tuple[Violation, ...]
    causes: tuple[Cause, ...]

    @property
    def physical(self) -> bool:
        return not self.violations

    def describe(self, spell: Callable[[Sequence[Setting]], str] | None = None) -> str:
        """One line per violation, then the likely causes, their settings in Python words or
        as `spell` says them (`Cause.render`)."""
        lines = [f"{v.quantity} = {v.value:.4g}: {v.meaning}" for v in self.violations]
        causes = [str(c) if spell is None else c.render(spell) for c in self.causes]
        return "; ".join(lines) + (". Likely: " + "; ".join(causes) + "." if causes else "")


def convention_flips(theta: Float[np.ndarray, "6"]) -> dict[str, bool]:
    """Which convention flips explain the signs of an energy fit's `theta` (see the module).

    Returns `{"arm_sign": ..., "pendulum_zero": ..., "pendulum_sign": ...}`, True where that
    part of the data's convention is the opposite of what the fit assumed. Only meaningful
    when the fit is otherwise good (the signs, not the sizes, are read).
    """
    theta = np.asarray(theta, dtype=float)
    arm = theta[0] < 0 and theta[1] < 0
    t = -theta if arm else theta.copy()
    if arm:
        t[2] = theta[2]  # the coupling keeps its sign under an arm flip
    zero = t[3] < 0
    pend = (t[2] < 0) != zero  # a wrong zero flips the coupling too
    return {"arm_sign": bool(arm), "pendulum_zero": bool(zero), "pendulum_sign": bool(pend)}


def undo_flips(theta: Float[np.ndarray, "6"], flips: dict[str, bool]) -> np.ndarray:
    """`theta` as the fit would have given it without the convention `flips`."""
    signs = np.ones(6)
    for part, flipped in flips.items():
        if flipped:
            signs = signs * FLIP_SIGNS[part]
    return np.asarray(theta, dtype=float) * signs


def check_physical(
    theta: Float[np.ndarray, "6"],
    std: Float[np.ndarray, "6"] | None = None,
    q2: Float[np.ndarray, " time"] | None = None,
    *,
    tolerance: float = 2.0,
) -> Plausibility:
    """Check the six parameters (lab convention) against the laws a real rig obeys.

    **Arguments:**

    - `theta`: the six base parameters (`PARAM_NAMES` order).
    - `std`: their standard errors, if known. A damping below zero by less than `tolerance`
      standard errors is consistent with zero damping and passes; the other laws have no
      tolerance (a negative inertia is never noise).
    - `q2`: the pendulum angles the data visited (lab convention); the mass matrix must be
      positive definite at each. Default: at every angle (the strictest case, cos^2 q2 = 1).

    **Returns:** a `Plausibility`.
    """
    theta = np.asarray(theta, dtype=float).reshape(6)
    sd = np.zeros(6) if std is None else np.nan_to_num(np.asarray(std, dtype=float).reshape(6))
    v = []
    for i, what in ((0, "an inertia must be positive"), (1, "an inertia must be positive"),
                    (2, "the coupling m_p L_r l_c / k is positive in the lab convention"),
                    (3, "the gravity moment m_p l_c / k is positive in the lab convention "
                        "(q2 = 0 upright)")):
        if not theta[i] > 0:
            v.append(Violation(PARAMS[i], float(theta[i]), what))
    for i in (4, 5):
        # An undetermined damping (std infinite, or huge) is consistent with zero.
        if not (theta[i] >= 0 or -theta[i] <= tolerance * min(sd[i], np.finfo(float).max / 4)):
            v.append(Violation(PARAMS[i], float(theta[i]),
                               "damping takes energy out; a negative one puts it in"
                               + (f" ({-theta[i] / sd[i]:.1f} standard errors below zero)"
                                  if sd[i] > 0 else "")))
    if theta[0] > 0 and theta[1] > 0:
        c2 = 1.0 if q2 is None else float(np.max(np.cos(np.asarray(q2, dtype=float)) ** 2))
        s2 = 0.0 if q2 is None else float(np.min(np.sin(np.asarray(q2, dtype=float)) ** 2))
        det = (theta[0] + theta[1] * s2) * theta[1] - theta[2] ** 2 * c2
        if not det > 0:
            v.append(Violation("mass matrix", float(det),
                               "the kinetic energy must be positive for every motion "
                               "(det M > 0 at the visited angles)"))
    return Plausibility(tuple(v), _causes(theta, v) if v else ())


def _causes(theta: np.ndarray, violations: Sequence[Violation]) -> tuple[Cause, ...]:
    bad = {x.quantity for x in violations}
    flips = convention_flips(theta)
    causes = []
    if flips["arm_sign"]:
        causes.append(cause("the arm's sign is flipped (positive v must turn q1 positively): "
                            "{}, or the input's sign", Setting("arm_sign", -1, READ)))
    if flips["pendulum_zero"]:
        causes.append(cause("the pendulum's zero is the other one (hanging for upright): "
                            "try the other {}", Setting("pendulum_zero", function=READ)))
    if flips["pendulum_sign"]:
        causes.append(cause("the pendulum's sign is flipped: {}",
                            Setting("pendulum_sign", -1, READ)))
    if {"arm_damping", "coupling"} <= bad:
        causes.append(cause("the arm and pendulum columns may be swapped: check {}",
                            Setting("columns", function=READ)))
    if bad & {"arm_damping", "pendulum_damping"}:
        causes.append(cause(
            "an unmodelled effect (Coulomb friction, an input delay) the damping absorbs: {}, "
            "or {}", Setting("command", "diagnose"),
            (Setting("command", "fit"), Setting("method", "shooting"),
             Setting("effects", ("input_delay", "coulomb_arm")))))
        causes.append(cause("too low a sample rate, or too much velocity smoothing, for the "
                            "energy method: try {}", Setting("method", "shooting")))
    return tuple(causes)
