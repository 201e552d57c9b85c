"""Velocity estimation from measured angles.

Estimators (NumPy/SciPy; they run before the jitted fits), all on the true sample times:
`"savgol"` (Savitzky-Golay, zero phase), `"butter"` (Butterworth forwards and backwards; jittered
stamps are resampled for it alone), `"kalman"` (an RTS smoother, quantisation noise step^2 / 12)
and `"diff"` (central differences). `sysid_jax.choose_velocity` picks one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import equinox as eqx
import numpy as np
from scipy import linalg, signal

from .._model.names import VELOCITY_METHODS as METHODS
from .._model.trajectory import Trajectory
from .quantise import smallest_change


class Options(Mapping):
    """An estimator's options: a read-only, hashable mapping (equal to the dict it copies), so
    that a setting is a static part of a pytree and can be hashed and compared."""

    __slots__ = ("_items",)

    def __init__(self, options: Mapping | None = None):
        self._items = dict(options or {})

    def __getitem__(self, key):
        return self._items[key]

    def __iter__(self):
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(frozenset(self._items.items()))

    def __repr__(self) -> str:
        return repr(self._items)


class AbstractVelocitySetting(eqx.Module):
    """A velocity estimator and its options, as both fits take it (`velocity=`): a
    `VelocitySetting`, or the `VelocityChoice` that `sysid_jax.choose_velocity` returns.

    **Fields:** `method` (one of `VELOCITY_METHODS`), `options` (its keyword arguments, see
    `velocity`), `reason` (why it was chosen, where it was; "" otherwise).
    """

    method: eqx.AbstractVar[str]
    options: eqx.AbstractVar[Mapping]
    reason: eqx.AbstractVar[str]

    def __check_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"velocity `method` must be one of {METHODS}, got {self.method!r}.")

    def describe(self) -> str:
        text = label(self.method, self.options)
        return f"{text} (auto: {self.reason})" if self.reason else text


class VelocitySetting(AbstractVelocitySetting):
    """A velocity estimator and its options, as both fits take it (`velocity=`). Final.

    `sysid_jax.choose_velocity` returns a `VelocityChoice`, which both fits take alike and which
    also says why.
    """

    method: str = eqx.field(default="savgol", static=True)
    options: Mapping = eqx.field(default=Options({"window": 0.02}), static=True,
                                 converter=Options)
    reason: str = eqx.field(default="", static=True)  # why it was chosen, where it was


def label(method: str, options: Mapping | None) -> str:
    """An estimator as people write it: "savgol (window=0.02)"."""
    if not options:
        return method
    parts = [f"{k}={v:g}" if isinstance(v, int | float) else f"{k}={v}"
             for k, v in dict(options).items()]
    return f"{method} ({', '.join(parts)})"


# Both fits' estimator when none is named: Savitzky-Golay over 20 ms. (`choose_velocity` keeps
# it unless the held-out data show another to predict significantly better.)
DEFAULT_VELOCITY = VelocitySetting("savgol", {"window": 0.02})


def as_setting(velocity: str | AbstractVelocitySetting, options: Mapping | None = None
               ) -> AbstractVelocitySetting:
    """`velocity=` as both fits take it: a method name (with `options`) or a setting."""
    if isinstance(velocity, AbstractVelocitySetting):
        if options:
            raise ValueError("pass `velocity_options` only with a method name, not with a "
                             "`VelocitySetting`, which carries its own options.")
        return velocity
    if velocity == "auto":
        raise ValueError(
            "`velocity='auto'` is a model selection: call `sysid_jax.choose_velocity(data)` and "
            "pass its result as `velocity=`.")
    if not isinstance(velocity, str):
        raise TypeError(f"`velocity` must be a method name {METHODS} or a VelocitySetting, got "
                        f"{type(velocity).__name__}.")
    if velocity == DEFAULT_VELOCITY.method and options is None:
        return DEFAULT_VELOCITY
    return VelocitySetting(velocity, dict(options or {}))


def _uniform(t: np.ndarray, rtol: float = 1e-6) -> bool:
    dt = np.diff(t)
    return bool(np.all(np.abs(dt - dt.mean()) <= rtol * dt.mean()))


def savgol_half(dt: float, window_s: float, order: int = 3) -> int:
    """Half width [samples] of the Savitzky-Golay window of about `window_s` [s] at sample
    interval `dt` (the window is 2 half + 1 samples, at least enough for `order`)."""
    return max(int(round(window_s / dt / 2)), (order + 2) // 2)


def savgol_derivative(t: np.ndarray, x: np.ndarray, window_s: float, order: int = 3,
                      deriv: int = 1) -> np.ndarray:
    """`deriv`-th derivative of `x` (time,) or (time, k) by a local polynomial fit of `order`."""
    n = t.shape[0]
    dt = float(np.mean(np.diff(t)))
    half = savgol_half(dt, window_s, order)
    win = 2 * half + 1
    if win > n:
        raise ValueError(
            f"the Savitzky-Golay window ({win} samples) is longer than the data ({n} samples); "
            "use a shorter `window`."
        )
    if _uniform(t):
        return signal.savgol_filter(x, win, order, deriv=deriv, delta=dt, axis=0, mode="interp")
    # Non-uniform: fit each centred window on the true time offsets.
    centres = np.clip(np.arange(n), half, n - 1 - half)
    idx = centres[:, None] + np.arange(-half, half + 1)[None, :]
    tau = (t[idx] - t[np.arange(n)][:, None]) / dt  # scaled for conditioning
    V = tau[..., None] ** np.arange(order + 1)  # (n, win, order+1)
    pinv = np.linalg.pinv(V)  # (n, order+1, win)
    xw = x[idx]  # (n, win, ...)
    coef = np.einsum("nw,nw...->n...", pinv[:, deriv, :], xw)
    return coef * math.factorial(deriv) / dt**deriv


def savgol_velocity(t: np.ndarray, x: np.ndarray, window_s: float, order: int = 3) -> np.ndarray:
    """First derivative of `x` (time,) or (time, k) by a local polynomial fit of `order`."""
    return savgol_derivative(t, x, window_s, order, deriv=1)


def butter_velocity(t: np.ndarray, x: np.ndarray, cutoff: float, order: int = 2) -> np.ndarray:
    """Central differences and zero-phase Butterworth smoothing (resampled if `t` jitters)."""
    uniform = _uniform(t)
    dt = float(np.mean(np.diff(t))) if uniform else float(np.median(np.diff(t)))
    fs = 1.0 / dt
    if not 0 < cutoff < fs / 2:
        raise ValueError(f"`cutoff` must be between 0 and the Nyquist rate {fs / 2:.4g} Hz, "
                         f"got {cutoff}.")
    sos = signal.butter(order, cutoff, fs=fs, output="sos")
    if uniform:
        return signal.sosfiltfilt(sos, np.gradient(x, t, axis=0), axis=0)
    grid = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt)) + 1)
    x2 = x.reshape(t.shape[0], -1)
    xg = np.stack([np.interp(grid, t, c) for c in x2.T], axis=1)
    vg = signal.sosfiltfilt(sos, np.gradient(xg, dt, axis=0), axis=0)
    # Beyond the last grid point (less than one interval) hold the last value.
    return np.stack([np.interp(t, grid, c) for c in vg.T], axis=1).reshape(x.shape)


def kalman_smooth(t: np.ndarray, x: np.ndarray, cutoff: float | None = None,
                  jerk: float | None = None, step: float | None = None) -> np.ndarray:
    """Smoothed (angle, velocity, acceleration) of `x` by the constant-acceleration RTS smoother.

    **Arguments:**

    - `t`: sample times [s], strictly increasing (any spacing).
    - `x`: samples, shape (time,) or (time, k); channels are smoothed independently.
    - `cutoff`: where the smoother halves the amplitude (-6 dB) [Hz]; or give `jerk`.
    - `jerk`: spectral density S of the white jerk [units^2 / s^5].
    - `step`: quantisation step [units] for R = step^2 / 12; default `smallest_change(x)`.

    **Returns:** an array of shape (time, 3) or (time, k, 3): angle, velocity, acceleration.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    n = t.shape[0]
    if n < 3:
        raise ValueError(f"the Kalman smoother needs at least 3 samples, got {n}.")
    dt_m = float(np.median(np.diff(t)))
    if (cutoff is None) == (jerk is None):
        raise ValueError("give exactly one of `cutoff` [Hz] and `jerk` [units^2/s^5].")
    if cutoff is None:
        step = smallest_change(x) if step is None else step
        if not (jerk > 0 and step > 0):
            raise ValueError(f"`jerk` and the quantisation `step` must be positive, got {jerk} "
                             f"and {step}; pass `step=` for data that is not quantised.")
        cutoff = (jerk / (step**2 / 12 * dt_m)) ** (1 / 6) / (2 * math.pi)
    if not cutoff > 0:
        raise ValueError(f"`cutoff` must be positive, got {cutoff}.")
    if n <= 2 * KALMAN_CHUNK:
        return _kalman_banded(t, x, cutoff, dt_m)
    # In overlapping pieces: the smoother's memory of a sample decays within a few periods of
    # its cut-off, so a piece's middle, `overlap` samples from its ends, is the whole record's
    # estimate (to 1e-8 of the velocity, measured: far below an encoder count's noise); one
    # banded system of a 2,000,000-sample record takes gigabytes.
    overlap = max(1000, int(math.ceil(20.0 / (2 * math.pi * cutoff * dt_m))))
    out = np.empty((*x.shape, 3))
    for a in range(0, n, KALMAN_CHUNK):
        b = min(a + KALMAN_CHUNK, n)
        lo, hi = max(a - overlap, 0), min(b + overlap, n)
        out[a:b] = _kalman_banded(t[lo:hi], x[lo:hi], cutoff, dt_m)[a - lo:b - lo]
    return out


