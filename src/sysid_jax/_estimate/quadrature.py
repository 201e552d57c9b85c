"""Per-interval integrals of sampled signals, for the energy balance.

Three rules give the integral over every interval [t_k, t_k+1] (cumulative sums then give
integrals from t0): `"trapezoid"` (the lab's rule, O(dt^2)), `"cubic"` (the cubic through four
neighbouring samples, O(dt^4), any time grid) and `"interval"` (the interval's own two samples
and angle change only, so a zero-order-hold input's kinks in the velocity do not spoil it).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

Rule = Literal["trapezoid", "cubic", "interval"]

_GAUSS = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
# Three-point Gauss-Legendre on [0, 1]: exact for the degree-5 product of a cubic voltage and
# a quadratic velocity.
_GAUSS3 = np.array([0.5 - 0.5 * np.sqrt(0.6), 0.5, 0.5 + 0.5 * np.sqrt(0.6)])
_GAUSS3_W = np.array([5.0, 8.0, 5.0]) / 18.0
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


# The neighbours of an interval [k, k+1] are the samples k-3 .. k+4 (offsets 0 .. 7; the
# interval's own are 3 and 4). Its candidate stencils, centred first so that a tie keeps it:
_STENCILS = ((2, 3, 4, 5), (1, 2, 3, 4), (3, 4, 5, 6))
# The stencils that end at the interval's left sample and start at its right one: the
# unsaturated side of an interval that runs into (or out of) a saturation.
_LEFT, _RIGHT = (0, 1, 2, 3), (4, 5, 6, 7)
_OFFSETS = np.arange(-3, 5)


def _row(c, like):
    """The constant vector `c` shaped to broadcast against `like` (..., len(c))."""
    return jnp.asarray(c, dtype=like.dtype).reshape((1,) * (like.ndim - 1) + (len(c),))


def saturation_levels(v, n_valid) -> tuple[Array, Array]:
    """The input's saturation levels (hi, lo): a level the input sits at for at least three of
    its first `n_valid` samples (to 1e-9 relative), else +-inf."""
    real = jnp.arange(v.shape[0]) < n_valid
    levels = []
    for sign in (1.0, -1.0):
        top = jnp.max(jnp.where(real, sign * v, -jnp.inf))
        tol = 1e-9 * jnp.maximum(jnp.abs(top), 1.0)
        held = jnp.sum(real & (sign * v >= top - tol)) >= 3
        levels.append(jnp.where(held, sign * top - sign * tol, sign * jnp.inf))
    return levels[0], levels[1]


def neighbours(t, v, first, n_valid, levels):
    """Times, voltages and validity (each (..., 8)) of the samples k-3 .. k+4 of the intervals
    starting at the indices `first`, with the input's saturation `levels`
    (`saturation_levels`). Samples outside 0 .. n_valid - 1 are invalid (their times made
    distinct, their values zero)."""
    offsets = jnp.asarray(_OFFSETS).reshape((1,) * first.ndim + (len(_OFFSETS),))
    idx = first[..., None] + offsets
    ok = (idx >= 0) & (idx < n_valid)
    safe = jnp.clip(idx, 0, t.shape[0] - 1)
    ta, tb = t[jnp.clip(first, 0, t.shape[0] - 2)], t[jnp.clip(first + 1, 0, t.shape[0] - 1)]
    filler = ta[..., None] + (tb - ta)[..., None] * offsets.astype(t.dtype)
    return jnp.where(ok, t[safe], filler), jnp.where(ok, v[safe], 0.0), ok, levels


def _lagrange(Tn, Vn, x):
    """The cubic through the nodes (Tn, Vn) (..., 4) at the times x (..., g)."""
    value = 0.0
    for j in range(4):
        basis = 1.0
        for m in range(4):
            if m != j:
                basis = basis * (x - Tn[..., m, None]) / (Tn[..., j, None] - Tn[..., m, None])
        value = value + Vn[..., j, None] * basis
    return value


def _third_difference(Tn, Vn):
    dd = 0.0
    for j in range(4):
        den = 1.0
        for m in range(4):
            if m != j:
                den = den * (Tn[..., j] - Tn[..., m])
        dd = dd + Vn[..., j] / den
    return dd


def _piece(f, ta, h, s0, s1, a, b, c):
    """h * integral over s in [s0, s1] of f(t) (a (1 - s) + b s + c s (1 - s)), t = ta + h s,
    by three-point Gauss (exact for a cubic f)."""
    s = s0[..., None] + (s1 - s0)[..., None] * _row(_GAUSS3, s0[..., None])
    w_vel = a[..., None] * (1 - s) + b[..., None] * s + c[..., None] * s * (1 - s)
    fs = f(ta[..., None] + h[..., None] * s)
    return h * (s1 - s0) * jnp.sum(_row(_GAUSS3_W, s) * fs * w_vel, axis=-1)


def _crossing(Tn, Vn, ta, h, level, rising_into: bool):
    """Where in [0, 1] the cubic (Tn, Vn) reaches `level` (bisection, 2^-40 of the interval):
    from the interval's unsaturated end (s = 0 when `rising_into`, else s = 1) towards its
    saturated one."""
    def g(s):
        return _lagrange(Tn, Vn, (ta + h * s)[..., None])[..., 0] - level

    g0 = g(jnp.zeros_like(ta) if rising_into else jnp.ones_like(ta))

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        same = jnp.sign(g(mid)) == jnp.sign(g0)  # still on the unsaturated end's side
        if rising_into:
            return jnp.where(same, mid, lo), jnp.where(same, hi, mid)
        return jnp.where(same, lo, mid), jnp.where(same, mid, hi)

    lo, hi = jax.lax.fori_loop(0, 40, halve, (jnp.zeros_like(ta), jnp.ones_like(ta)))
    return 0.5 * (lo + hi)


def _cubic_power(nb, ta, h, a, b, c, linear):
    """integral over [ta, ta + h] of the voltage times the velocity a (1 - s) + b s +
    c s (1 - s), s = (t - ta) / h (docs/design/estimation.md): the ENO cubic where the input is not
    saturated; v_k times the angle change where it stays saturated; and where it runs into or
    out of a saturation, the cubic of its unsaturated side up to where it reaches the level,
    the level after (the saturation's corner found, not interpolated across). `linear` where
    no stencil fits (fewer than four samples)."""
    T, V, ok, (top, bottom) = nb
    sat = ok & ((V >= top) | (V <= bottom))
    one, zero = jnp.ones_like(ta), jnp.zeros_like(ta)
    best, score = linear, jnp.full(linear.shape, jnp.inf)
    for st in _STENCILS:
        Tn, Vn = T[..., st], V[..., st]
        fits = jnp.all(ok[..., st] & ~sat[..., st], axis=-1)
        dd3 = jnp.abs(_third_difference(Tn, Vn))
        take = fits & (dd3 < score)
        integral = _piece(lambda x, Tn=Tn, Vn=Vn: _lagrange(Tn, Vn, x), ta, h, zero, one, a, b, c)
        best = jnp.where(take, integral, best)
        score = jnp.where(take, dd3, score)
    sa, sb = sat[..., 3], sat[..., 4]
    # Saturated over the whole interval: held at the level, like a zero-order hold.
    held = _piece(lambda x: V[..., 3, None] * jnp.ones_like(x), ta, h, zero, one, a, b, c)
    best = jnp.where(sa & sb & (V[..., 3] == V[..., 4]), held, best)
    for into, st, end in ((True, _LEFT, 4), (False, _RIGHT, 3)):
        Tn, Vn = T[..., st], V[..., st]
        fits = jnp.all(ok[..., st] & ~sat[..., st], axis=-1)
        level = V[..., end]
        s_star = _crossing(Tn, Vn, ta, h, level, into)
        cubic = lambda x, Tn=Tn, Vn=Vn: _lagrange(Tn, Vn, x)  # noqa: E731
        flat = lambda x, level=level: level[..., None] * jnp.ones_like(x)  # noqa: E731
        if into:  # unsaturated at k, saturated at k + 1
            part = (_piece(cubic, ta, h, zero, s_star, a, b, c)
                    + _piece(flat, ta, h, s_star, one, a, b, c))
            case = ~sa & sb
        else:
            part = (_piece(flat, ta, h, zero, s_star, a, b, c)
                    + _piece(cubic, ta, h, s_star, one, a, b, c))
            case = sa & ~sb
        best = jnp.where(case & fits, part, best)
    return best


def _two_point(left, right, hold: str, rule: Rule, nb=None):
    """(v q1d, q1d^2, q2d^2) integrated over intervals from their end samples.

    `left` and `right` are (t, q, qd, v) at the intervals' first and last samples, arrays of
    any matching shape (q and qd with a trailing axis of 2). Trapezoid or interval rule. `nb`
    (`neighbours`): the voltage samples around each interval, for a continuous input under
    the interval rule (without them, the voltage is linear between the two samples).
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
        if nb is not None:
            power = _cubic_power(nb, ta, h, a1, b1, c1, power)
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
        nb = None
        if rule == "interval" and hold != "zoh":
            n = t.shape[0] if n_valid is None else n_valid
            nb = neighbours(t, v, jnp.arange(t.shape[0] - 1), n, saturation_levels(v, n))
        return jnp.stack(_two_point((t[:-1], q[:-1], qd[:-1], v[:-1]),
                                    (t[1:], q[1:], qd[1:], v[1:]), hold, rule, nb))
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
    continuous = rule == "interval" and hold != "zoh"
    n_valid = jnp.sum(valid) if continuous else None
    levels = saturation_levels(v, n_valid) if continuous else None  # once for every j
    for j in range(stride):
        left = slice(j, j + m * stride, stride)
        right = slice(j + 1, j + 1 + m * stride, stride)
        nb = (neighbours(t, v, j + stride * jnp.arange(m), n_valid, levels) if continuous
              else None)
        terms = _two_point((t[left], q[left], qd[left], v[left]),
                           (t[right], q[right], qd[right], v[right]), hold, rule, nb)
        total = total + jnp.where(valid[None, right], jnp.stack(terms), 0.0)
    return total
