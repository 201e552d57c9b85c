"""The energy fit's sensitivity to the encoders' rounding, by autodiff through the fit itself.

`energy_map` is G = d theta / d q (6, samples, 2): `jax.jacrev` of `fit_energy`'s own rows and
solve behind a differentiable Savitzky-Golay filter, at the noise-free angles; its covariance
under rounding is `information.offset_covariance`'s, to first order in the rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._estimate.energy import energy_rows
from .._estimate.lstsq import solve_lstsq
from .._model.trajectory import Trajectory
from .._signals.velocity import savgol_half


def savgol_operator(dt: float, window_s: float = 0.02, order: int = 3
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(centre weights (win,), edge rows (half, win)) of the first-derivative filter that
    `sysid_jax._signals.velocity.savgol_derivative` applies to uniform samples."""
    from scipy.signal import savgol_coeffs

    half = savgol_half(dt, window_s, order)
    win = 2 * half + 1
    centre = savgol_coeffs(win, order, deriv=1, delta=dt, use="dot")
    powers = np.arange(order + 1)
    pinv = np.linalg.pinv(np.arange(win, dtype=float)[:, None] ** powers)  # (order+1, win)
    i = np.arange(half, dtype=float)[:, None]
    dvander = powers * np.where(powers > 0, i ** np.maximum(powers - 1, 0), 0.0)
    return centre, dvander @ pinv / dt


def savgol_velocity(x: Float[Array, "n 2"], centre, edge) -> Float[Array, "n 2"]:
    """The filter of `savgol_operator` applied to `x` (the JAX twin of SciPy's)."""
    win = centre.shape[0]
    mid = jnp.stack([jnp.convolve(x[:, j], centre[::-1], mode="valid")
                     for j in range(x.shape[1])], axis=1)
    left = edge @ x[:win]
    right = -(edge @ x[::-1][:win])[::-1]
    return jnp.concatenate([left, mid, right], axis=0)


def energy_estimate(t: np.ndarray, v, *, window_s: float = 0.02, order: int = 3):
    """theta(q): `fit_energy`'s estimate (default settings: Savitzky-Golay velocities,
    cumulative rows, the cubic rule, a row every sample) as a JAX function of the measured
    lab angles `q` (samples, 2), for the input `v` at the uniform times `t`."""
    dt = float(np.mean(np.diff(t)))
    if 2 * savgol_half(dt, window_s, order) + 1 > t.size:
        raise ValueError(f"the record ({t.size} samples) is shorter than the velocity filter.")
    centre, edge = (jnp.asarray(a) for a in savgol_operator(dt, window_s, order))
    tj = jnp.asarray(t)

    def theta(q):
        qd = savgol_velocity(q, centre, edge)
        A, d, w = energy_rows(Trajectory(tj, q, v, qd), "cumulative", 200, "cubic", 1)
        return solve_lstsq(A, d, w).theta

    return theta


def energy_map(t: np.ndarray, q, v) -> Float[Array, "6 n 2"]:
    """d theta / d q of the energy fit at the angles `q` (samples, 2), lab convention."""
    return jax.jacrev(energy_estimate(t, jnp.asarray(v)))(jnp.asarray(q))


__all__ = ["savgol_operator", "savgol_velocity", "energy_estimate", "energy_map"]