#: Samples per piece of the Kalman smoother on long records (see `kalman_smooth`).
KALMAN_CHUNK = 100_000


def _kalman_banded(t: np.ndarray, x: np.ndarray, cutoff: float, dt_m: float) -> np.ndarray:
    """The smoother's mean as one banded least-squares solve (docs/design/signals-and-data.md)."""
    n = t.shape[0]
    # Work in time units of the median interval with R = 1: only S / (R dt) shapes the mean.
    s_tau = (2 * math.pi * cutoff * dt_m) ** 6
    d = np.diff(t) / dt_m  # (n-1,)
    F = np.zeros((n - 1, 3, 3))
    F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
    F[:, 0, 1] = F[:, 1, 2] = d
    F[:, 0, 2] = d**2 / 2
    # Inverse of the white-jerk process covariance S [[d^5/20, d^4/8, d^3/6], ..., [.., d]].
    Qi = np.stack([
        np.stack([720 / d**5, -360 / d**4, 60 / d**3], -1),
        np.stack([-360 / d**4, 192 / d**3, -36 / d**2], -1),
        np.stack([60 / d**3, -36 / d**2, 9 / d], -1),
    ], -2) / s_tau
    QiF = Qi @ F
    D = np.zeros((n, 3, 3))
    D[:-1] += np.swapaxes(F, 1, 2) @ QiF
    D[1:] += Qi
    D[:, 0, 0] += 1.0  # measurement H = [1, 0, 0], R = 1
    off = -np.swapaxes(QiF, 1, 2)  # block (k, k+1) of the normal matrix
    u = 5
    ab = np.zeros((u + 1, 3 * n))
    for a in range(3):
        for b in range(3):
            if a <= b:
                ab[u + a - b, 3 * np.arange(n) + b] = D[:, a, b]
            ab[u + a - b - 3, 3 * np.arange(1, n) + b] = off[:, a, b]
    x2 = x.reshape(n, -1)
    rhs = np.zeros((3 * n, x2.shape[1]))
    rhs[0::3] = x2
    sol = linalg.solveh_banded(ab, rhs, lower=False, check_finite=False).reshape(n, 3, -1)
    sol = np.moveaxis(sol, 1, -1) / np.array([1.0, dt_m, dt_m**2])
    return sol.reshape(*x.shape, 3)


