"""Where a model and a measurement disagree: by joint, over time, over state, over frequency.

`locate` bins the k-step prediction errors (measured minus predicted angles) by joint, time
window, state region and frequency band; a region is strong when its mean error is many standard
errors from zero (a quarter of a horizon counts as one independent sample).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

JOINTS = ("arm", "pendulum")


def gap_series(windows, errors: np.ndarray) -> dict[str, np.ndarray]:
    """Flatten k-step `errors` (W, k, 2) of `windows` into samples tagged with the state.

    **Returns:** NumPy arrays `t`, `q`, `qd` (lab convention, velocities by Savitzky-Golay
    along each window), `v`, `e` (samples, 2) [rad], and `window` (which window each sample is
    from), plus `correlation_samples`.
    """
    dt = windows.dt
    sl = slice(windows.observe + 1, None)
    k = errors.shape[1]
    win = min(2 * max(int(round(0.01 / dt)), 3) + 1, k - (1 - k % 2))
    q = windows.q[:, sl]
    qd = signal.savgol_filter(windows.q, win, 3, deriv=1, delta=dt, axis=1)[:, sl]
    v = windows.vext[:, windows.margin:][:, sl]
    widx = np.broadcast_to(np.arange(errors.shape[0])[:, None], errors.shape[:2])
    take = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731
    return {"t": take(windows.t[:, sl]), "q": take(q), "qd": take(qd), "v": take(v),
            "e": take(errors), "window": take(widx),
            "correlation_samples": max(k // 4, 1)}


@dataclass(frozen=True)
class Region:
    """One bin of the state space and the mean k-step error of one joint there."""

    equation: str
    feature: str
    label: str
    share: float  # fraction of samples in the bin
    mean: float  # mean k-step error in the bin [rad]
    z: float  # mean over its standard error (samples within a filter window counted once)

    def words(self) -> str:
        sign = "positive" if self.mean > 0 else "negative"
        return (f"{self.equation}, {self.label} ({100 * self.share:.0f} % of samples; "
                f"error {sign}, {1e3 * abs(self.mean):.3g} mrad, {abs(self.z):.0f} standard "
                "errors)")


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
                tail = (", both directions, the error opposing the motion"
                        if flips and (r.mean < 0) == direction.startswith("positive")
                        else ", both directions, the error along the motion"
                        if flips else ", both directions, the error of one sign")
                words.append(f"{r.equation}, {base}{tail} "
                             f"(up to {1e3 * max(abs(r.mean), abs(twin.mean)):.3g} mrad)")
                continue
        used.add((r.equation, r.label))
        words.append(r.words())
    return words


BANDS = ((0.0, 15.0), (15.0, 50.0), (50.0, 150.0), (150.0, np.inf))


def frequency_bands(x: dict[str, np.ndarray], dt: float) -> dict[str, list[dict]]:
    """Share of each joint's k-step error power per frequency band, and its coherence with the
    input: periodograms averaged over the prediction windows (a 0.2 s horizon resolves 5 Hz,
    hence the coarse bands)."""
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
            m = (f > 0) & (f >= lo) & (f < hi)
            if not m.any():
                continue
            rows.append({"band_hz": [lo, None if not np.isfinite(hi) else hi],
                         "power_share": float(np.sum(pee[m]) / total),
                         "coherence_with_input": float(np.mean(coh[m]))})
        out[eq] = rows
    return out


def locate(errors: np.ndarray, windows) -> dict:
    """The JSON-ready "where" report from k-step `errors` (W, k, 2) of `windows`."""
    x = gap_series(windows, errors)
    regions = state_regions(x)
    w_rms = np.sqrt(np.mean(errors**2, axis=1))  # (W, 2)
    order = np.argsort(-(w_rms**2).sum(axis=1))[:3]
    t_start = windows.t[:, windows.observe + 1]
    t_end = windows.t[:, -1]
    kstep_ms = np.mean(errors**2, axis=(0, 1))
    return {
        "joints": {
            eq: {"kstep_error_rms_rad": float(np.sqrt(kstep_ms[j])),
                 "share_of_gap": float(kstep_ms[j] / kstep_ms.sum())}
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
