"""Where a model and a measurement disagree: by equation, over time, over state, over frequency.

The local measure is the *force residual* of the k-step predictions (`sysid_jax._predict`): over
each prediction window the angle error r = q_measured - q_predicted is smooth (the model's own
trajectory is) plus quantisation noise, and M(q) r'' (r'' by Savitzky-Golay along the window) is,
to first order over a short horizon, the generalised force the model is missing, divided by k,
so in volts of motor input, for each equation of motion. A missing effect leaves its signature
there (Coulomb friction: a step with the sign of that joint's speed; an input offset: a constant
in the arm equation) without the bias that differentiating the measured angles themselves
twice would add. It is judged in bins of the state: a region is strong when the mean residual
there is many standard errors from zero (its `z`), and the ranking is by how large that mean is.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy import signal

from ._model import FurutaParams, mass_and_forces

JOINTS = ("arm", "pendulum")


def force_residuals(params: FurutaParams, windows, errors: np.ndarray, smooth: float = 0.06
                    ) -> dict[str, np.ndarray]:
    """Force residuals along the horizons of prediction windows (`sysid_jax._predict`).

    **Arguments:** `params` (the nominal model), `windows` (`Windows`), `errors` (W, k, 2)
    measured minus predicted angles over each horizon, `smooth` the Savitzky-Golay window [s].

    **Returns:** NumPy arrays `t`, `q`, `qd` (seed convention), `v`, `e` (samples, 2): the force
    residual of the (arm, pendulum) equation [V], and `window` (which window each sample is
    from), with the filter's edge samples dropped.
    """
    dt = windows.dt
    half = max(int(round(smooth / dt / 2)), 3)
    win = 2 * half + 1
    k = errors.shape[1]
    if k <= 2 * win:
        raise ValueError(f"the horizon ({k} samples) is too short to smooth over {win} samples.")
    rdd = signal.savgol_filter(errors, win, 3, deriv=2, delta=dt, axis=1)
    sl = slice(windows.observe + 1, None)
    q = windows.q[:, sl]
    qd = signal.savgol_filter(q, win, 3, deriv=1, delta=dt, axis=1)
    v = windows.vext[:, windows.margin:][:, sl]

    def mass(qk):
        M, _ = mass_and_forces(params, qk, jnp.zeros(2), 0.0)
        return M

    M = np.asarray(jax.jit(jax.vmap(mass))(jnp.asarray(q.reshape(-1, 2)))).reshape(*q.shape, 2)
    e = np.einsum("wkij,wkj->wki", M, rdd)
    keep = slice(half, k - half)
    widx = np.broadcast_to(np.arange(errors.shape[0])[:, None], errors.shape[:2])
    take = lambda a: a[:, keep].reshape(-1, *a.shape[2:])  # noqa: E731
    return {"t": take(windows.t[:, sl]), "q": take(q), "qd": take(qd), "v": take(v),
            "e": take(e), "window": take(widx), "correlation_samples": win}


@dataclass(frozen=True)
class Region:
    """One bin of the state space and the mean force residual of one equation there."""

    equation: str
    feature: str
    label: str
    share: float  # fraction of samples in the bin
    mean: float  # mean residual in the bin [V]
    z: float  # mean over its standard error (samples within a filter window counted once)

    def words(self) -> str:
        sign = "positive" if self.mean > 0 else "negative"
        return (f"{self.equation} equation, {self.label} ({100 * self.share:.0f} % of samples; "
                f"residual {sign}, {abs(self.mean):.3g} V, {abs(self.z):.0f} standard errors)")


def _bins(x: dict[str, np.ndarray]) -> list[tuple[str, str, np.ndarray]]:
    w1, w2 = x["qd"][:, 0], x["qd"][:, 1]
    v = x["v"]
    # Pendulum angle from upright, folded to [0, pi].
    ang = np.abs(np.angle(np.exp(1j * x["q"][:, 1])))
    out = []
    for lo, hi, name in ((0.0, 0.5, "arm nearly still"), (0.5, 3.0, "low arm speed"),
                         (3.0, np.inf, "high arm speed")):
        for sgn, word in ((1, "positive"), (-1, "negative")):
            out.append(("arm speed", f"{name}, {word} direction",
                        (np.abs(w1) >= lo) & (np.abs(w1) < hi) & (sgn * w1 >= 0)))
    for lo, hi, name in ((0.0, 1.0, "pendulum nearly still"), (1.0, 5.0, "low pendulum speed"),
                         (5.0, np.inf, "high pendulum speed")):
        for sgn, word in ((1, "positive"), (-1, "negative")):
            out.append(("pendulum speed", f"{name}, {word} direction",
                        (np.abs(w2) >= lo) & (np.abs(w2) < hi) & (sgn * w2 >= 0)))
    for lo, hi, name in ((0, np.pi / 6, "pendulum near upright"),
                         (np.pi / 6, 5 * np.pi / 6, "pendulum sideways"),
                         (5 * np.pi / 6, np.pi + 1e-9, "pendulum hanging")):
        out.append(("pendulum angle", name, (ang >= lo) & (ang < hi)))
    for lo, hi, name in ((0.0, 0.5, "small input (|v| < 0.5 V)"), (0.5, 2.0, "moderate input"),
                         (2.0, np.inf, "large input (|v| > 2 V)")):
        out.append(("input size", name, (np.abs(v) >= lo) & (np.abs(v) < hi)))
    moving = np.abs(w1) > 0.5
    out.append(("input vs arm motion", "input opposing the arm's motion",
                moving & (np.sign(v) != np.sign(w1)) & (np.abs(v) > 0.1)))
    out.append(("input vs arm motion", "input along the arm's motion",
                moving & (np.sign(v) == np.sign(w1)) & (np.abs(v) > 0.1)))
    return out


def state_regions(x: dict[str, np.ndarray], min_share: float = 0.02) -> list[Region]:
    """Every (equation, bin) region with enough samples, largest significant mean first."""
    regions = []
    corr = max(int(x.get("correlation_samples", 1)), 1)
    for j, eq in enumerate(JOINTS):
        e = x["e"][:, j]
        sd = float(np.std(e)) or 1.0
        for feature, label, m in _bins(x):
            n = int(m.sum())
            share = n / max(e.size, 1)
            if share < min_share:
                continue
            mean = float(np.mean(e[m]))
            regions.append(Region(eq, feature, label, share, mean,
                                  mean / (sd / np.sqrt(max(n / corr, 1.0)))))
    return sorted(regions, key=lambda r: -(abs(r.mean) * (abs(r.z) > 3)))


def _merge_directions(regions: list[Region], z: float = 3.0) -> list[str]:
    """Significant regions in words, folding '..., positive/negative direction' pairs."""
    strong = [r for r in regions if abs(r.z) >= z]
    words, used = [], set()
    for r in strong:
        if (r.equation, r.label) in used:
            continue
        base, _, direction = r.label.rpartition(", ")
        if direction in ("positive direction", "negative direction"):
            other = f"{base}, {'negative' if direction.startswith('positive') else 'positive'} " \
                    "direction"
            twin = next((s for s in strong if s.label == other and s.equation == r.equation),
                        None)
            if twin is not None:
                used |= {(r.equation, r.label), (r.equation, other)}
                flips = np.sign(r.mean) != np.sign(twin.mean)
                tail = (", both directions, the residual opposing the motion"
                        if flips and (r.mean < 0) == direction.startswith("positive")
                        else ", both directions, the residual changing sign with the direction"
                        if flips else ", both directions, the residual of one sign")
                words.append(f"{r.equation} equation, {base}{tail} "
                             f"(up to {max(abs(r.mean), abs(twin.mean)):.3g} V)")
                continue
        used.add((r.equation, r.label))
        words.append(r.words())
    return words


BANDS = ((0.0, 6.0), (6.0, 20.0), (20.0, 60.0), (60.0, np.inf))


def frequency_bands(x: dict[str, np.ndarray], dt: float) -> dict[str, list[dict]]:
    """Share of each equation's force-residual power per frequency band, and its coherence with
    the input: periodograms averaged over the prediction windows (a window of ~0.17 s resolves
    ~6 Hz, hence the coarse bands)."""
    ids = x["window"]
    segs = [np.flatnonzero(ids == w) for w in np.unique(ids)]
    n = min(len(s) for s in segs)
    E = np.stack([x["e"][s[:n]] for s in segs])  # (W, n, 2)
    V = np.stack([x["v"][s[:n]] for s in segs])  # (W, n)
    E = signal.detrend(E, axis=1)
    V = signal.detrend(V, axis=1)
    f = np.fft.rfftfreq(n, dt)
    FE = np.fft.rfft(E * np.hanning(n)[None, :, None], axis=1)
    FV = np.fft.rfft(V * np.hanning(n)[None, :], axis=1)
    out = {}
    for j, eq in enumerate(JOINTS):
        pee = np.mean(np.abs(FE[..., j]) ** 2, axis=0)
        pvv = np.mean(np.abs(FV) ** 2, axis=0)
        pev = np.mean(FE[..., j] * np.conj(FV), axis=0)
        coh = np.abs(pev) ** 2 / np.maximum(pee * pvv, 1e-300)
        total = float(np.sum(pee[1:])) or 1.0
        rows = []
        for lo, hi in BANDS:
            m = (f >= max(lo, f[1])) & (f < hi)
            if not m.any():
                continue
            rows.append({"band_hz": [lo, None if not np.isfinite(hi) else hi],
                         "power_share": float(np.sum(pee[m]) / total),
                         "coherence_with_input": float(np.mean(coh[m]))})
        out[eq] = rows
    return out


def locate(x: dict[str, np.ndarray], errors: np.ndarray, windows) -> dict:
    """The JSON-ready "where" report from force residuals `x` (`force_residuals`) and the
    k-step `errors` (W, k, 2) of the `windows` they came from."""
    regions = state_regions(x)
    ms = np.mean(x["e"] ** 2, axis=0)
    w_rms = np.sqrt(np.mean(errors**2, axis=1))  # (W, 2)
    order = np.argsort(-(w_rms**2).sum(axis=1))[:3]
    t_start = windows.t[:, windows.observe + 1]
    t_end = windows.t[:, -1]
    kstep_ms = np.mean(errors**2, axis=(0, 1))
    return {
        "equations": {
            eq: {"force_residual_rms": float(np.sqrt(ms[j])),
                 "kstep_error_rms": float(np.sqrt(kstep_ms[j])),
                 "share_of_kstep_error": float(kstep_ms[j] / kstep_ms.sum())}
            for j, eq in enumerate(JOINTS)
        },
        "strongest_regions": _merge_directions(regions)[:6],
        "regions": [r.__dict__ for r in regions[:12]],
        "time_windows": [
            {"experiment": int(windows.experiment[i]), "start_s": float(t_start[i]),
             "end_s": float(t_end[i]), "rms_arm": float(w_rms[i, 0]),
             "rms_pendulum": float(w_rms[i, 1])} for i in order
        ],
        "frequency": frequency_bands(x, windows.dt),
    }
