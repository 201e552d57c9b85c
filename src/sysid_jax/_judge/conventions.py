"""The data's angle convention, read from the data: which way the arm turns under a positive
input, where the pendulum rests, and which signs make the energy fit physical.

Three pieces of evidence, each of which can be missing:

- *drive*: a positive input accelerates the arm positively in the lab convention, so the sign
  of sum(v * q1dd) is the arm's sign (none when the input is constant);
- *rest*: a hanging pendulum spends its time around its rest angle; the circular mean of the
  pendulum angle (when the samples cluster, resultant length > 0.5) says whether the data's
  zero is hanging ("down") or upright ("up");
- *signs*: the energy regressor's columns only change sign under a convention flip
  (`sysid_jax._model.plausibility`), so the signs of an energy fit name the flips.

The drive and rest evidence decide the arm's sign and the pendulum's zero; the fit, done in
that convention, decides the pendulum's sign (the coupling's sign, which nothing else shows).
Where the fit's signs contradict the drive or rest evidence, the data are not what either
reading assumes (most often swapped columns) and the detection says so instead of guessing.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .._estimate.energy import fit_energy
from .._estimate.lstsq import IdentifiabilityError, IllConditionedWarning
from .._model.plausibility import check_physical, convention_flips, undo_flips
from .._model.trajectory import Convention, Trajectory
from .._signals.velocity import savgol_derivative

PARTS = ("arm_sign", "pendulum_zero", "pendulum_sign")


class ConventionError(ValueError):
    """The data contradict the convention given for them, or no convention makes them physical.

    `detected` is what the data say (a `ConventionReport`)."""

    def __init__(self, message: str, detected: ConventionReport):
        super().__init__(message)
        self.detected = detected


@dataclass(frozen=True)
class ConventionReport:
    """What `detect_convention` found.

    - `convention`: the detected `Convention` of the data's angles.
    - `drive_sign`: +1/-1 from the input's effect on the arm, or None (constant input).
    - `rest`: "down" or "up", where the data's zero is, or None (no clear rest angle).
    - `flips`: the flips the energy fit's signs showed, relative to `convention`'s reading
      before the pendulum's sign was read (see `convention_flips`).
    - `physical`: whether the energy fit in `convention` passes the plausibility gate.
    - `evidence`: one line per piece of evidence, for people.
    """

    convention: Convention
    drive_sign: int | None
    rest: str | None
    flips: Mapping[str, bool]
    physical: bool
    evidence: tuple[str, ...]

    def flags(self) -> str:
        c = self.convention
        return (f"--pendulum-zero {c.pendulum_zero} --arm-sign {c.arm_sign:+d} "
                f"--pendulum-sign {c.pendulum_sign:+d}").replace("+1", "1")


def _drive_sign(t: np.ndarray, q1: np.ndarray, v: np.ndarray) -> tuple[int | None, str]:
    """The sign of b in q1dd = b v - c q1d + e (least squares): the arm equation's input gain,
    with the damping that a step response needs. Evidence only when |t-statistic| > 5."""
    if np.ptp(v) == 0:
        return None, "drive: the input is constant, so it cannot show the arm's sign"
    w = savgol_derivative(t, q1, 0.02, order=3, deriv=1)
    acc = savgol_derivative(t, q1, 0.02, order=3, deriv=2)
    X = np.column_stack([v, w, np.ones_like(v)])
    coef, res, *_ = np.linalg.lstsq(X, acc, rcond=None)
    dof = max(len(v) - 3, 1)
    s2 = float(res[0]) / dof if res.size else float(np.sum((acc - X @ coef) ** 2)) / dof
    cov = s2 * np.linalg.pinv(X.T @ X)
    tstat = float(coef[0] / np.sqrt(cov[0, 0])) if cov[0, 0] > 0 else 0.0
    if abs(tstat) < 5.0:
        return None, ("drive: the arm's acceleration does not clearly follow the input "
                      f"(t {tstat:.1f})")
    sign = 1 if tstat > 0 else -1
    way = "positively" if sign > 0 else "negatively"
    return sign, f"drive: a positive input turns the data's q1 {way} (t {tstat:+.0f})"


def _rest(q2: np.ndarray) -> tuple[str | None, str]:
    z = np.exp(1j * q2)
    mean = complex(np.mean(z))
    r = abs(mean)
    if r < 0.5:
        return None, f"rest: the pendulum angle does not cluster (resultant {r:.2f})"
    angle = math.atan2(mean.imag, mean.real)
    zero = "down" if abs(angle) < math.pi / 2 else "up"
    where = "0" if zero == "down" else "pi"
    return zero, (f"rest: the pendulum stays around {angle:+.2f} rad (near {where}): the data's "
                  f"zero is {'hanging' if zero == 'down' else 'upright'}")


def _energy_theta(traj: Trajectory) -> np.ndarray | None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IllConditionedWarning)
            return np.asarray(fit_energy(traj, allow_unphysical=True).theta, dtype=float)
    except IdentifiabilityError:
        return None


def detect_convention(traj: Trajectory, given: Mapping[str, object] | None = None
                      ) -> ConventionReport:
    """Detect the angle convention of one experiment (angles as recorded, `traj.q`).

    **Arguments:**

    - `traj`: the experiment; its own `convention` is ignored (the numbers are read raw).
    - `given`: parts of the convention the user stated (`arm_sign`, `pendulum_zero`,
      `pendulum_sign`); a stated part that the data contradict raises `ConventionError`,
      naming the flag to change.

    **Returns:** a `ConventionReport`. **Raises:** `ConventionError` as above, when the
    columns look swapped, or when the evidence disagrees with itself in both column orders.
    """
    given = {k: v for k, v in dict(given or {}).items() if v is not None and v != "auto"}
    bad = set(given) - set(PARTS)
    if bad:
        raise ValueError(f"`given` takes {PARTS}; got {sorted(bad)}.")
    report, conflict = _read(traj, given)
    for part in PARTS:  # only a physical reading can contradict what the user said
        if part in given and report.flips[part] and report.physical:
            now = getattr(report.convention, part)
            raise ConventionError(
                f"the data contradict {_FLAG[part]} {given[part]}: {report.evidence[-1]}, "
                f"which means {_FLAG[part]} {now}. Pass {_FLAG[part]} {now} (or leave it out "
                f"to detect it).", report)
    if conflict or (not report.physical and report.drive_sign is not None):
        # Is the other column order a Furuta pendulum?
        swapped = Trajectory(traj.t, traj.q[:, ::-1], traj.v,
                             None if traj.qd is None else traj.qd[:, ::-1], hold=traj.hold)
        other, other_conflict = _read(swapped, {})
        if not other_conflict and other.physical:
            raise ConventionError(
                "the angle columns look swapped: the joint read as the pendulum is the one the "
                "input drives (" + "; ".join(other.evidence) + "). Map q1 to the arm and q2 to "
                "the pendulum with --columns (e.g. --columns q1=theta_pend,q2=theta_arm if they "
                "are named so).", other)
        if not conflict:
            return report  # unphysical in every reading: the fit's gate says why
        raise ConventionError(
            "the data show no consistent sign convention (" + "; ".join(report.evidence)
            + "): the input may be too weak to identify the rig. Give the convention with "
            "--pendulum-zero, --arm-sign and --pendulum-sign, or record with a larger input.",
            report)
    return report


def _read(traj: Trajectory, given: Mapping[str, object]) -> tuple[ConventionReport, bool]:
    """The convention one column order implies, and whether its evidence conflicts."""
    t, q, v = (np.asarray(a, dtype=float) for a in (traj.t, traj.q, traj.v))
    drive, drive_text = _drive_sign(t, q[:, 0], v)
    rest, rest_text = _rest(q[:, 1])
    evidence = [drive_text, rest_text]
    arm = given.get("arm_sign", drive or 1)
    zero = given.get("pendulum_zero", rest or "down")
    first = Convention(pendulum_zero=zero, arm_sign=int(arm), pendulum_sign=1)
    data = Trajectory(traj.t, traj.q, traj.v, traj.qd, hold=traj.hold, convention=first)
    theta = _energy_theta(data.to_lab())
    if theta is None:
        evidence.append("signs: the energy fit cannot identify the rig from these data")
        flips = dict.fromkeys(PARTS, False)
    else:
        flips = convention_flips(theta)
        evidence.append("signs: the energy fit in that reading gives " + ", ".join(
            f"{n} {x:+.3g}" for n, x in zip(("arm_inertia", "coupling", "gravity_moment"),
                                            theta[[0, 2, 3]], strict=True)))
    convention = Convention(
        pendulum_zero=first.pendulum_zero if not flips["pendulum_zero"]
        else ("up" if first.pendulum_zero == "down" else "down"),
        arm_sign=-first.arm_sign if flips["arm_sign"] else first.arm_sign,
        pendulum_sign=-1 if flips["pendulum_sign"] else 1)
    physical = theta is not None and check_physical(undo_flips(theta, flips)).physical
    report = ConventionReport(convention, drive, rest, flips, physical, tuple(evidence))
    # The fit's own reading of the arm or the zero must agree with the direct evidence.
    conflict = (flips["arm_sign"] and drive is not None) or (
        flips["pendulum_zero"] and rest is not None)
    return report, bool(conflict)


_FLAG = {"arm_sign": "--arm-sign", "pendulum_zero": "--pendulum-zero",
         "pendulum_sign": "--pendulum-sign"}
