"""Velocity estimation from measured angles (NumPy/SciPy; runs before the jitted estimators).

- `"savgol"`: Savitzky-Golay differentiation (local polynomial least squares, zero phase).
  On a uniform grid this is `scipy.signal.savgol_filter(deriv=1)`; on jittered time stamps the
  same local fit is done on the actual times (no resampling).
- `"butter"`: central differences on the actual times, then a Butterworth low-pass applied
  forwards and backwards (`scipy.signal.sosfiltfilt`, zero phase). The filter is designed for
  the mean sample rate; on jittered stamps this treats samples as equally spaced for the
  filter only (the differences use the true times), which is stated in the result.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from ._trajectory import Trajectory

METHODS = ("savgol", "butter", "diff")


def _uniform(t: np.ndarray, rtol: float = 1e-6) -> bool:
    dt = np.diff(t)
    return bool(np.all(np.abs(dt - dt.mean()) <= rtol * dt.mean()))


def savgol_velocity(t: np.ndarray, x: np.ndarray, window_s: float, order: int = 3) -> np.ndarray:
    """First derivative of `x` (time,) or (time, k) by a local polynomial fit of `order`."""
    n = t.shape[0]
    dt = float(np.mean(np.diff(t)))
    half = max(int(round(window_s / dt / 2)), (order + 2) // 2)
    win = 2 * half + 1
    if win > n:
        raise ValueError(
            f"the Savitzky-Golay window ({win} samples) is longer than the data ({n} samples); "
            "use a shorter `window`."
        )
    if _uniform(t):
        return signal.savgol_filter(x, win, order, deriv=1, delta=dt, axis=0, mode="interp")
    # Non-uniform: fit each centred window on the true time offsets.
    centres = np.clip(np.arange(n), half, n - 1 - half)
    idx = centres[:, None] + np.arange(-half, half + 1)[None, :]
    tau = (t[idx] - t[np.arange(n)][:, None]) / dt  # scaled for conditioning
    V = tau[..., None] ** np.arange(order + 1)  # (n, win, order+1)
    pinv = np.linalg.pinv(V)  # (n, order+1, win)
    xw = x[idx]  # (n, win, ...)
    coef1 = np.einsum("nw,nw...->n...", pinv[:, 1, :], xw)
    return coef1 / dt


def butter_velocity(t: np.ndarray, x: np.ndarray, cutoff_hz: float, order: int = 2) -> np.ndarray:
    """Central differences on the true times, then zero-phase Butterworth smoothing."""
    fs = 1.0 / float(np.mean(np.diff(t)))
    if not 0 < cutoff_hz < fs / 2:
        raise ValueError(f"`cutoff` must be between 0 and the Nyquist rate {fs / 2:.4g} Hz, "
                         f"got {cutoff_hz}.")
    dx = np.gradient(x, t, axis=0)
    sos = signal.butter(order, cutoff_hz, fs=fs, output="sos")
    return signal.sosfiltfilt(sos, dx, axis=0)


def velocity(t, x, method: str = "savgol", **options) -> np.ndarray:
    """Velocity of the sampled signal `x` at times `t` with the named estimator."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if method == "savgol":
        return savgol_velocity(t, x, options.get("window", 0.02), options.get("order", 3))
    if method == "butter":
        return butter_velocity(t, x, options.get("cutoff", 20.0), options.get("order", 2))
    if method == "diff":
        return np.gradient(x, t, axis=0)
    raise ValueError(f"velocity `method` must be one of {METHODS}, got {method!r}.")


def estimate_velocities(traj: Trajectory, method: str = "savgol", **options) -> Trajectory:
    """A copy of `traj` with `qd` estimated from `q` (batched and padded trajectories too).

    Options: savgol `window` [s] (default 0.02) and `order` (3); butter `cutoff` [Hz] (20) and
    `order` (2).
    """
    t = np.asarray(traj.t)
    q = np.asarray(traj.q)
    mask = None if traj.mask is None else np.asarray(traj.mask)
    if t.ndim == 1:
        qd = velocity(t, q, method, **options)
    else:
        flat_t = t.reshape(-1, t.shape[-1])
        flat_q = q.reshape(-1, *q.shape[-2:])
        flat_m = None if mask is None else mask.reshape(-1, t.shape[-1])
        out = np.zeros_like(flat_q)
        for b in range(flat_t.shape[0]):
            n = flat_t.shape[1] if flat_m is None else int(flat_m[b].sum())
            out[b, :n] = velocity(flat_t[b, :n], flat_q[b, :n], method, **options)
        qd = out.reshape(q.shape)
    return traj.with_velocities(qd)
