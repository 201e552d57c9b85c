"""Fixed-grid simulation of short segments: the engine of the shooting fit, the k-step
predictor and the bootstrap.

Each sample interval is `substeps` steps of a `diffrax` solver (default `Tsit5`) on
`Model.vector_field` in a `jax.lax.scan`: a zero-order-hold input is exact, padded steps leave
the state unchanged, and `delayed=True` makes an input delay an exact, differentiable switch.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model.model import Model


class Segment(eqx.Module):
    """A segment's time grid and input, as `simulate_segment` takes it.

    The input starts `margin` samples before the segment (the margin `simulate_segment` is
    given), so that a delayed input can reach back that far. Leading batch dimensions are
    allowed (`jax.vmap` over a batch of segments).

    **Fields:**

    - `t`: (n+1,) sample times [s].
    - `vext`: (margin+n+1,) input [V], from `margin` samples before the segment's start.
    - `dt`: the mean sample interval [s] (the delay's unit).
    """

    t: Float[Array, "*batch steps1"]
    vext: Float[Array, "*batch margin_steps1"]
    dt: Float[Array, "*batch"]


def default_solver() -> diffrax.AbstractSolver:
    """Tsit5 with plain `lax` loops inside the step (forward-mode differentiable)."""
    return diffrax.Tsit5(scan_kind="lax")


def _field(t, x, args):
    model, t0, h, a, b = args
    # Linear between the part's two input values (a == b for a zero-order hold).
    frac = (t - t0) / jnp.where(h > 0, h, 1.0)
    return model.vector_field(x, a + frac * (b - a))


_TERM = diffrax.ODETerm(_field)


def _parts(model: Model, data: Segment, margin: int, zoh: bool, delayed: bool):
    """Per interval: the lengths and input end values of its parts, (n, parts) each."""
    t, vext = data.t, data.vext
    n = t.shape[0] - 1
    h = t[1:] - t[:-1]
    k = jnp.arange(n)
    last = vext.shape[0] - 1
    take = lambda i: vext[jnp.clip(i, 0, last)]  # noqa: E731
    if not delayed:
        a = take(margin + k)
        b = a if zoh else take(margin + k + 1)
        return h[:, None], a[:, None], b[:, None]
    s = model.delay / data.dt
    m = jnp.floor(s)
    f = s - m
    i = margin + k - m.astype(int)
    v_prev, v_now, v_next = take(i - 1), take(i), take(i + 1)
    if zoh:
        a = jnp.stack([v_prev, v_now], axis=1)
        b = a
    else:
        a = jnp.stack([(1 - f) * v_now + f * v_prev, v_now], axis=1)
        b = jnp.stack([v_now, (1 - f) * v_next + f * v_now], axis=1)
    lengths = jnp.stack([f * h, (1 - f) * h], axis=1)
    return lengths, a, b


def simulate_segment(model: Model, x0: Float[Array, " 4"], data: Segment, *, margin: int = 0,
                     zoh: bool = True, delayed: bool | None = None, substeps: int = 1,
                     solver=None) -> Float[Array, "n1 4"]:
    """States at the segment's sample times, from `x0` at its first sample.

    **Arguments:**

    - `model`: the `Model` (lab convention).
    - `x0`: (q1, q2, q1d, q2d) at `data.t[0]`.
    - `data`: the `Segment` (times, input from `margin` samples before its start, and `dt`).
    - `margin`: input samples kept before the start (at least the delay in samples plus 1).
    - `zoh`: zero-order-hold input (else linear between samples).
    - `delayed`: split each interval at the delay's switch (default: when `margin` > 0).
    - `substeps`: solver steps per part of an interval.

    **Returns:** (n+1, 4) states.
    """
    solver = default_solver() if solver is None else solver
    delayed = margin > 0 if delayed is None else delayed
    lengths, a, b = _parts(model, data, margin, zoh, delayed)
    t = data.t
    state = solver.init(_TERM, t[0], t[0] + lengths[0, 0], x0, (model, t[0], lengths[0, 0],
                                                                 a[0, 0], b[0, 0]))

    def body(x, inp):
        t0, hs, aa, bb = inp
        for p in range(hs.shape[0]):  # the interval's parts (static: 1 or 2)
            for j in range(substeps):
                s0 = t0 + hs[p] * (j / substeps)
                s1 = t0 + hs[p] * ((j + 1) / substeps)
                args = (model, t0, hs[p], aa[p], bb[p])
                x, _, _, _, _ = solver.step(_TERM, s0, s1, x, args, state, True)
            t0 = t0 + hs[p]
        return x, x

    _, xs = jax.lax.scan(body, x0, (t[:-1], lengths, a, b))
    return jnp.concatenate([x0[None], xs], axis=0)


def fit_state(model: Model, x0: Float[Array, " 4"], data: Segment, q: Float[Array, "n1 2"],
              w: Float[Array, " n1"], *, iterations: int, **options) -> Float[Array, " 4"]:
    """The initial state whose simulation over `data` best matches the angles `q` (weights
    `w`), by `iterations` Gauss-Newton steps from `x0` with a little Levenberg damping (it
    keeps a step sane from a poor velocity guess); `x0` itself where that fails. `options`
    are `simulate_segment`'s."""

    def angles(x):
        return simulate_segment(model, x, data, **options)[:, :2] * w[:, None]

    target = q * w[:, None]

    def gn(x, _):
        r = (angles(x) - target).reshape(-1)
        J = jax.jacfwd(angles)(x).reshape(-1, 4)
        H = J.T @ J
        step = jnp.linalg.solve(H + 1e-6 * jnp.diag(jnp.diag(H)) + 1e-12 * jnp.eye(4), J.T @ r)
        return x - step, None

    x, _ = jax.lax.scan(gn, x0, None, length=iterations)
    good = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(angles(x)))
    return jnp.where(good, x, x0)


def substeps_for(dt: float, delayed: bool = False, max_step: float = 0.004) -> int:
    """Solver steps per part of a sample interval, so that a step spans at most about
    `max_step` seconds (an interval split at a delay's switch has two parts). Tsit5 steps of
    up to about 4 ms keep the integration error far below the encoder's effect on the fitted
    parameters, even for a fast-swinging pendulum at 125 Hz.
    """
    parts = 2 if delayed else 1
    return max(1, int(np.ceil(dt / (parts * max_step) - 1e-9)))
