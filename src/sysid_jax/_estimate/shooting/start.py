"""Where the shooting fit starts: the user's point, or the better of two regressions of the
data, judged by how well each predicts the data a tenth of a second ahead.

`candidates` are the energy fit (`energy_start`, bounded where unphysical) and the equations of
motion (`dynamics_start`: inverse dynamics on Savitzky-Golay derivatives), each made `simulable`;
the fit starts from the one whose cost on linked segments is lowest (`stages.choose_start`).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ..._model.model import PARAM_NAMES, FurutaParams, G, Model, as_model
from ..._model.trajectory import Trajectory
from ..._signals.velocity import estimate_velocities, savgol_derivative
from ..energy import energy_rows, fit_energy
from ..lstsq import IdentifiabilityError

#: The derivative windows [s] of the equations-of-motion candidates: short ones for a rig
#: that swings, long ones for a pendulum held still, whose accelerations are small.
WINDOWS = (0.02, 0.05, 0.12, 0.25)
#: The equations of motion's arm inertia must be within this factor of the energy fit's.
SCALE = 100.0
#: A regression's coefficient is clear above this t-statistic (the equations of motion give
#: no candidate where the pendulum's ratios or the arm's inertias are not clear).
T_CLEAR = 5.0
#: The energy fit is a candidate only where its inertias, coupling and gravity moment are
#: determined to this relative standard deviation (a pendulum balanced upright changes its
#: energy too little: 30-50 % on the balance twin, 0.1 % on the swing-up twin).
ENERGY_SPREAD = 0.1


def energy_start(trajs: list[Trajectory]) -> tuple[np.ndarray, float]:
    """The energy fit's six parameters, bounded where unphysical (docs/design/estimation.md),
    and the largest relative standard deviation of its inertias, coupling and gravity moment."""
    with warnings.catch_warnings():  # a start's weak parameters are not the result's
        warnings.simplefilter("ignore")
        fit = fit_energy(trajs, velocity="savgol", allow_unphysical=True)  # bounded below
    theta = np.asarray(fit.theta, dtype=float)
    spread = float(np.max(np.asarray(fit.std, dtype=float)[:4] / np.abs(theta[:4])))
    if np.all(theta[:4] > 0):
        return theta, spread
    A, d = [], []
    for tr in trajs:
        tr = jax.tree_util.tree_map(jnp.asarray, tr)  # files' arrays stay NumPy
        a, dd, w = energy_rows(estimate_velocities(tr, "savgol"), quadrature="cubic")
        keep = np.asarray(w) > 0
        A.append(np.asarray(a)[keep])
        d.append(np.asarray(dd)[keep])
    A, d = np.concatenate(A), np.concatenate(d)
    return _bounded(A, d, max(float(np.max(np.abs(theta[:4]))), 1e-12)), spread


def _bounded(A: np.ndarray, d: np.ndarray, big: float) -> np.ndarray:
    """Least squares A theta = d with theta[:4] >= 1e-3 `big` and the damping >= 0."""
    from scipy.optimize import lsq_linear

    col = np.linalg.norm(A, axis=0)
    col = np.where(col > 0, col, 1.0)
    lb = np.array([1e-3 * big] * 4 + [0.0, 0.0])
    sol = lsq_linear(A / col, d, bounds=(lb * col, np.full(6, np.inf)))
    return np.maximum(sol.x / col, lb)


def dynamics_start(trajs: list[Trajectory], window: float = 0.04) -> np.ndarray | None:
    """The six parameters from the two equations of motion (docs/design/estimation.md), with
    Savitzky-Golay derivatives over `window` [s]; None when the data cannot place them (no
    input, too short, or a regression that gives no positive inertia).

    The pendulum's own equation, divided by a2, gives the gain-free ratios:
    q2dd - s c q1d^2 = (a4 / a2) g s - (a3 / a2) c q1dd - (a6 / a2) q2d. With them the arm's
    equation, v = a1 q1dd + a2 (s^2 q1dd + 2 s c q1d q2d + (a3 / a2) (c q2dd - s q2d^2))
    + a5 q1d, is linear in a1, a2 and a5 (the voltage smoothed like the angles). Columns for
    the common effects (a Coulomb friction sign(q1d), a deadband sign(v), a spring q1 and an
    offset) absorb what they would otherwise bias; they are not returned."""
    pend, pend_y, arm, volts = [], [], [], []
    for tr in trajs:
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        if t.size < 50 or not np.any(v):
            continue
        w = savgol_derivative(t, q, window, order=3, deriv=1)
        acc = savgol_derivative(t, q, window, order=3, deriv=2)
        s, c = np.sin(q[:, 1]), np.cos(q[:, 1])
        w1, w2, a1, a2 = w[:, 0], w[:, 1], acc[:, 0], acc[:, 1]
        pend.append(np.stack([G * s, -c * a1, -w2, np.sign(w2)], axis=1))
        pend_y.append(a2 - s * c * w1**2)
        # The voltage through the same filter as the angles (its value, not a derivative):
        # both sides of the arm's equation then see the same band.
        smooth_sign, smooth_v = savgol_derivative(t, np.stack([np.sign(v), v], axis=1), window,
                                                  order=3, deriv=0).T
        # (A constant input is itself a constant: then no offset or deadband column.)
        extra = [np.sign(w1), q[:, 0]] + ([smooth_sign, np.ones_like(t)] if np.ptp(v) > 0
                                          else [])
        arm.append((a1, s * s * a1 + 2 * s * c * w1 * w2, c * a2 - s * w2**2, w1,
                    np.stack(extra, axis=1)))
        volts.append(smooth_v)
    if not arm:
        return None
    beta, t_beta = _regression(np.concatenate(pend), np.concatenate(pend_y))
    g_ratio, c_ratio, d_ratio = beta[:3]
    if not (t_beta[0] > T_CLEAR and t_beta[1] > T_CLEAR):
        return None  # the pendulum's own equation does not show its ratios
    if len({e.shape[1] for *_, e in arm}) > 1:  # some runs with a constant input, some not
        arm = [(*a[:4], a[4][:, :2]) for a in arm]
    cols = [np.column_stack([a1, x + c_ratio * y, w1, extra]) for a1, x, y, w1, extra in arm]
    coef, t_coef = _regression(np.concatenate(cols), np.concatenate(volts))
    a1, a2, a5 = coef[:3]
    if not (t_coef[0] > T_CLEAR and t_coef[1] > T_CLEAR):
        return None
    return np.array([a1, a2, c_ratio * a2, g_ratio * a2, max(a5, 0.0),
                     max(d_ratio, 0.0) * a2])


def _regression(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares coefficients of y on X and their t-statistics (zero where not finite)."""
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    dof = max(len(y) - X.shape[1], 1)
    s2 = float(np.sum((y - X @ coef) ** 2)) / dof
    se = np.sqrt(np.maximum(s2 * np.diag(np.linalg.pinv(X.T @ X)), 1e-300))
    t = coef / se
    return coef, np.where(np.isfinite(t), t, 0.0)


