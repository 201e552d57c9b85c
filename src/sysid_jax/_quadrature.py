"""Per-interval integrals of sampled signals, for the energy balance.

Three rules, each giving the integral over every interval [t_k, t_k+1] (cumulative sums then
give integrals from t0):

- `"trapezoid"`: the seed's rule, O(dt^2).
- `"cubic"`: the cubic through four neighbouring samples, integrated exactly (two-point Gauss),
  on any time grid; O(dt^4) for smooth integrands. One-sided stencils at the ends.
- `"interval"`: uses only the interval's own two samples plus the angle change over it: the
  velocity is the quadratic that matches both end velocities and integrates to the measured
  angle change. It never reaches across a sample, so a zero-order-hold input's kinks in the
  velocity do not spoil it, and integral(v qd) with v held or linear is integrated exactly for
  that quadratic.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

Rule = Literal["trapezoid", "cubic", "interval"]

_GAUSS = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])


def cubic_weights(t: Float[Array, " time"], n_valid=None) -> tuple[Array, Array]:
    """Stencil indices (time-1, 4) and weights (time-1, 4) of the four-point rule.

    `n_valid` (default: all) is the number of real samples; stencils never reach past it.
    """
    n = t.shape[0]
    n_valid = n if n_valid is None else n_valid
    k = jnp.arange(n - 1)
    start = jnp.clip(k - 1, 0, jnp.maximum(n_valid - 4, 0))
    idx = start[:, None] + jnp.arange(4)[None, :]
    nodes = t[idx]  # (n-1, 4)
    a, b = t[:-1], t[1:]
    h = b - a
    x = a[:, None] + h[:, None] * _GAUSS[None, :]  # (n-1, 2) Gauss points
    # Lagrange basis L_j at the Gauss points.
    w = []
    for j in range(4):
        num = jnp.ones_like(x)
        for m in range(4):
            if m != j:
                num = num * (x - nodes[:, m : m + 1]) / (nodes[:, j : j + 1] - nodes[:, m : m + 1])
        w.append(0.5 * h * num.sum(axis=1))
    return idx, jnp.stack(w, axis=1)


def interval_integrals(
    t: Float[Array, " time"],
    q: Float[Array, "time 2"],
    qd: Float[Array, "time 2"],
    v: Float[Array, " time"],
    hold: str,
    rule: Rule,
    n_valid=None,
) -> Float[Array, "3 time-1"]:
    """Per-interval integrals of (v q1d, q1d^2, q2d^2), one row each (columns are intervals:
    the long axis stays contiguous, which keeps XLA's loops over it fast); `n_valid` as in
    `cubic_weights`."""
    h = jnp.diff(t)
    if rule == "trapezoid":
        f = jnp.stack([v * qd[:, 0], qd[:, 0] ** 2, qd[:, 1] ** 2])
        # The seed integrated the held voltage with the trapezoid too; kept faithfully.
        return 0.5 * h[None, :] * (f[:, 1:] + f[:, :-1])
    if rule == "cubic":
        idx, w = cubic_weights(t, n_valid)
        f = jnp.stack([v * qd[:, 0], qd[:, 0] ** 2, qd[:, 1] ** 2])
        out = jnp.einsum("kj,ckj->ck", w, f[:, idx])
        if hold == "zoh":
            out = out.at[0].set(v[:-1] * jnp.diff(q[:, 0]))
        return out
    if rule == "interval":
        def quadratic(angle, rate):
            # End velocities a, b and the curvature term c of the quadratic whose integral
            # over the interval is the measured angle change.
            a, b = rate[:-1], rate[1:]
            c = 6.0 * (jnp.diff(angle) / h - 0.5 * (a + b))
            return a, b, c, h * ((a * a + a * b + b * b) / 3.0 + c * (a + b) / 6.0 + c * c / 30.0)

        a1, b1, c1, sq1 = quadratic(q[:, 0], qd[:, 0])
        *_, sq2 = quadratic(q[:, 1], qd[:, 1])
        if hold == "zoh":
            power = v[:-1] * jnp.diff(q[:, 0])
        else:
            power = h * (
                v[:-1] * (a1 / 3.0 + b1 / 6.0 + c1 / 12.0)
                + v[1:] * (a1 / 6.0 + b1 / 3.0 + c1 / 12.0)
            )
        return jnp.stack([power, sq1, sq2])
    raise ValueError(f"`quadrature` must be 'trapezoid', 'cubic' or 'interval', got {rule!r}.")
