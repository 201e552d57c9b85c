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
from .._signals.velocity import (
    DEFAULT_VELOCITY,
    AbstractVelocitySetting,
    as_setting,
    savgol_half,
    velocity,
)

#: Where a linear estimator's weights have decayed: this many periods of its cut-off [Hz]
#: (the Kalman smoother's memory, as `kalman_smooth` pieces long records).
_MEMORY_PERIODS = 4.0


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


def velocity_operator(dt: float, setting: AbstractVelocitySetting
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(centre weights, edge rows) of the velocity estimator `setting` on uniform samples at
    `dt` [s], in `savgol_operator`'s layout: Savitzky-Golay's own coefficients; for the other
    (linear, time-symmetric) estimators, their weights read off the library's estimator
    itself applied to unit impulses, over `_MEMORY_PERIODS` periods of their cut-off."""
    if setting.method == "savgol":
        opts = dict(setting.options)
        return savgol_operator(dt, opts.get("window", 0.02), opts.get("order", 3))
    cutoff = dict(setting.options).get("cutoff")
    if not cutoff:
        raise ValueError(f"the design's velocity estimator {setting.describe()} needs a "
                         "`cutoff` [Hz] (or use savgol).")
    half = int(np.ceil(_MEMORY_PERIODS / (cutoff * dt)))
    win = 2 * half + 1
    n = 3 * win
    t = np.arange(n) * dt
    M = velocity(t, np.eye(n), setting.method, **dict(setting.options))  # M[i, j]: d v_i / d x_j
    if M.shape != (n, n):  # an estimator that does not keep channels apart
        raise ValueError(f"{setting.describe()} cannot be a design's velocity estimator.")
    c = n // 2
    return M[c, c - half:c + half + 1], M[:half, :win]


def savgol_velocity(x: Float[Array, "n 2"], centre, edge) -> Float[Array, "n 2"]:
    """The filter of `savgol_operator` (or `velocity_operator`) applied to `x` (the JAX twin
    of SciPy's)."""
    win = centre.shape[0]
    mid = jnp.stack([jnp.convolve(x[:, j], centre[::-1], mode="valid")
                     for j in range(x.shape[1])], axis=1)
    left = edge @ x[:win]
    right = -(edge @ x[::-1][:win])[::-1]
    return jnp.concatenate([left, mid, right], axis=0)


def energy_estimate(t: np.ndarray, v, *,
                    velocity: str | AbstractVelocitySetting = DEFAULT_VELOCITY):
    """theta(q): `fit_energy`'s estimate (cumulative rows, the cubic rule, a row every sample;
    velocities by `velocity`, default Savitzky-Golay over 20 ms) as a JAX function of the
    measured lab angles `q` (samples, 2), for the input `v` at the uniform times `t`."""
    dt = float(np.mean(np.diff(t)))
    centre, edge = velocity_operator(dt, as_setting(velocity))
    if centre.size > t.size:
        raise ValueError(f"the record ({t.size} samples) is shorter than the velocity filter.")
    centre, edge = jnp.asarray(centre), jnp.asarray(edge)
    tj = jnp.asarray(t)

    def theta(q):
        qd = savgol_velocity(q, centre, edge)
        A, d, w = energy_rows(Trajectory(tj, q, v, qd), "cumulative", 200, "cubic", 1)
        return solve_lstsq(A, d, w).theta

    return theta


def energy_map(t: np.ndarray, q, v, velocity: str | AbstractVelocitySetting = DEFAULT_VELOCITY
               ) -> Float[Array, "6 n 2"]:
    """d theta / d q of the energy fit (velocities by `velocity`) at the angles `q`
    (samples, 2), lab convention."""
    return jax.jacrev(energy_estimate(t, jnp.asarray(v), velocity=velocity))(jnp.asarray(q))


__all__ = ["savgol_operator", "velocity_operator", "savgol_velocity", "energy_estimate",
           "energy_map"]
