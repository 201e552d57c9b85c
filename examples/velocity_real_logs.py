"""Velocity estimators on one shared real log (jittered ~540 Hz stamps), with a figure.

Runs the Savitzky-Golay, Butterworth (resampled: jittered stamps) and Kalman/RTS estimators on
the free pendulum swing of `hardware_pure_joint1_oscillations` and compares them with the
drive's own velocity estimate. Ends in assertions (run by the test suite as a script).

    python examples/velocity_real_logs.py [--out velocity_real_logs.png]
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sysid_jax as sj  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "furuta_macstepien"
FILE = DATA / "hardware_pure_joint1_oscillations.csv.gz"
COLUMNS = {"q1": "theta_arm", "q2": "theta_pend", "v": "u_effort", "w1": "dtheta_arm",
           "w2": "dtheta_pend"}
ESTIMATORS = [("savgol", {"window": 0.02}), ("butter", {"cutoff": 20.0}),
              ("kalman", {"cutoff": 20.0})]


def main(out: str = "velocity_real_logs.png") -> dict:
    tr = sj.read_trajectory(FILE, columns=COLUMNS, pendulum_zero="down")
    t, q, logged = np.asarray(tr.t), np.asarray(tr.q), np.asarray(tr.qd)
    dt = np.diff(t)
    bare = tr.with_velocities(None)
    est = {m: np.asarray(sj.estimate_velocities(bare, m, **o).qd) for m, o in ESTIMATORS}
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), constrained_layout=True)
    window = (t > 2.0) & (t < 3.0)
    axes[0].plot(t[window], logged[window, 1], "k.", ms=2, label="drive's estimate")
    for m, w in est.items():
        axes[0].plot(t[window], w[window, 1], label=m)
    axes[0].set(xlabel="t [s]", ylabel="pendulum velocity [rad/s]",
                title=f"{FILE.name}: dt {dt.min() * 1e3:.2f}..{dt.max() * 1e3:.1f} ms")
    axes[0].legend()
    axes[1].hist(dt * 1e3, bins=100, log=True)
    axes[1].set(xlabel="sample interval [ms]", ylabel="count", title="time stamp jitter")
    fig.savefig(out, dpi=120)
    rms = {m: float(np.sqrt(np.mean((w[:, 1] - logged[:, 1]) ** 2))) for m, w in est.items()}
    for m, r in rms.items():
        print(f"{m:>7}: RMS difference to the drive's estimate {r:.3f} rad/s")
    # No resampling surprises: same length as the stamps, finite, and in phase with the drive's
    # own estimate (a lag of even 5 ms at the swing's ~1 Hz would cost correlation ~0.999).
    scale = float(np.std(logged[:, 1]))
    for m, w in est.items():
        assert w.shape == q.shape and np.all(np.isfinite(w)), m
        c = np.corrcoef(w[:, 1], logged[:, 1])[0, 1]
        assert c > 0.97, (m, c)
        assert rms[m] < 0.25 * scale, (m, rms[m], scale)
    assert dt.max() > 10 * np.median(dt)  # the log really has gaps the estimators cross
    assert Path(out).stat().st_size > 10_000 and set(rms) == {"savgol", "butter", "kalman"}
    return rms


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="velocity_real_logs.png")
    main(ap.parse_args().out)