def simulable(theta: np.ndarray, dt: float, samples: float = 10.0) -> np.ndarray:
    """A start the fixed-step simulator can follow: the arm's and the pendulum's damping time
    constants (a1 / a5, a2 / a6) and the hanging pendulum's period 2 pi sqrt(a2 / (g a4))
    at least `samples` sample intervals, by raising the inertias, and coupling^2 at most
    0.9 a1 a2 (a mass matrix clearly positive definite). A start that already satisfies this
    is returned unchanged. (A bounded fit of a log in which the pendulum barely moves can put
    an inertia at its bound: time constants of a fraction of a sample, and the first
    simulation diverges.)"""
    a = theta.copy()
    T = samples * dt
    a[0] = max(a[0], T * a[4])
    a[1] = max(a[1], T * a[5], G * a[3] * (T / (2 * np.pi)) ** 2)
    if a[2] ** 2 > 0.9 * a[0] * a[1]:
        a[2] = np.sqrt(0.9 * a[0] * a[1])
    return a


def _lifted(theta: np.ndarray, dt: float) -> np.ndarray:
    """A regression's parameters as a start: damping lifted to a small positive value (the
    log parameterisation keeps it positive), a positive definite mass matrix, simulable."""
    theta = np.array(theta, dtype=float)
    theta[4:] = np.maximum(theta[4:], 1e-3 * theta[0])
    if theta[2] ** 2 >= theta[0] * theta[1]:
        theta[2] = 0.5 * np.sqrt(theta[0] * theta[1])
    return simulable(theta, dt)


