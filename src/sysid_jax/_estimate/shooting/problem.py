"""The shooting fit's least-squares problem: segment residuals and Jacobians, and the compiled
programs that solve it, linearise it at the result and fit segment states.

Residuals are simulated minus measured angles (never velocities) and penalty-weighted continuity
defects between linked segments, plus an optional quadratic prior on z (`prior_mean`,
`prior_weight`); a segment's 4 states touch only its own residuals and the two defects beside it.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jaxtyping import Array, Float

from ..._jit.persistent import persistent_jit
from ..._model.model import Model
from ..._simulate.segments import Segment, fit_state, simulate_segment
from .. import lm as lm
from ..unknowns import Unknowns
from .layout import Cut
from .sharding import gather, spread

#: Scales of the segment-state unknowns (q [rad], qd [rad/s]).
XSCALE = np.array([1e-3, 1e-3, 1e-2, 1e-2])


class Segments(eqx.Module):
    """The segmented data (arrays) and how to simulate it (static). Final.

    `cscale` (S - 1, 4) weights each continuity defect (zero where two segments are not
    linked). With a `mesh`, the per-segment arrays are split along the segment axis over its
    devices (`sharding.spread`), and so are the simulations and Jacobians computed from them.
    """

    data: Segment  # batched: t (S, n1), vext (S, m), dt (S,)
    q: Float[Array, "S n1 2"]
    w: Float[Array, "S n1"]
    X0: Float[Array, "S 4"]
    cscale: Float[Array, "L 4"]
    margin: int = eqx.field(static=True)
    zoh: bool = eqx.field(static=True)
    delayed: bool = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    mesh: Mesh | None = eqx.field(static=True, default=None)

    def simulate(self, model: Model, x0, data: Segment):
        return simulate_segment(model, x0, data, margin=self.margin,
                                zoh=self.zoh, delayed=self.delayed, substeps=self.substeps)

    def states(self, unk: Unknowns, z, x):
        model = unk.to_model(z)
        X0 = self.X0 + x * XSCALE[None, :]
        return spread(self.mesh, jax.vmap(self.simulate, in_axes=(None, 0, 0))(model, X0,
                                                                               self.data))

    def residuals(self, states, x):
        r = (states[..., :2] - self.q) * self.w[..., None]
        X0 = self.X0 + x * XSCALE[None, :]
        c = (states[:-1, -1] - X0[1:]) * self.cscale
        return r, c

    def cost(self, unk, z, x):
        r, c = self.residuals(self.states(unk, z, x), x)
        return 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))

    def jacobians(self, unk, z, x):
        """(r, c, A, B, Cz, Cx, cn): the residuals and their Jacobians (`lm.assemble`'s
        arguments)."""
        model_of = unk.to_model

        def one(z, x0, data):
            out = self.simulate(model_of(z), x0, data)
            return out, out

        X0 = self.X0 + x * XSCALE[None, :]
        (Jz, Jx), states = spread(self.mesh, jax.vmap(
            jax.jacfwd(one, argnums=(0, 1), has_aux=True), in_axes=(None, 0, 0))(z, X0,
                                                                                 self.data))
        r, c = self.residuals(states, x)
        xs = jnp.asarray(XSCALE)
        A, Cz = self.z_rows(Jz)
        B = Jx[..., :2, :] * xs[None, None, None, :] * self.w[..., None, None]
        Cx = Jx[:-1, -1] * xs[None, None, :] * self.cscale[..., None]
        cn = -xs[None, :] * self.cscale
        return r, c, A, B, Cz, Cx, cn

    def z_rows(self, Jz):
        """The angle and continuity rows (A, Cz) of the states' Jacobian (S, n1, 4, P)."""
        A = Jz[..., :2, :] * self.w[..., None, None]
        return A, Jz[:-1, -1] * self.cscale[..., None]

    def columns(self, unk, x, cols):
        """(A, Cz) for the unknowns `cols` alone, at z = 0: a forward pass with len(cols)
        tangents instead of one per unknown and state."""
        X0 = self.X0 + x * XSCALE[None, :]
        cols = jnp.asarray(cols)

        def one(cv, x0, data):
            return self.simulate(unk.to_model(jnp.zeros(unk.size).at[cols].set(cv)), x0, data)

        Jc = spread(self.mesh, jax.vmap(jax.jacfwd(one), in_axes=(None, 0, 0))(
            jnp.zeros(cols.shape[0]), X0, self.data))
        return self.z_rows(Jc)

    def linearise(self, unk, z, x):
        """(cost, blocks, r, c, A, B): the residuals with their per-segment Jacobians."""
        r, c, A, B, Cz, Cx, cn = self.jacobians(unk, z, x)
        blocks = lm.assemble(r, c, A, B, Cz, Cx, cn)
        cost = 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))
        return cost, blocks, r, c, A, B


