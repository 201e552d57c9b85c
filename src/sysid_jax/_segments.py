"""Fixed-grid simulation of many short segments at once: the engine of the shooting fit.

Each segment is integrated with one `diffrax` solver step per sample interval (default
`diffrax.Tsit5`, 5th order) inside a `jax.lax.scan`. A zero-order-hold input is then exact: every
step lies inside one hold interval, so the vector field is smooth over each step and no jump
handling is needed (`made_jump=True` restarts the FSAL stage, which belongs to the old input).
Padded steps have zero length and leave the state unchanged.

`simulate_segments` carries a custom JVP: its tangent is built from the per-segment Jacobian
(`jax.jacfwd` over the segment's own 4 initial states and the 7 model quantities), so a
Levenberg-Marquardt solver that materialises the full Jacobian with forward mode pays for
11 tangents instead of one per unknown of the whole problem (4 per segment).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._model import FurutaParams, accelerations


def effect_slices(effects) -> list[slice]:
    """Where each effect's parameters sit in theta: after the six parameters and the delay.

    The input delay (`shifts_input`) has none of its own: it is theta[6].
    """
    out, k = [], 7
    for e in effects:
        n = 0 if e.shifts_input else len(e.param_names)
        out.append(slice(k, k + n))
        k += n
    return out


class _Field(eqx.Module):
    """The vector field with the model's effects (static) applied to the held input."""

    effects: tuple = eqx.field(static=True)

    def __call__(self, t, x, args):
        theta, t0, h, a, b = args
        params = FurutaParams.from_vector(theta[:6])
        # Linear between the two input values of the step (a == b for a zero-order hold).
        frac = (t - t0) / jnp.where(h > 0, h, 1.0)
        u = a + frac * (b - a)
        q, qd = x[:2], x[2:]
        tau1 = tau2 = extra = 0.0
        for effect, sl in zip(self.effects, effect_slices(self.effects)):
            if effect.shifts_input:
                continue
            terms = effect.terms(theta[sl], q, qd, u)
            u = terms.u
            tau1 = tau1 + terms.arm_torque
            tau2 = tau2 + terms.pendulum_torque
            extra = extra + terms.pendulum_inertia
        return jnp.concatenate([qd, accelerations(params, q, qd, u, tau1, tau2, extra)])


_TERM = diffrax.ODETerm(_Field(()))


def default_solver() -> diffrax.AbstractSolver:
    """Tsit5 with plain `lax` loops inside the step (forward-mode differentiable)."""
    return diffrax.Tsit5(scan_kind="lax")


def delayed_input(theta: Float[Array, 7], data: dict, margin: int) -> Float[Array, " steps1"]:
    """The segment's input at its sample points, delayed by theta[6] seconds.

    `data["vext"]` holds the input from `margin` samples before the segment's start; linear
    interpolation in the sample index (mean interval `data["dt"]`) keeps it differentiable
    in the delay.
    """
    vext = data["vext"]
    n = data["t"].shape[0]
    idx = margin + jnp.arange(n, dtype=vext.dtype) - theta[6] / data["dt"]
    return jnp.interp(idx, jnp.arange(vext.shape[0], dtype=vext.dtype), vext)


def simulate_segment(theta: Float[Array, " p"], x0: Float[Array, 4], data: dict, *,
                     margin: int = 0, solver=None, zoh: bool = True,
                     effects: tuple = ()) -> Float[Array, "steps1 4"]:
    """States at the segment's sample times (`data["t"]`), from `x0` at its first sample.

    `theta` is the six parameters (seed order), the input delay [s], then the parameters of
    `effects` (`sysid_jax._effects`; see `effect_slices`).
    """
    solver = default_solver() if solver is None else solver
    term = _TERM if not effects else diffrax.ODETerm(_Field(tuple(effects)))
    u = delayed_input(theta, data, margin)
    t = data["t"]
    a = u[:-1]
    b = a if zoh else u[1:]

    def body(x, inp):
        t0, t1, ak, bk = inp
        args = (theta, t0, t1 - t0, ak, bk)
        state = solver.init(term, t0, t1, x, args)
        x1, _, _, _, _ = solver.step(term, t0, t1, x, args, state, True)
        return x1, x1

    _, xs = jax.lax.scan(body, x0, (t[:-1], t[1:], a, b))
    return jnp.concatenate([x0[None], xs], axis=0)


def make_simulator(margin: int, zoh: bool = True, solver=None, effects: tuple = ()):
    """`sim(theta (p,), X0 (segments, 4), data) -> (segments, steps+1, 4)` with a structured JVP,
    and `jacobians(theta, X0, data) -> (states, d states/d theta, d states/d X0)`.

    p = 7 + the number of `effects` parameters (see `simulate_segment`)."""

    def one(theta, x0, data):
        return simulate_segment(theta, x0, data, margin=margin, solver=solver, zoh=zoh,
                                effects=effects)

    def jac_one(theta, x0, data):
        out = one(theta, x0, data)
        jt, jx = jax.jacfwd(one, argnums=(0, 1))(theta, x0, data)
        return out, jt, jx

    @jax.custom_jvp
    def sim(theta, X0, data):
        return jax.vmap(one, in_axes=(None, 0, 0))(theta, X0, data)

    @sim.defjvp
    def _sim_jvp(primals, tangents):
        theta, X0, data = primals
        dtheta, dX0, _ = tangents
        out, jt, jx = jax.vmap(jac_one, in_axes=(None, 0, 0))(theta, X0, data)
        dout = jnp.einsum("snkt,t->snk", jt, dtheta) + jnp.einsum("snkx,sx->snk", jx, dX0)
        return out, dout

    def jacobians(theta, X0, data):
        return jax.vmap(jac_one, in_axes=(None, 0, 0))(theta, X0, data)

    return sim, jacobians