def velocity(t, x, method: str = "savgol", **options) -> np.ndarray:
    """Velocity of the sampled signal `x` at times `t` with the named estimator.

    Options: savgol `window` [s] (0.02) and `order` (3); butter `cutoff` [Hz] (20) and `order`
    (2); kalman `cutoff` [Hz] (30) or `jerk` [rad^2/s^5], and `step` [rad] (estimated).
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.ndim != 1 or t.shape[0] != x.shape[0] or not np.all(np.diff(t) > 0):
        raise ValueError("velocity estimation needs strictly increasing 1-D times `t` with one "
                         f"per sample of `x`; got t of shape {t.shape}, x of shape {x.shape}.")
    if method == "savgol":
        return savgol_velocity(t, x, options.get("window", 0.02), options.get("order", 3))
    if method == "butter":
        return butter_velocity(t, x, options.get("cutoff", 20.0), options.get("order", 2))
    if method == "kalman":
        cutoff = options.get("cutoff", None if "jerk" in options else 30.0)
        return kalman_smooth(t, x, cutoff, options.get("jerk"), options.get("step"))[..., 1]
    if method == "diff":
        return np.gradient(x, t, axis=0)
    raise ValueError(f"velocity `method` must be one of {METHODS}, got {method!r}.")


def estimate_velocities(data: Trajectory, method: str | AbstractVelocitySetting = "savgol",
                        **options) -> Trajectory:
    """A copy of `data` (a `Trajectory`, batched and padded ones too) with `qd` estimated
    from `q`.

    `method`: a name (options: see `velocity`) or a `VelocitySetting`.
    """
    if isinstance(method, AbstractVelocitySetting):
        method, options = method.method, {**method.options, **options}
    t = np.asarray(data.t)
    q = np.asarray(data.q)
    mask = None if data.mask is None else np.asarray(data.mask)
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
    return data.with_velocities(qd)