def segments(cut: Cut, linked: np.ndarray, *, margin, zoh, delayed, substeps,
             continuity_weight, mesh: Mesh | None = None) -> Segments:
    """The compiled problem's arrays for `cut`; `linked` (S - 1,) says which defects count;
    with a `mesh`, split over its devices (`cut`'s rows a multiple of their number).

    A defect is weighted like one segment's worth of angle residuals (the angles times the
    square root of its samples, the velocities times its duration as well), times
    `continuity_weight`."""
    linked = np.concatenate([np.asarray(linked, float),
                             np.zeros(cut.w.shape[0] - 1 - len(linked))])  # empty rows
    n = cut.w.sum(axis=1)[:-1]
    T = cut.duration[:-1]
    cscale = continuity_weight * np.sqrt(np.maximum(n, 1.0))[:, None] * np.stack(
        [np.ones_like(T), np.ones_like(T), T, T], axis=1) * np.asarray(linked, float)[:, None]
    cscale = cscale.reshape(-1, 4)
    if mesh is None:
        j = {k: jnp.asarray(getattr(cut, k)) for k in ("t", "vext", "dt", "q", "w", "X0")}
        cscale = jnp.asarray(cscale)
    else:  # (S - 1) rows do not split evenly: the defects' weights are kept whole
        if cut.w.shape[0] % mesh.size:
            raise ValueError(f"{cut.w.shape[0]} segments do not split over {mesh.size} "
                             "devices: cut them with `multiple` = the device count.")
        j = spread(mesh, {k: getattr(cut, k) for k in ("t", "vext", "dt", "q", "w", "X0")})
        cscale = gather(mesh, cscale)
    return Segments(Segment(j["t"], j["vext"], j["dt"]), j["q"], j["w"], j["X0"], cscale,
                    margin, zoh, delayed, substeps, mesh)


SINK: list = [None]  # where the compiled loop's progress goes (set by the caller)


def _report(stage, step, cost, lam, ok):
    sink = SINK[0]
    if sink is not None:
        sink(int(stage), int(step), float(cost), float(lam), bool(ok))


def _with_prior(cost, b: lm.Blocks, z, mean, weight):
    return (cost + 0.5 * jnp.sum(weight * (z - mean) ** 2),
            b._replace(Hzz=b.Hzz + jnp.diag(weight), gz=b.gz + weight * (z - mean)))