def check_start(theta: np.ndarray) -> None:
    """A user's start must be positive and simulable (lab convention)."""
    if theta.shape != (6,):
        raise ValueError(f"`start` must be the parameters of one rig, got shape {theta.shape}.")
    for i in range(4):
        if not theta[i] > 0:
            raise ValueError(
                f"`start` has {PARAM_NAMES[i]} = {theta[i]:.4g}, but it must be positive in the "
                "lab convention; check the data's `Convention` (pendulum_zero, signs).")
    if theta[2] ** 2 >= theta[0] * theta[1]:
        # The mass matrix [[a1 + a2 s^2, a3 c], [a3 c, a2]] is singular at c = +-1 unless
        # a3^2 < a1 a2: the simulation of such a start fails at once.
        raise ValueError(
            f"`start` has coupling^2 = {theta[2]**2:.3g} >= arm_inertia * pendulum_inertia "
            f"= {theta[0] * theta[1]:.3g}: its mass matrix is not positive definite, so no "
            "motion can be simulated from it. Give a physical start.")


def as_start(start) -> Model:
    """A `Model` from what `fit_shooting` takes as `start` (a `Model`, `FurutaParams`, a fit
    result, or six numbers)."""
    if isinstance(getattr(start, "model", None), Model):
        return start.model
    if isinstance(start, Model):
        return start
    if not isinstance(start, FurutaParams):
        start = getattr(start, "params", start)
    if not isinstance(start, FurutaParams):
        start = FurutaParams.from_vector(start)
    return Model(start)


def candidates(start, trajs: list[Trajectory], effects, delay, dt: float
               ) -> dict[str, Model]:
    """The start `Model`s to choose from (with the effects and delay given), by where they
    came from: the user's `start` alone, else the energy fit and the equations of motion over
    each of `WINDOWS` (docs/design/estimation.md)."""
    if start is not None:
        base = as_start(start)
        theta = np.array(base.params.to_vector(), dtype=float)
        check_start(theta)
        theta[4:] = np.maximum(theta[4:], 1e-3 * theta[0])
        model = Model(FurutaParams.from_vector(theta), base.delay, base.effects)
        return {"given": as_model(model, delay=delay, effects=effects)}
    try:
        energy, spread = energy_start(trajs)
    except IdentifiabilityError as e:  # a constant input: the energy balance cannot place it
        energy, spread, refused = None, np.inf, e
    found = {}
    for window in WINDOWS:
        dynamic = dynamics_start(trajs, window)
        # A regression whose arm inertia is more than `SCALE` times off the energy fit's has
        # explained the input by its effect columns (a constant input), not by the motion.
        if dynamic is not None and (energy is None or 1 / SCALE < dynamic[0] / energy[0]
                                    < SCALE):
            found[f"equations of motion ({1e3 * window:.0f} ms)"] = dynamic
    if energy is None and not found:
        raise refused
    if energy is not None and (spread <= ENERGY_SPREAD or not found):
        found = {"energy fit": energy, **found}
    return {k: as_model(Model(FurutaParams.from_vector(_lifted(th, dt))), delay=delay,
                        effects=effects) for k, th in found.items()}


__all__ = ["candidates", "energy_start", "dynamics_start", "simulable", "as_start",
           "check_start", "WINDOWS"]
