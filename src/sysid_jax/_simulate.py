"""Simulation of the Furuta pendulum through diffrax.

Zero-order-hold inputs are handled exactly: the solver is told every sample time as a jump time
(`diffrax.ClipStepSizeController(jump_ts=...)`), so it steps to just before each switch and
restarts just after it, and never integrates across a discontinuity of the vector field.
Continuous inputs are linear between samples; their kinks are passed the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._model import FurutaParams, accelerations
from ._trajectory import SEED, Convention, Hold, Trajectory

if TYPE_CHECKING:
    from ._effects import Effect


def input_at(t: Float[Array, ""], ts: Float[Array, " time"], v: Float[Array, " time"],
             hold: Hold) -> Float[Array, ""]:
    """The input voltage at time `t` for samples `v` at times `ts` under `hold`."""
    if hold == "zoh":
        # side="right": at t == ts[k] the new value v[k] applies. The solver never evaluates
        # exactly at a jump (it stops at prevbefore and resumes after nextafter).
        k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 1)
        return v[k]
    return jnp.interp(t, ts, v)


class _VectorField(eqx.Module):
    params: FurutaParams
    ts: Float[Array, " time"]
    v: Float[Array, " time"]
    effect_params: tuple[Array, ...]
    hold: Hold = eqx.field(static=True)
    effects: tuple = eqx.field(static=True)

    def __call__(self, t, y, args):
        q, qd = y[:2], y[2:]
        delay = sum((p[0] for e, p in zip(self.effects, self.effect_params) if e.shifts_input),
                    start=0.0)
        u = input_at(t - delay, self.ts, self.v, self.hold)
        tau1 = tau2 = extra_inertia = 0.0
        for effect, p in zip(self.effects, self.effect_params):
            terms = effect.terms(p, q, qd, u)
            u = terms.u
            tau1 = tau1 + terms.arm_torque
            tau2 = tau2 + terms.pendulum_torque
            extra_inertia = extra_inertia + terms.pendulum_inertia
        qdd = accelerations(self.params, q, qd, u, tau1, tau2, extra_inertia)
        return jnp.concatenate([qd, qdd])


def simulate(
    params: FurutaParams,
    t: Float[ArrayLike, " time"],
    v: Float[ArrayLike, " time"],
    q0: Float[ArrayLike, 2] = (0.0, jnp.pi),
    qd0: Float[ArrayLike, 2] = (0.0, 0.0),
    *,
    hold: Hold = "zoh",
    convention: Convention = SEED,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int | None = None,
    effects: Sequence[tuple[Effect, ArrayLike]] = (),
) -> Trajectory:
    """Simulate the rig for the input samples `v` at times `t`.

    Runs in whatever precision JAX is configured for; the accuracy quoted below needs
    `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `params`: the model's parameters (seed convention).
    - `t`: sample times [s], strictly increasing.
    - `v`: input voltage [V] at those times.
    - `q0`, `qd0`: initial angles [rad] and velocities [rad/s], seed convention (the default is
      the pendulum hanging at rest).
    - `hold`: "zoh" or "continuous" (see `Trajectory`).
    - `convention`: convention of the returned angles (the simulation itself runs in the seed's).
    - `rtol`, `atol`: tolerances of the adaptive 8th-order Dormand-Prince solver.
    - `max_steps`: solver step limit; default 20 per sample plus 10,000.
    - `effects`: unmodelled effects the simulated plant has, as `(effect, params)` pairs
      (`sysid_jax._effects`); applied in order to the (delayed) input. Used to build data
      whose effect the nominal model lacks.

    **Returns:** a `Trajectory` with exact velocities `qd` at the sample times.
    """
    t = jnp.asarray(t, dtype=float)
    v = jnp.asarray(v, dtype=float)
    if t.ndim != 1 or t.shape != v.shape:
        raise ValueError(f"`t` and `v` must be 1-D of equal length, got {t.shape} and {v.shape}.")
    if t.shape[0] < 2:
        raise ValueError("`t` needs at least two samples to simulate.")
    y0 = jnp.concatenate([jnp.asarray(q0, dtype=float), jnp.asarray(qd0, dtype=float)])
    if max_steps is None:
        max_steps = 20 * t.shape[0] + 10_000
    effects = tuple(effects)
    kinds = tuple(e for e, _ in effects)
    eparams = tuple(jnp.atleast_1d(jnp.asarray(p, dtype=float)) for _, p in effects)
    ys = _solve(params, t, v, y0, hold, rtol, atol, max_steps, kinds, eparams)
    traj = Trajectory(t=t, q=ys[:, :2], v=v, qd=ys[:, 2:], hold=hold, convention=SEED)
    return traj if convention == SEED else traj.in_convention(convention)


@eqx.filter_jit
def _solve(params, t, v, y0, hold, rtol, atol, max_steps, effects, effect_params):
    field = _VectorField(params, t, v, effect_params, hold, effects)
    # The input switches at the sample times, shifted by any input delay.
    delay = sum((p[0] for e, p in zip(effects, effect_params) if e.shifts_input), start=0.0)
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol), jump_ts=t[1:-1] + delay
    )
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Dopri8(),
        t0=t[0],
        t1=t[-1],
        dt0=(t[1] - t[0]),
        y0=y0,
        saveat=diffrax.SaveAt(ts=t),
        stepsize_controller=controller,
        max_steps=max_steps,
    )
    return sol.ys


def simulate_batch(params: FurutaParams, t, v, q0, qd0, **kwargs) -> Trajectory:
    """`simulate` over a leading batch axis of `params`, `t`, `v`, `q0`, `qd0` (via `jax.vmap`)."""
    return jax.vmap(lambda p, tt, vv, a, b: simulate(p, tt, vv, a, b, **kwargs))(
        params, jnp.asarray(t), jnp.asarray(v), jnp.asarray(q0), jnp.asarray(qd0)
    )