@persistent_jit
def solve(seg: Segments, unk: Unknowns, x0, active, stage, crawl, prior_mean, prior_weight,
          pull, lower, upper, cap, gtol, floor, max_steps, ftol, xtol, report: bool):
    """Levenberg-Marquardt from (z = 0, `x0`), z within [`lower`, `upper`] and steps within
    `cap`, converged where the Newton decrement is at most `gtol` of the cost (or the cost
    is below `floor`).

    The cost is the data's plus the prior (`prior_mean`, `prior_weight`, in z) plus a pull
    towards z = 0 of weight `pull` times the largest diagonal of the data's information at
    the start (the restarts': directions the data barely determine, as in a log where the
    pendulum barely moves, stay near the restart's point instead of drifting for a hundred
    steps). Returns the `lm.LMResult`, and at its point the Newton decrement, the gradient in
    z and the cost, all without the pull (which the result does not keep)."""
    _, b0 = seg.linearise(unk, jnp.zeros(unk.size), x0)[:2]
    mu = pull * jnp.max(jnp.diag(b0.Hzz), initial=0.0)
    mean = prior_mean * prior_weight / jnp.maximum(prior_weight + mu, 1e-300)
    weight = prior_weight + mu

    def linearise(z, x):
        cost, b = seg.linearise(unk, z, x)[:2]
        return _with_prior(cost, b, z, mean, weight)

    def cost_of(z, x):
        return seg.cost(unk, z, x) + 0.5 * jnp.sum(weight * (z - mean) ** 2)

    out = lm.levenberg_marquardt(
        linearise, cost_of, jnp.zeros(unk.size), x0, active=active, max_steps=max_steps,
        ftol=ftol, xtol=xtol, gtol=gtol, floor=floor, progress=_report if report else None,
        progress_args=(stage,), crawl=crawl, lower=lower, upper=upper, cap=cap,
        ordered=seg.mesh is None)
    cost, b = seg.linearise(unk, out.z, out.x)[:2]
    cost, b = _with_prior(cost, b, out.z, prior_mean, prior_weight)
    free = active * (1.0 - lm.pressed(out.z, b.gz, lower, upper))
    return gather(seg.mesh, (out, lm.decrement(b, free), b.gz, cost))


@persistent_jit
def cost_at(seg: Segments, unk: Unknowns, x):
    """The data's cost at z = 0 (the start) with segment states `x`."""
    return seg.cost(unk, jnp.zeros(unk.size), x)


class Linearisation(NamedTuple):
    """What `final` returns: the cost, the residuals and their Jacobians (`lm.assemble`'s
    arguments: `r`, `c`, `A`, `B`, `continuity` = (Cz, Cx, cn)), the marginal information
    `F` and `Yz` = Hxx^-1 U^T, the marginal gradient `g` of z with the segment states
    profiled out, and `states_decrement`, the cost a Gauss-Newton step in the states alone
    would remove (1/2 gx^T Hxx^-1 gx)."""

    cost: Array
    r: Array
    c: Array
    A: Array
    B: Array
    F: Array
    Yz: Array
    g: Array
    continuity: tuple
    states_decrement: Array


@persistent_jit
def final(seg: Segments, unk: Unknowns, z, x) -> Linearisation:
    """The linearisation at (z, x), Gauss-Newton (`Linearisation`)."""
    r, c, A, B, Cz, Cx, cn = seg.jacobians(unk, z, x)
    blocks = lm.assemble(r, c, A, B, Cz, Cx, cn)
    cost = 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))
    F, Yz = lm.marginal_information(blocks)
    g = blocks.gz - jnp.einsum("sxp,sx->p", Yz, blocks.gx)
    hx = lm.tridiagonal_solve(blocks.D, blocks.E, blocks.gx[..., None])[..., 0]
    return gather(seg.mesh, Linearisation(cost, r, c, A, B, F, Yz, g, (Cz, Cx, cn),
                                          0.5 * jnp.sum(blocks.gx * hx)))


@persistent_jit
def refine_states(seg: Segments, unk: Unknowns, z, observe: int, iterations: int = 8):
    """Each segment's initial state fitted to its first `observe` + 1 angles, parameters held:
    one small least-squares problem per segment (4 unknowns, `fit_state`'s Gauss-Newton, the
    k-step predictor's own), under `jax.vmap`. A short window keeps the fit nearly linear in
    the state and costs a fraction of a segment. A segment whose solve fails keeps its
    start."""
    model = unk.to_model(z)
    kw = dict(margin=seg.margin, zoh=seg.zoh, delayed=seg.delayed, substeps=seg.substeps)

    def one(x0, data, q, w):
        data = Segment(data.t[: observe + 1], data.vext, data.dt)
        return fit_state(model, x0, data, q[: observe + 1], w[: observe + 1],
                         iterations=iterations, **kw)

    X = spread(seg.mesh, jax.vmap(one)(seg.X0, seg.data, seg.q, seg.w))
    return (X - seg.X0) / XSCALE[None, :]


__all__ = ["Segments", "segments", "solve", "cost_at", "final", "refine_states", "XSCALE",
           "Linearisation"]
