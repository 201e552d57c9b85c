"""The lab's energy method as the lab wrote it, in plain NumPy/SciPy: the baseline that the
benchmarks and the accuracy tests measure `sysid_jax.fit_energy` against."""

from __future__ import annotations

import numpy as np

from sysid_jax import Trajectory


def lab_numpy(t, q, qd, v) -> np.ndarray:
    """The lab's algorithm in plain NumPy/SciPy: cumulative rows, trapezoid rule, `lstsq`.

    Arrays in the lab convention: `t` (time,), `q` and `qd` (time, 2), `v` (time,). The
    baseline of the energy benchmarks and of the accuracy tests.
    """
    from scipy.integrate import cumulative_trapezoid

    s, c = np.sin(q[:, 1]), np.cos(q[:, 1])
    w1, w2 = qd[:, 0], qd[:, 1]
    basis = np.stack([0.5 * w1**2, 0.5 * (s**2 * w1**2 + w2**2), c * w1 * w2, 9.81 * c], 1)
    A = np.column_stack([
        basis - basis[0],
        cumulative_trapezoid(w1**2, t, initial=0.0),
        cumulative_trapezoid(w2**2, t, initial=0.0),
    ])
    d = cumulative_trapezoid(v * w1, t, initial=0.0)
    theta, *_ = np.linalg.lstsq(A[1:], d[1:], rcond=None)
    return theta


def fit_energy_lab(traj: Trajectory) -> np.ndarray:
    """`lab_numpy` on one unbatched trajectory with velocities (any convention)."""
    tr = traj.to_lab()
    return lab_numpy(*(np.asarray(x) for x in (tr.t, tr.q, tr.qd, tr.v)))
