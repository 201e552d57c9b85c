"""Velocity estimation from measured angles, and its automatic choice.

Estimators (NumPy/SciPy; they run before the jitted fits). All take the true sample times:

- `"savgol"`: Savitzky-Golay differentiation (local polynomial least squares, zero phase).
  On a uniform grid this is `scipy.signal.savgol_filter(deriv=1)`; on jittered time stamps the
  same local fit is done on the actual times (no resampling). The window is a number of samples
  (`window` seconds at the mean rate).
- `"butter"`: central differences, then a Butterworth low-pass applied forwards and backwards
  (`scipy.signal.sosfiltfilt`, zero phase). A recursive filter assumes equal spacing, so on
  jittered stamps the angles are first *resampled*: linearly interpolated onto a uniform grid at
  the median sample interval, filtered there, and the velocity is interpolated back (linearly) to
  the original times. Nothing else changes the time base.
- `"kalman"`: the Rauch-Tung-Striebel smoother of a constant-acceleration model (state angle,
  velocity, acceleration; white jerk of spectral density `S`), with measurement noise
  R = step^2 / 12 (uniform quantisation of an encoder with angle step `step`). Each interval is
  discretised with its own length, so jitter and gaps are exact. The smoother's mean is computed
  as the equivalent banded least-squares problem (the MAP estimate of the same Gauss-Markov
  model, identical to a forward Kalman filter plus RTS pass with a diffuse prior), which SciPy
  solves in O(n). Its steady-state (Wiener) response is H(f) = 1 / (1 + (f / f_c)^6), zero
  phase, half amplitude at f_c, with (2 pi f_c)^6 = S / (R dt): `cutoff` sets f_c directly,
  or `jerk` sets S and the quantisation step then decides the smoothing.
- `"diff"`: central differences (`numpy.gradient` on the true times), unsmoothed.

`choose_velocity` picks an estimator and its setting by how well the energy-identified model
predicts held-out data, never by smoothness.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, signal

from ._trajectory import Trajectory

METHODS = ("savgol", "butter", "kalman", "diff")


def _uniform(t: np.ndarray, rtol: float = 1e-6) -> bool:
    dt = np.diff(t)
    return bool(np.all(np.abs(dt - dt.mean()) <= rtol * dt.mean()))


def savgol_derivative(t: np.ndarray, x: np.ndarray, window_s: float, order: int = 3,
                      deriv: int = 1) -> np.ndarray:
    """`deriv`-th derivative of `x` (time,) or (time, k) by a local polynomial fit of `order`."""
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


def butter_velocity(t: np.ndarray, x: np.ndarray, cutoff_hz: float, order: int = 2) -> np.ndarray:
    """Central differences and zero-phase Butterworth smoothing (resampled if `t` jitters)."""
    uniform = _uniform(t)
    dt = float(np.mean(np.diff(t))) if uniform else float(np.median(np.diff(t)))
    fs = 1.0 / dt
    if not 0 < cutoff_hz < fs / 2:
        raise ValueError(f"`cutoff` must be between 0 and the Nyquist rate {fs / 2:.4g} Hz, "
                         f"got {cutoff_hz}.")
    sos = signal.butter(order, cutoff_hz, fs=fs, output="sos")
    if uniform:
        return signal.sosfiltfilt(sos, np.gradient(x, t, axis=0), axis=0)
    grid = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt)) + 1)
    x2 = x.reshape(t.shape[0], -1)
    xg = np.stack([np.interp(grid, t, c) for c in x2.T], axis=1)
    vg = signal.sosfiltfilt(sos, np.gradient(xg, dt, axis=0), axis=0)
    # Beyond the last grid point (less than one interval) hold the last value.
    return np.stack([np.interp(t, grid, c) for c in vg.T], axis=1).reshape(x.shape)


def quantisation_step(x: np.ndarray) -> float:
    """The smallest non-zero change between consecutive samples: the encoder step of `x`."""
    d = np.abs(np.diff(np.asarray(x, dtype=float), axis=0)).ravel()
    tiny = 1e-12 * max(float(np.max(np.abs(x))), 1.0)
    d = d[d > tiny]
    return float(d.min()) if d.size else 0.0


def kalman_smooth(t: np.ndarray, x: np.ndarray, cutoff_hz: float | None = None,
                  jerk: float | None = None, step: float | None = None) -> np.ndarray:
    """Smoothed (angle, velocity, acceleration) of `x` by the constant-acceleration RTS smoother.

    **Arguments:**

    - `t`: sample times [s], strictly increasing (any spacing).
    - `x`: samples, shape (time,) or (time, k); channels are smoothed independently.
    - `cutoff_hz`: where the smoother halves the amplitude (-6 dB) [Hz]; or give `jerk`.
    - `jerk`: spectral density S of the white jerk [units^2 / s^5].
    - `step`: quantisation step [units] for R = step^2 / 12; default `quantisation_step(x)`.

    **Returns:** an array of shape (time, 3) or (time, k, 3): angle, velocity, acceleration.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    n = t.shape[0]
    if n < 3:
        raise ValueError(f"the Kalman smoother needs at least 3 samples, got {n}.")
    dt_m = float(np.median(np.diff(t)))
    if (cutoff_hz is None) == (jerk is None):
        raise ValueError("give exactly one of `cutoff` [Hz] and `jerk` [units^2/s^5].")
    if cutoff_hz is None:
        step = quantisation_step(x) if step is None else step
        if not (jerk > 0 and step > 0):
            raise ValueError(f"`jerk` and the quantisation `step` must be positive, got {jerk} "
                             f"and {step}; pass `step=` for data that is not quantised.")
        cutoff_hz = (jerk / (step**2 / 12 * dt_m)) ** (1 / 6) / (2 * math.pi)
    if not cutoff_hz > 0:
        raise ValueError(f"`cutoff` must be positive, got {cutoff_hz}.")
    # Work in time units of the median interval with R = 1: only S / (R dt) shapes the mean.
    s_tau = (2 * math.pi * cutoff_hz * dt_m) ** 6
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


