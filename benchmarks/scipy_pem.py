"""The naive prediction-error baseline a user reported: scipy `least_squares` over short RK4
predictions from filtered states.

Every window of `horizon` seconds starts from the state a Savitzky-Golay filter gives at its
first sample (smoothed angles and their derivative) and is predicted by fixed-step RK4 in NumPy,
vectorised over all windows at once; the residuals are the predicted minus the measured angles
at the window's samples. `scipy.optimize.least_squares` (dogbox, 2-point finite differences)
moves the unknowns:

- the six base parameters, as logarithms (they are positive in the lab convention);
- with `friction=True`, the arm's Coulomb friction Fc [V-equivalent], torque
  -Fc tanh(q1d / 0.05) (the library's `CoulombArm`), bounded below by 0;
- with `delay=True`, the input delay tau [s], bounded to [0, one sample interval): the motor
  sees v[k-1] on [t_k, t_k + tau) and v[k] after, and each sample interval is stepped in two
  parts split at that instant (`substeps` RK4 steps each), so the prediction is exact in the
  hold and smooth in tau.

The window start states are not unknowns: that is what makes the method naive (and fast). Their
velocity errors (quantisation, the filter's lag) bias the parameters; the library's multiple
shooting fits them instead.

Needs only NumPy and SciPy (no JAX).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

G = 9.81  # as sysid_jax.G
COULOMB_EPS = 0.05  # rad/s, as sysid_jax._model.effects.COULOMB_EPS


def accelerations(theta, friction, q2, w1, w2, u):
    """(q1dd, q2dd) of the Furuta pendulum (REFERENCE.md section 1, lab convention) with
    Coulomb arm friction, for arrays of states and inputs (any common shape)."""
    a1, a2, a3, a4, a5, a6 = theta
    s = np.sin(q2)
    c = np.cos(q2)
    m11 = a1 + a2 * s * s
    m12 = a3 * c
    f1 = u - a5 * w1 - 2.0 * a2 * s * c * w1 * w2 + a3 * s * w2 * w2
    if friction:
        f1 = f1 - friction * np.tanh(w1 / COULOMB_EPS)
    f2 = -a6 * w2 + a2 * s * c * w1 * w1 + a4 * G * s
    det = m11 * a2 - m12 * m12
    return (a2 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det


def _rk4(theta, friction, x, u, h, n):
    """`n` RK4 steps of size `h` (a scalar) from the states `x` = (q1, q2, w1, w2) under the
    held inputs `u`."""

    def f(q1, q2, w1, w2):
        a, b = accelerations(theta, friction, q2, w1, w2, u)
        return w1, w2, a, b

    for _ in range(n):
        k1 = f(*x)
        k2 = f(*(xi + 0.5 * h * ki for xi, ki in zip(x, k1)))
        k3 = f(*(xi + 0.5 * h * ki for xi, ki in zip(x, k2)))
        k4 = f(*(xi + h * ki for xi, ki in zip(x, k3)))
        x = tuple(xi + (h / 6.0) * (p + 2.0 * q + 2.0 * r + s)
                  for xi, p, q, r, s in zip(x, k1, k2, k3, k4))
    return x


class Windows:
    """All prediction windows of a list of runs, as arrays (windows on the first axis)."""

    def __init__(self, trajs, horizon, stride, savgol_window, savgol_order):
        x0, v_prev, v_cur, target = [], [], [], []
        dts = set()
        for tr in trajs:
            t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
            if getattr(tr, "hold", "zoh") != "zoh":
                raise ValueError("`fit_pem` needs zero-order-hold data.")
            dt = float(np.median(np.diff(t)))
            dts.add(round(dt, 12))
            steps = int(round(horizon / dt))
            if steps < 1:
                raise ValueError(f"`horizon` ({horizon} s) is shorter than one sample ({dt} s).")
            qs = savgol_filter(q, savgol_window, savgol_order, axis=0)
            ws = savgol_filter(q, savgol_window, savgol_order, deriv=1, delta=dt, axis=0)
            # Start at sample 1: the first interval's delayed input, v[-1], is unknown.
            starts = np.arange(1, q.shape[0] - steps, stride)
            idx = starts[:, None] + np.arange(steps)[None, :]  # intervals k .. k + steps - 1
            x0.append(np.concatenate([qs[starts], ws[starts]], axis=1))
            v_prev.append(v[idx - 1])
            v_cur.append(v[idx])
            target.append(q[idx + 1])
        if len(dts) != 1:
            raise ValueError(f"all runs must share one sample interval, got {sorted(dts)}.")
        self.dt = dts.pop()
        self.x0 = np.concatenate(x0)  # (windows, 4)
        self.v_prev = np.concatenate(v_prev)  # (windows, steps)
        self.v_cur = np.concatenate(v_cur)
        self.target = np.concatenate(target)  # (windows, steps, 2)

    def predict(self, theta, friction, delay, substeps):
        """Predicted angles (windows, steps, 2)."""
        x = tuple(self.x0[:, i] for i in range(4))
        out = np.empty_like(self.target)
        for j in range(self.target.shape[1]):
            # The sample interval in two parts split where the delayed input switches; the
            # first part has length `delay` (possibly 0, a no-op).
            x = _rk4(theta, friction, x, self.v_prev[:, j], delay / substeps, substeps)
            x = _rk4(theta, friction, x, self.v_cur[:, j], (self.dt - delay) / substeps, substeps)
            out[:, j, 0] = x[0]
            out[:, j, 1] = x[1]
        return out


def fit_pem(
    trajs,
    start_theta,
    horizon: float = 0.2,
    *,
    stride: int | None = None,
    friction: bool = True,
    delay: bool = True,
    start_friction: float = 0.0,
    start_delay: float = 0.0,
    substeps: int = 2,
    savgol_window: int = 5,
    savgol_order: int = 3,
    method: str = "dogbox",
    max_nfev: int | None = 200,
    verbose: int = 0,
) -> dict:
    """Fit the model by prediction error over `horizon`-second windows (see the module).

    **Arguments:**

    - `trajs`: a list of `sysid_jax.Trajectory` (angles and input; lab convention, zero-order
      hold, one common sample interval). Velocities, if present, are ignored.
    - `start_theta`: starting six parameters (a `FurutaParams` or a vector in the lab's order),
      all positive.
    - `horizon`: prediction window [s] (0.2 s = 25 samples at 125 Hz).
    - `stride`: samples between window starts; default one window per `horizon`
      (non-overlapping: every sample is predicted once).
    - `friction`, `delay`: also fit the arm's Coulomb friction and the input delay (below one
      sample), starting from `start_friction` [V] and `start_delay` [s].
    - `substeps`: RK4 steps on either side of the delayed switch within a sample interval.
    - `savgol_window`, `savgol_order`: the Savitzky-Golay filter of the window start states.
    - `method`, `max_nfev`, `verbose`: passed to `scipy.optimize.least_squares`. "dogbox"
      by default: with friction and delay starting on their lower bound 0 (the shooting fit's
      start), "trf" stalls (its Coleman-Li scaling shrinks the step; on 10 twin runs it stopped
      after 2 evaluations at the start), dogbox does not.

    **Returns:** a dict with `theta` (six parameters, ndarray), `friction` [V], `delay` [s],
    `seconds` (wall time of the whole fit), `nfev`, `njev`, `success`, `status`, `message`,
    `cost` (half the sum of squared residuals, rad^2), `rms` [rad], `n_windows`,
    `n_residuals`.
    """
    if hasattr(start_theta, "to_vector"):
        start_theta = start_theta.to_vector()
    theta0 = np.asarray(start_theta, dtype=float).reshape(-1)
    if theta0.shape != (6,):
        raise ValueError(f"`start_theta` must hold six parameters, got shape {theta0.shape}.")
    if not np.all(theta0 > 0):
        raise ValueError(f"`start_theta` must be positive (log-parameterised), got {theta0}.")
    if savgol_window % 2 == 0 or savgol_window <= savgol_order:
        raise ValueError("`savgol_window` must be odd and larger than `savgol_order`, got "
                         f"{savgol_window} and {savgol_order}.")
    start = time.perf_counter()
    trajs = list(trajs)
    if stride is None:
        stride = max(1, int(round(horizon / float(np.median(np.diff(np.asarray(trajs[0].t)))))))
    if stride < 1:
        raise ValueError(f"`stride` must be a positive number of samples, got {stride}.")
    windows = Windows(trajs, horizon, stride, savgol_window, savgol_order)
    dt = windows.dt
    # Unknowns: log(theta / theta0), then friction / 0.05 V and delay / dt (scaled to ~1).
    fc_scale, tau_scale = 0.05, dt
    z0 = [np.zeros(6)]
    lower, upper = [np.full(6, -np.inf)], [np.full(6, np.inf)]
    if friction:
        z0.append([max(start_friction, 0.0) / fc_scale])
        lower.append([0.0])
        upper.append([np.inf])
    if delay:
        tau_max = 0.999 * dt
        z0.append([min(max(start_delay, 0.0), tau_max) / tau_scale])
        lower.append([0.0])
        upper.append([tau_max / tau_scale])
    z0, lower, upper = (np.concatenate(a) for a in (z0, lower, upper))

    def unpack(z):
        theta = theta0 * np.exp(z[:6])
        i = 6
        fc = tau = 0.0
        if friction:
            fc, i = z[i] * fc_scale, i + 1
        if delay:
            tau = z[i] * tau_scale
        return theta, fc, tau

    def residuals(z):
        theta, fc, tau = unpack(z)
        return (windows.predict(theta, fc, tau, substeps) - windows.target).reshape(-1)

    sol = least_squares(residuals, z0, bounds=(lower, upper), method=method, x_scale=1.0,
                        max_nfev=max_nfev, verbose=verbose)
    theta, fc, tau = unpack(sol.x)
    n_res = sol.fun.size
    return {
        "theta": theta,
        "friction": float(fc) if friction else None,
        "delay": float(tau) if delay else None,
        "seconds": time.perf_counter() - start,
        "nfev": int(sol.nfev),
        "njev": int(sol.njev) if sol.njev is not None else None,
        "success": bool(sol.success),
        "status": int(sol.status),
        "message": str(sol.message),
        "cost": float(sol.cost),
        "rms": float(np.sqrt(2.0 * sol.cost / n_res)),
        "n_windows": int(windows.x0.shape[0]),
        "n_residuals": int(n_res),
    }
