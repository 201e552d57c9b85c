"""Per-interval integrals of sampled signals, for the energy balance.

Three rules, each giving the integral over every interval [t_k, t_k+1] (cumulative sums then
give integrals from t0):

- `"trapezoid"`: the lab's rule, O(dt^2).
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
from jaxtyping import Array, Bool, Float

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


def _two_point(left, right, hold: str, rule: Rule):
    """(v q1d, q1d^2, q2d^2) integrated over intervals from their end samples.

    `left` and `right` are (t, q, qd, v) at the intervals' first and last samples, arrays of
    any matching shape (q and qd with a trailing axis of 2). Trapezoid or interval rule.
    """
    (ta, qa, wa, va), (tb, qb, wb, vb) = left, right
    h = tb - ta
    if rule == "trapezoid":
        # The lab's code integrated the held voltage with the trapezoid too; kept faithfully.
        return (0.5 * h * (va * wa[..., 0] + vb * wb[..., 0]),
                0.5 * h * (wa[..., 0] ** 2 + wb[..., 0] ** 2),
                0.5 * h * (wa[..., 1] ** 2 + wb[..., 1] ** 2))

    inv_h = 1.0 / h

    def quadratic(j):
        # The integral of the square of the quadratic velocity with end values a, b whose
        # integral over the interval is the measured angle change D:
        # h (a^2 + ab + b^2) / 3 + c h (a + b) / 6 + c^2 h / 30 with c = 6 (D / h - (a + b) / 2),
        # expanded (no cancellation: all coefficients are O(1)) to need one division per
        # interval for both angles.
        a, b = wa[..., j], wb[..., j]
        d = qb[..., j] - qa[..., j]
        s, p = a + b, a * b
        return h * (s * s * (2.0 / 15.0) - p * (1.0 / 3.0)) - 0.2 * d * s + 1.2 * d * d * inv_h

    sq1, sq2 = quadratic(0), quadratic(1)
    if hold == "zoh":
        power = va * (qb[..., 0] - qa[..., 0])
    else:
        # v linear over the interval times the quadratic velocity, integrated exactly.
        a1, b1 = wa[..., 0], wb[..., 0]
        c1 = 6.0 * ((qb[..., 0] - qa[..., 0]) * inv_h - 0.5 * (a1 + b1))
        power = h * (va * (a1 / 3.0 + b1 / 6.0 + c1 / 12.0)
                     + vb * (a1 / 6.0 + b1 / 3.0 + c1 / 12.0))
    return power, sq1, sq2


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
    if rule in ("trapezoid", "interval"):
        return jnp.stack(_two_point((t[:-1], q[:-1], qd[:-1], v[:-1]),
                                    (t[1:], q[1:], qd[1:], v[1:]), hold, rule))
    if rule == "cubic":
        idx, w = cubic_weights(t, n_valid)
        f = jnp.stack([v * qd[:, 0], qd[:, 0] ** 2, qd[:, 1] ** 2])
        out = jnp.einsum("kj,ckj->ck", w, f[:, idx])
        if hold == "zoh":
            out = out.at[0].set(v[:-1] * jnp.diff(q[:, 0]))
        return out
    raise ValueError(f"`quadrature` must be 'trapezoid', 'cubic' or 'interval', got {rule!r}.")


def block_integrals(
    t: Float[Array, " time"],
    q: Float[Array, "time 2"],
    qd: Float[Array, "time 2"],
    v: Float[Array, " time"],
    valid: Bool[Array, " time"],
    hold: str,
    rule: Rule,
    stride: int,
) -> Float[Array, "3 blocks"]:
    """`interval_integrals` summed over consecutive blocks of `stride` intervals.

    (time - 1) // stride blocks; intervals that end on an invalid (padding) sample count zero.
    For the two-point rules the sum is written as `stride` terms, each over every block's j-th
    interval read straight from the samples: XLA compiles that into one loop over the blocks,
    where summing an array of all intervals would first write that array out (3x the memory
    traffic; the regressor's largest cost on a CPU).
    """
    m = (t.shape[0] - 1) // stride
    if rule not in ("trapezoid", "interval"):
        inc = jnp.where(valid[None, 1:], interval_integrals(t, q, qd, v, hold, rule,
                                                            jnp.sum(valid)), 0.0)
        return inc[:, : m * stride].reshape(3, m, stride).sum(axis=-1)
    total = jnp.zeros((3, m), t.dtype)
    for j in range(stride):
        left = slice(j, j + m * stride, stride)
        right = slice(j + 1, j + 1 + m * stride, stride)
        terms = _two_point((t[left], q[left], qd[left], v[left]),
                           (t[right], q[right], qd[right], v[right]), hold, rule)
        total = total + jnp.where(valid[None, right], jnp.stack(terms), 0.0)
    return total