def estimate_velocities(traj: Trajectory, method: str = "savgol", **options) -> Trajectory:
    """A copy of `traj` with `qd` estimated from `q` (batched and padded trajectories too).

    Options: see `velocity`.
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


# ------------------------------------------------------------------ automatic choice

DEFAULT_CANDIDATES: tuple[tuple[str, dict], ...] = (
    *(("savgol", {"window": w}) for w in (0.01, 0.015, 0.02, 0.03, 0.04)),
    *(("butter", {"cutoff": c}) for c in (20.0, 30.0, 50.0, 80.0)),
    *(("kalman", {"cutoff": c}) for c in (15.0, 20.0, 30.0, 45.0)),
)


# fit_energy's estimator when the held-out data cannot show another one to be better.
PREFERRED_VELOCITY: tuple[str, dict] = ("savgol", {"window": 0.02})


@dataclass(frozen=True)
class VelocityChoice:
    """What `choose_velocity` chose, and why.

    **Fields:**

    - `method`, `options`: the chosen estimator (pass as `velocity=`, `velocity_options=`).
    - `scores`: one dict per candidate: `method`, `options`, `score` (RMS k-step-ahead angle
      prediction error on the held-out data [rad]; inf where the fit failed), `excess` (the
      mean log ratio of its block errors to the best candidate's, in standard errors: 0 for
      the best),
      `admissible` (not significantly worse than the best) and `theta`.
    - `reason`: why the chosen one was chosen, in words.
    - `horizon`, `n_windows`: prediction horizon [s] and number of held-out windows scored.
    """

    method: str
    options: dict
    scores: tuple[dict, ...] = field(repr=False)
    reason: str
    horizon: float
    n_windows: int

    def table(self) -> str:
        """The scores as text, best first; `*` marks the choice, `~` the admissible others."""
        rows = sorted(self.scores, key=lambda s: s["score"])
        mark = lambda s: "*" if (s["method"], s["options"]) == (self.method, self.options) \
            else ("~" if s["admissible"] else " ")  # noqa: E731
        return "\n".join(f"{mark(s)} {s['method']:>7} {s['options']!s:<22} {s['score']:.6e} "
                         f"({s['excess']:+.1f} SE)" for s in rows)


def _as_list(data) -> list[Trajectory]:
    if isinstance(data, Trajectory):
        return data.unpad() if data.batch_shape else [data]
    return list(data)


def choose_velocity(
    data: Trajectory | Sequence[Trajectory],
    candidates: Sequence[tuple[str, dict]] | None = None,
    *,
    holdout: float = 0.3,
    horizon: float = 0.5,
    observe: float = 0.05,
    spacing: float = 0.1,
    prefer: tuple[str, dict] | None = PREFERRED_VELOCITY,
    fit_options: dict | None = None,
) -> VelocityChoice:
    """Choose the velocity estimator by how well the identified model predicts held-out data.

    Two-way hold-out in time: each experiment's last `holdout` fraction is predicted by the
    model fitted (`fit_energy`) on the rest, and its first `holdout` fraction by the model fitted
    on the rest; each fit is one contiguous piece, as the final fit on the whole record is.
    Velocities are estimated once on the whole record per candidate. Windows start every
    `spacing` seconds in the held-out parts; in each, the model's state is fitted to the
    first `observe` seconds of angles and the model predicts the next `horizon` seconds
    (`sysid_jax._predict`). The score is the RMS angle prediction error; smoothness plays no
    part.

    The rule: the candidates whose mean squared prediction error exceeds the best one's by
    less than two standard errors (paired on the log of the errors of blocks of windows
    `horizon` long) are
    *admissible*: the held-out data cannot tell them apart. Among them `prefer` (the energy
    fit's long-standing default) is kept if it is admissible, otherwise the best score wins.
    Picking the minimum score outright does worse: on 2048 counts/rev at 1 kHz the good
    settings' scores differ by a few percent, less than their noise, and the minimum lands on
    a setting with about twice the parameter error of the best on average (tests/test_signals.py
    measures both over encoder offsets).

    **Arguments:**

    - `data`: one experiment, a batch, or a list (angles only; velocities are ignored).
    - `candidates`: (method, options) pairs; default `DEFAULT_CANDIDATES` (5 Savitzky-Golay
      windows, 4 Butterworth and 4 Kalman cut-offs). Cut-offs above 0.45 times the sample rate
      are skipped.
    - `holdout`: fraction held out at each end (0 < holdout <= 0.5).
    - `horizon`, `observe`, `spacing`: prediction windows [s] (see above).
    - `prefer`: the candidate kept while admissible; None to always take the best score.
    - `fit_options`: keyword arguments for `fit_energy` (rows, window, quadrature, stride, ...),
      as for the fit the choice serves; by default those of a fit on estimated velocities.

    **Returns:** a `VelocityChoice`.
    """
    from ._energy import auto_stride, default_quadrature, fit_energy
    from ._lstsq import IdentifiabilityError, IllConditionedWarning
    from ._model import FurutaParams
    from ._predict import cut_windows, kstep_errors

    if not 0 < holdout <= 0.5:
        raise ValueError(f"`holdout` must be in (0, 0.5], got {holdout}.")
    trajs = [tr.to_seed() for tr in _as_list(data)]
    hold = trajs[0].hold
    test = [[], []]  # per fold: the held-out pieces
    fit_slices = [[], []]  # per fold: each experiment's fitted piece
    for i, tr in enumerate(trajs):
        n = tr.n_samples
        m = int(round(holdout * n))
        dt = float(np.median(np.diff(np.asarray(tr.t))))
        if m * dt < observe + horizon + dt:
            raise ValueError(
                f"experiment {i} has {n} samples: too few to hold out {holdout:.0%} for windows "
                f"of `observe` + `horizon` = {observe + horizon:.3g} s; use a shorter `horizon`."
            )
        # fold 0: fit on the start, score the end; fold 1: fit on the end, score the start.
        for f, (fitted, held) in enumerate(((slice(0, n - m), slice(n - m, n)),
                                            (slice(m, n), slice(0, m)))):
            fit_slices[f].append(fitted)
            test[f].append(Trajectory(tr.t[held], tr.q[held], tr.v[held], hold=hold))
    windows = [cut_windows(test[f], horizon=horizon, observe=observe, step=spacing)
               for f in range(2)]
    fs = 1.0 / float(np.median(np.diff(np.asarray(trajs[0].t))))
    cands = [(mth, dict(o)) for mth, o in (DEFAULT_CANDIDATES if candidates is None
                                           else candidates)
             if not (mth in ("butter", "kalman") and o.get("cutoff", 0) >= 0.45 * fs)]
    if not cands:
        raise ValueError("no velocity candidate is usable at this sample rate; pass `candidates`.")
    fit_options = dict(fit_options or {})
    # The candidates' velocities are estimates: fit them as fit_energy fits its own (four-point
    # quadrature, a row at every sample), not as given velocities, whose automatic row spacing
    # is 10 ms. Scored with rows 10 ms apart the choice drifts to noisier settings (on 2048
    # counts/rev, 1 kHz, one of 20 encoder offsets chose Savitzky-Golay 10 ms, and the final
    # fit, with a row at every sample, ended at 0.5 % instead of 0.1 %).
    if fit_options.get("quadrature") is None:
        fit_options["quadrature"] = default_quadrature(estimated=True)
    if fit_options.get("stride", "auto") == "auto":
        fit_options["stride"] = auto_stride(trajs[0], estimated=True)
    n_win = sum(w.t.shape[0] for w in windows)
    thetas = np.full((len(cands), 2, 6), np.nan)
    mse = np.full((len(cands), n_win), np.inf)
    for c, (mth, o) in enumerate(cands):
        with_v = [estimate_velocities(tr, mth, **o) for tr in trajs]
        per = []
        for f in range(2):
            parts = [Trajectory(tr.t[s_], tr.q[s_], tr.v[s_], tr.qd[s_], hold=hold)
                     for tr, s_ in zip(with_v, fit_slices[f], strict=True)]
            try:
                with warnings.catch_warnings():  # the final fit warns, not these
                    warnings.simplefilter("ignore", IllConditionedWarning)
                    fit = fit_energy(parts, velocity=None, **fit_options)
                thetas[c, f] = np.asarray(fit.theta)
            except IdentifiabilityError:
                break
            err = kstep_errors(FurutaParams.from_vector(thetas[c, f]), windows[f],
                               zoh=hold == "zoh")
            with np.errstate(over="ignore", invalid="ignore"):  # a diverged prediction: inf
                per.append(np.nan_to_num(np.mean(err**2, axis=(1, 2)), nan=np.inf))
        else:
            mse[c] = np.concatenate(per)
    ok = np.all(np.isfinite(mse), axis=1)
    pref = next((c for c, cand in enumerate(cands) if prefer is not None
                 and cand == (prefer[0], dict(prefer[1]))), None)
    if not ok.any():
        if pref is None:
            raise IdentifiabilityError(
                "no velocity candidate gave a usable energy fit on the held-out split (the "
                "data may be too weak to identify the rig); pass `prefer` to fall back.")
        return VelocityChoice(
            cands[pref][0], cands[pref][1],
            tuple({"method": mth, "options": o, "score": np.inf, "excess": np.inf,
                   "admissible": False, "theta": th.mean(0)}
                  for (mth, o), th in zip(cands, thetas, strict=True)),
            "kept the preferred setting: no candidate's held-out prediction was usable (the "
            "fits on part of the data failed or their predictions diverged)", horizon, n_win)
    score = np.sqrt(np.mean(mse, axis=1))
    best = int(np.argmin(score))
    # Paired comparison with the best over blocks of consecutive windows about `horizon` long
    # (windows `spacing` apart overlap, so single windows are not independent).
    g = max(int(round(horizon / spacing)), 1)
    blocks = []
    for w, f0 in ((windows[0], 0), (windows[1], windows[0].t.shape[0])):
        k = w.t.shape[0] // g * g
        blocks.append(mse[:, f0:f0 + k].reshape(len(cands), -1, g).mean(-1) if k else
                      mse[:, f0:f0 + w.t.shape[0]].mean(-1, keepdims=True))
    blocks = np.concatenate(blocks, axis=1)
    # On the log of the block errors: ratios are far more even across blocks than differences
    # (one badly predicted swing would otherwise drown a consistent 8-fold excess in its noise).
    with np.errstate(invalid="ignore", divide="ignore"):
        diff = np.log(blocks) - np.log(blocks[best])[None]
        se = diff.std(axis=1, ddof=1) / np.sqrt(diff.shape[1]) if diff.shape[1] > 1 else \
            np.full(len(cands), np.inf)
        excess = np.where(diff.mean(1) == 0, 0.0, diff.mean(1) / se)
    excess = np.where(ok, excess, np.inf)
    admissible = excess < 2.0
    if pref is not None and admissible[pref]:
        chosen = pref
        reason = (f"kept the preferred {cands[pref][0]} {cands[pref][1]}: its held-out error is "
                  f"within two standard errors of the best ({excess[pref]:.1f} SE)")
    else:
        chosen = best
        reason = "the best held-out prediction"
        if pref is not None:
            reason += (f"; the preferred {cands[pref][0]} {cands[pref][1]} is "
                       f"{excess[pref]:.1f} standard errors worse")
    scores = tuple({"method": mth, "options": o, "score": float(sc), "excess": float(ex),
                    "admissible": bool(ad), "theta": th.mean(0)}
                   for (mth, o), sc, ex, ad, th in zip(cands, score, excess, admissible, thetas,
                                                       strict=True))
    return VelocityChoice(cands[chosen][0], cands[chosen][1], scores, reason, horizon, n_win)
