"""Simulation of the Furuta pendulum through diffrax.

Zero-order-hold inputs are exact: every sample time is a jump time of the step-size controller,
so no step crosses a switch. Continuous inputs are linear between samples (a first-order hold);
a smooth input fed continuously, as a Simulink plant is, is `simulate_input`'s.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float
from tqdm.auto import tqdm

from .._model.effects import Effect, get_effect
from .._model.model import FurutaParams, Model, as_model
from .._model.trajectory import LAB, Convention, Hold, Trajectory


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
    """The model's one vector field (`Model.vector_field`) fed by the delayed, held input."""

    model: Model
    ts: Float[Array, " time"]
    v: Float[Array, " time"]
    hold: Hold = eqx.field(static=True)

    def __call__(self, t, y, args):
        return self.model.vector_field(y, input_at(t - self.model.delay, self.ts, self.v,
                                                   self.hold))


def simulate(
    params: FurutaParams | Model,
    t: Float[ArrayLike, " time"],
    v: Float[ArrayLike, " time"],
    q0: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, jnp.pi),
    qd0: Float[ArrayLike, " 2"] | tuple[float, float] = (0.0, 0.0),
    *,
    hold: Hold = "zoh",
    convention: Convention = LAB,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int | None = None,
    delay: float | None = None,
    effects: Sequence[Effect | tuple[str | Effect, ArrayLike | Sequence[float]]] = (),
    progress: bool = False,
) -> Trajectory:
    """Simulate the rig for the input samples `v` at times `t`.

    Runs in whatever precision JAX is configured for; the accuracy quoted below needs
    `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `params`: the model's parameters (lab convention): `FurutaParams`, or a whole `Model`
      (parameters, delay and effects).
    - `t`: sample times [s], strictly increasing.
    - `v`: input voltage [V] at those times.
    - `q0`, `qd0`: initial angles [rad] and velocities [rad/s], lab convention (the default is
      the pendulum hanging at rest).
    - `hold`: "zoh" or "continuous" (see `Trajectory`); "continuous" is linear between the
      samples here (`simulate_input` feeds a smooth function of time).
    - `convention`: convention of the returned angles (the simulation itself runs in the lab's).
    - `rtol`, `atol`: tolerances of the adaptive 8th-order Dormand-Prince solver.
    - `max_steps`: solver step limit; default 20 per sample plus 10,000.
    - `delay`: input delay [s] (default: the model's, else 0): the motor sees v(t - delay),
      switching exactly between samples.
    - `effects`: unmodelled effects the simulated plant has, `Effect`s with their parameters
      (`sysid_jax.effects.CoulombArm(0.02)`) or `(name, values)` pairs; applied in order to the
      delayed input. Used to build data whose effect the nominal model lacks.
    - `progress`: a progress bar on stderr (long records are solved in pieces of `PIECE`
      samples, each restarting at a sample time).
    - `progress`: a progress bar on stderr (long records are solved in pieces of `PIECE`
      samples, each restarting at a sample time).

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
    pairs = []
    for e in effects:
        if isinstance(e, tuple) and isinstance(e[0], Effect):
            e = (e[0].name, np.atleast_1d(np.asarray(e[1], dtype=float)))
        if isinstance(e, tuple) and get_effect(e[0]).shifts_input:
            delay = float(np.atleast_1d(e[1])[0])
            continue
        pairs.append(e)
    model = as_model(params, delay=delay, effects=pairs)
    pieces = _pieces(model, t)
    if pieces is None:
        ys = _solve(model, t, t, v, y0, hold, rtol, atol, max_steps)
    else:
        ys = _solve_in_pieces(model, t, v, y0, hold, rtol, atol, pieces, progress)
    traj = Trajectory(t=t, q=ys[:, :2], v=v, qd=ys[:, 2:], hold=hold, convention=LAB)
    return traj if convention == LAB else traj.in_convention(convention)


@eqx.filter_jit
def _solve(model, t, ts, v, y0, hold, rtol, atol, max_steps):
    """The states at times `t`, from `y0` at `t[0]`, under the input samples `v` at `ts`
    (`ts` covers `t`, and reaches back by the input delay)."""
    field = _VectorField(model, ts, v, hold)
    # The input switches at the sample times, shifted by the input delay.
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=rtol, atol=atol), jump_ts=ts[1:-1] + model.delay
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


#: Samples per piece of a long record. The step-size controller's list of input switches
#: costs time in proportion to its length at every step, so one solve over a whole record
#: grows with the square of its length (100 s at 1 kHz: 23 s, 200 s: 85 s); pieces keep it
#: linear. A piece restarts the solver at a sample time, where a held input switches anyway.
PIECE = 2000


def _pieces(model: Model, t) -> tuple[int, int] | None:
    """(samples per piece, input samples kept before each), or None for one solve: short
    records, and traced ones (under `jax.vmap`), whose delay is not a number yet."""
    n = t.shape[0]
    if n <= 2 * PIECE or isinstance(t, jax.core.Tracer):
        return None
    try:
        delay = float(model.delay)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None
    dt = float(np.min(np.diff(np.asarray(t))))
    margin = int(np.ceil(max(delay, 0.0) / dt)) + 2
    return (PIECE, margin) if n > PIECE + 1 + margin else None


def _solve_in_pieces(model, t, v, y0, hold, rtol, atol, pieces, progress):
    """`_solve` piece by piece, each from a state of the one before. All pieces have one
    shape (the last one overlaps its neighbour), so they share one compilation."""
    piece, margin = pieces
    n = t.shape[0]
    starts = list(range(0, n - 1 - piece, piece)) + [n - 1 - piece]
    width = piece + 1 + margin
    chunks = [y0[None]]
    prev, prev_start = y0[None], 0  # the last piece's states, and its first sample
    for a in tqdm(starts, desc="simulate", unit="piece", file=sys.stderr,
                  disable=not progress, leave=False):
        s = int(np.clip(a - margin, 0, n - width))
        out = _solve(model, t[a:a + piece + 1], t[s:s + width], v[s:s + width],
                     prev[a - prev_start], hold, rtol, atol, 20 * (piece + 1) + 10_000)
        known = prev_start + prev.shape[0] - 1  # the last sample with a state so far
        chunks.append(out[known - a + 1:])
        prev, prev_start = out, a
    return jnp.concatenate(chunks)
