"""The data's angle convention, read from the data: which way the arm turns under a positive
input, where the pendulum rests, and which signs make the energy fit physical.

`detect_convention` returns a `ConventionReport` from the drive (the sign of sum(v q1dd)), the
pendulum's rest angle and the energy fit's signs; where these contradict each other it raises
`ConventionError` instead of guessing (the evidence: docs/design/judging.md).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import equinox as eqx
import numpy as np

from .._estimate.energy import fit_energy
from .._estimate.lstsq import IdentifiabilityError, IllConditionedWarning
from .._model.advice import Cause, Setting, cause
from .._model.experiments import experiments
from .._model.plausibility import check_physical, convention_flips, undo_flips
from .._model.trajectory import Convention, Trajectory
from .._signals.velocity import savgol_derivative

PARTS = ("arm_sign", "pendulum_zero", "pendulum_sign")
#: |t| at which a regression's coefficient is evidence.
T_EVIDENCE = 5.0
#: A pendulum equation whose gravity term is less clear than this (|t|) leaves room for the
#: other column order, which is then read too; it is taken for the right one when its
#: pendulum's gravity term is `SWAPPED` times clearer.
T_CLEAR, SWAPPED = 200.0, 3.0
#: Savitzky-Golay windows [s] of the pendulum-equation regression.
WINDOWS = (0.02, 0.05, 0.12, 0.25)
#: The energy fit's signs are read only where it determines the inertias, coupling and
#: gravity moment to this relative standard deviation (a balanced pendulum's energy barely
#: changes: 30-50 % on the balance twin, 0.1 % on the swing-up twin).
ENERGY_SPREAD = 0.1


class ConventionError(ValueError):
    """The data contradict the convention given for them, or no convention makes them physical.

    `cause` is the reason and the settings to change (a `Cause`; the message says them in
    `read_trajectory`'s argument names), `detected` what the data say (a `ConventionReport`)."""

    def __init__(self, cause: Cause, detected: ConventionReport):
        super().__init__(str(cause))
        self.cause = cause
        self.detected = detected


class ConventionReport(eqx.Module):
    """What `detect_convention` found.

    - `convention`: the detected `Convention` of the data's angles.
    - `drive_sign`: +1/-1 from the input's effect on the arm, or None (constant input).
    - `rest`: "down" or "up", where the data's zero is, or None (no clear rest angle).
    - `flips`: the flips the energy fit's signs showed, relative to `convention`'s reading
      before the pendulum's sign was read (see `convention_flips`).
    - `physical`: whether the energy fit in `convention` passes the plausibility gate (or,
      where it barely determines the rig, whether every part has direct evidence).
    - `evidence`: one line per piece of evidence, for people.
    - `determined`: whether the drive, the pendulum's dynamics and its coupling each show
      their part directly (then an energy fit that is not physical is the model's problem,
      an effect it lacks, not the convention's).
    - `shown`: per part, whether these data show it (`shows`); a file of a rig that does not
      show a part takes it from the rig's other files (`sysid_jax.cli.rig`).
    - `t_gravity`: the t-statistic of the gravity term in the pendulum's own equation (how
      clearly the column read as the pendulum behaves as one).
    """

    convention: Convention
    drive_sign: int | None
    rest: str | None
    flips: Mapping[str, bool]
    physical: bool
    evidence: tuple[str, ...]
    determined: bool = False
    shown: Mapping[str, bool] | None = None
    t_gravity: float = 0.0

    def shows(self, part: str) -> bool:
        """Whether the data show `part` of the convention themselves (direct evidence, or
        the energy fit's signs where it determines the rig)."""
        return bool(self.shown and self.shown.get(part))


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


def _pendulum_equation(t: np.ndarray, q: np.ndarray) -> tuple[float, float, float, float]:
    """The data's pendulum equation by least squares, in the data's own angles:
    q2dd - s c q1d^2 = b_g g s + b_c c q1dd + d q2d + f sign(q2d) + e (s, c of the data's q2).
    In the lab convention b_g = a4 / a2 > 0 (unstable at q2 = 0); read in a convention whose
    zero is hanging its sign flips, whatever the signs of the angles, and b_c = -(a3 / a2) times
    the arm's and pendulum's signs and the zero's. Returns (b_g, t of b_g, b_c, t of b_c) at
    the Savitzky-Golay window (of `WINDOWS`) that determines b_g best: short windows for a
    pendulum that swings, long ones for one held still, whose accelerations are small."""
    best = (0.0, 0.0, 0.0, 0.0)
    s, c = np.sin(q[:, 1]), np.cos(q[:, 1])
    for window in WINDOWS:
        if 2 * window > t[-1] - t[0]:
            continue
        w = savgol_derivative(t, q, window, order=3, deriv=1)
        a = savgol_derivative(t, q, window, order=3, deriv=2)
        X = np.column_stack([9.81 * s, c * a[:, 0], w[:, 1], np.sign(w[:, 1]), np.ones_like(t)])
        y = a[:, 1] - s * c * w[:, 0] ** 2
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        dof = max(len(y) - X.shape[1], 1)
        s2 = float(np.sum((y - X @ coef) ** 2)) / dof
        cov = s2 * np.linalg.pinv(X.T @ X)
        se = np.sqrt(np.maximum(np.diag(cov)[:2], 1e-300))
        tg, tc = coef[0] / se[0], coef[1] / se[1]
        if abs(tg) > abs(best[1]):
            best = (float(coef[0]), float(tg), float(coef[1]), float(tc))
    return best


def _zero(t: np.ndarray, q: np.ndarray, v: np.ndarray
          ) -> tuple[str | None, str, float, float, float]:
    """Where the data's pendulum zero is: from the pendulum's own equation (stable or unstable
    about the zero) when it is clear, else from where the pendulum rests. A pendulum that
    stays near its zero while the input works and that is unstable there is held upright.
    Returns (zero or None, evidence, b_c, t of b_c, t of b_g)."""
    bg, tg, bc, tc = _pendulum_equation(t, q)
    rest, rest_text = _rest(q[:, 1])
    if abs(tg) >= T_EVIDENCE:
        zero = "up" if bg > 0 else "down"
        how = "unstable" if bg > 0 else "stable"
        held = (zero == "up" and rest == "down" and np.ptp(v) > 0)
        text = (f"dynamics: the pendulum's own equation is {how} about the data's zero "
                f"(q2dd follows {bg:+.3g} g sin q2, t {tg:+.0f}): the zero is "
                f"{'upright' if zero == 'up' else 'hanging'}")
        if held:
            text += "; the pendulum stays near it while the input works: held upright"
        return zero, text, bc, tc, tg
    return (rest, rest_text + f" (its own equation is not clear about it: t {tg:+.1f})", bc, tc,
            tg)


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


def _energy_theta(traj: Trajectory) -> tuple[np.ndarray | None, float]:
    """The energy fit's six parameters and the largest relative std of the first four (None
    and inf when it cannot identify the rig)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IllConditionedWarning)
            fit = fit_energy(traj, allow_unphysical=True)
    except IdentifiabilityError:
        return None, np.inf
    theta = np.asarray(fit.theta, dtype=float)
    std = np.asarray(fit.std, dtype=float)[:4]
    return theta, float(np.max(std / np.maximum(np.abs(theta[:4]), 1e-300)))


def detect_convention(data: Trajectory, given: Mapping[str, object] | None = None
                      ) -> ConventionReport:
    """Detect the angle convention of one experiment (angles as recorded, `data.q`).

    **Arguments:**

    - `data`: the experiment; its own `convention` is ignored (the numbers are read raw).
    - `given`: parts of the convention the user stated (`arm_sign`, `pendulum_zero`,
      `pendulum_sign`); a stated part that the data contradict raises `ConventionError`,
      naming the setting to change.

    **Returns:** a `ConventionReport`. **Raises:** `ConventionError` as above, when the
    columns look swapped, or when the evidence disagrees with itself in both column orders.
    """
    (traj,) = experiments(data, single=True, lab=False)
    given = {k: v for k, v in dict(given or {}).items() if v is not None and v != "auto"}
    bad = set(given) - set(PARTS)
    if bad:
        raise ValueError(f"`given` takes {PARTS}; got {sorted(bad)}.")
    report, conflict = _read(traj, given)
    for part in PARTS:  # only a physical reading can contradict what the user said
        if part in given and report.flips[part] and report.physical:
            now = getattr(report.convention, part)
            said, meant = Setting(part, given[part]), Setting(part, now)
            raise ConventionError(cause(
                f"the data contradict {{}}: {report.evidence[-1]}, which means {{}}. Pass {{}} "
                "(or leave it out to detect it).", said, meant, meant), report)
    weak = abs(report.t_gravity) < T_CLEAR
    if conflict or weak or (not report.physical and report.drive_sign is not None):
        # Is the other column order a Furuta pendulum (physical, and its pendulum behaving
        # more clearly as one)?
        swapped = Trajectory(traj.t, traj.q[:, ::-1], traj.v,
                             None if traj.qd is None else traj.qd[:, ::-1], hold=traj.hold)
        other, other_conflict = _read(swapped, {})
        if not other_conflict and other.physical and (
                abs(other.t_gravity) > SWAPPED * abs(report.t_gravity)):
            raise ConventionError(cause(
                "the angle columns look swapped: the joint read as the pendulum is the one the "
                "input drives (" + "; ".join(other.evidence) + "). Map q1 to the arm and q2 to "
                "the pendulum with {} (e.g. {} if they are named so).",
                Setting("columns", function="read_trajectory"),
                Setting("columns", {"q1": "theta_pend", "q2": "theta_arm"})), other)
        if not conflict:
            return report  # unphysical in every reading: the fit's gate says why
        raise ConventionError(cause(
            "the data show no consistent sign convention (" + "; ".join(report.evidence)
            + "): the input may be too weak to identify the rig. Give the convention with "
            "{}, {} and {}, or record with a larger input.", Setting("pendulum_zero"),
            Setting("arm_sign"), Setting("pendulum_sign")), report)
    return report


def _read(traj: Trajectory, given: Mapping[str, object]) -> tuple[ConventionReport, bool]:
    """The convention one column order implies, and whether its evidence conflicts.

    The arm's sign comes from the drive, the zero from the pendulum's dynamics (or its rest),
    the pendulum's sign from the coupling in the pendulum's own equation when that is clear;
    an energy fit in that reading then checks the signs (and decides what is still open),
    where it determines the rig (`ENERGY_SPREAD`)."""
    t, q, v = (np.asarray(a, dtype=float) for a in (traj.t, traj.q, traj.v))
    drive, drive_text = _drive_sign(t, q[:, 0], v)
    rest, rest_text, bc, tc, tg = _zero(t, q, v)
    evidence = [drive_text, rest_text]
    arm = int(given.get("arm_sign", drive or 1))
    zero = given.get("pendulum_zero", rest or "down")
    # b_c = -(a3 / a2) arm_sign pendulum_sign (1 if up else -1): the pendulum's sign.
    coupling = None
    if abs(tc) >= T_EVIDENCE:
        coupling = -int(np.sign(bc)) * arm * (1 if zero == "up" else -1)
        evidence.append(f"coupling: the arm's acceleration drives the pendulum with "
                        f"{bc:+.3g} cos q2 (t {tc:+.0f}): pendulum sign {coupling:+d}")
    pend = int(given.get("pendulum_sign", coupling or 1))
    first = Convention(pendulum_zero=zero, arm_sign=arm, pendulum_sign=pend)
    data = Trajectory(traj.t, traj.q, traj.v, traj.qd, hold=traj.hold, convention=first)
    theta, spread = _energy_theta(data.to_lab())
    flips = dict.fromkeys(PARTS, False)
    if theta is None:
        evidence.append("signs: the energy fit cannot identify the rig from these data")
    elif spread > ENERGY_SPREAD:
        evidence.append(f"signs: the energy fit barely determines the rig here (relative "
                        f"std {spread:.0%}): not read")
        theta = None
    else:
        flips = convention_flips(theta)
        evidence.append("signs: the energy fit in that reading gives " + ", ".join(
            f"{n} {x:+.3g}" for n, x in zip(("arm_inertia", "coupling", "gravity_moment"),
                                            theta[[0, 2, 3]], strict=True)))
    convention = Convention(
        pendulum_zero=first.pendulum_zero if not flips["pendulum_zero"]
        else ("up" if first.pendulum_zero == "down" else "down"),
        arm_sign=-first.arm_sign if flips["arm_sign"] else first.arm_sign,
        pendulum_sign=-first.pendulum_sign if flips["pendulum_sign"] else first.pendulum_sign)
    found = {"arm_sign": drive, "pendulum_zero": rest, "pendulum_sign": coupling}
    determined = all(found[p] is not None or p in given for p in PARTS)
    if theta is not None:
        physical = check_physical(undo_flips(theta, flips)).physical
    else:  # the dynamics alone: each part must have its evidence (or be given)
        physical = determined
    energy_read = theta is not None and physical
    shown = {p: found[p] is not None or (energy_read and p == "pendulum_sign") for p in PARTS}
    report = ConventionReport(convention, drive, rest, flips, physical, tuple(evidence),
                              determined, shown, tg)
    # The fit's own reading of the arm, the zero or the pendulum's sign must agree with the
    # direct evidence.
    conflict = (flips["arm_sign"] and drive is not None) or (
        flips["pendulum_zero"] and rest is not None) or (
        flips["pendulum_sign"] and coupling is not None)
    return report, bool(conflict)

