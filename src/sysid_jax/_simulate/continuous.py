"""A continuous-time plant fed a continuous input: what a Simulink model logs.

`simulate_input` takes the input as a function of time, evaluated by the solver wherever it
needs it, and samples the record at the times `t` (`Trajectory(hold="continuous")`): the logged
input is neither held nor linear between the samples.
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._model.model import FurutaParams, Model, as_model
from .._model.trajectory import LAB, Trajectory


class _Field(eqx.Module):
    model: Model
    u: Callable

    def __call__(self, t, y, args):
        return self.model.vector_field(y, self.u(t))


def simulate_input(
    params: FurutaParams | Model,
    t: Float[ArrayLike, " time"],
    u: Callable[[Float[Array, ""]], Float[Array, ""]],
    q0: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, jnp.pi),
    qd0: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, 0.0),
    *,
    kinks: Float[ArrayLike, " k"] | None = None,
    rtol: float = 1e-11,
    atol: float = 1e-11,
    max_steps: int | None = None,
) -> Trajectory:
    """Simulate the rig driven by the continuous input `u(t)` and sample it at `t`.

    **Arguments:**

    - `params`: the model (lab convention): `FurutaParams` or a `Model` (its delay is not
      applied: write it into `u`).
    - `t`: sample times [s], strictly increasing.
    - `u`: the voltage [V] as a JAX-traceable function of time (a scalar), e.g. a saturated
      sine, `lambda t: jnp.clip(6 * jnp.sin(2 * jnp.pi * t), -4, 4)`.
    - `q0`, `qd0`: initial angles [rad] and velocities [rad/s]; default hanging at rest.
    - `kinks`: times where `u` is not smooth (a saturation's corners): the solver steps onto
      them instead of across, as Simulink's zero-crossing detection does.
    - `rtol`, `atol`: tolerances of the adaptive 8th-order Dormand-Prince solver.
    - `max_steps`: solver step limit (default 20 per sample plus 10,000).

    **Returns:** a `Trajectory` (`hold="continuous"`) with the input `u(t)` and the exact
    velocities at the sample times.
    """
    t = jnp.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"`t` must be 1-D with at least two samples, got shape {t.shape}.")
    model = as_model(params)
    y0 = jnp.concatenate([jnp.asarray(q0, dtype=float), jnp.asarray(qd0, dtype=float)])
    k = None if kinks is None else jnp.asarray(np.sort(np.asarray(kinks, dtype=float)))
    ys = _solve(model, t, u, y0, k, rtol, atol,
                max_steps or 20 * int(t.shape[0]) + 10_000)
    v = jnp.vectorize(u)(t)
    return Trajectory(t=t, q=ys[:, :2], v=v, qd=ys[:, 2:], hold="continuous", convention=LAB)


@eqx.filter_jit
def _solve(model, t, u, y0, kinks, rtol, atol, max_steps):
    pid = diffrax.PIDController(rtol=rtol, atol=atol)
    controller = pid if kinks is None else diffrax.ClipStepSizeController(pid, jump_ts=kinks)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_Field(model, u)), diffrax.Dopri8(), t0=t[0], t1=t[-1],
        dt0=(t[1] - t[0]), y0=y0, saveat=diffrax.SaveAt(ts=t),
        stepsize_controller=controller, max_steps=max_steps)
    return sol.ys


__all__ = ["simulate_input"]
