"""Closed-loop twins: records of a QUBE-Servo-like rig held near its unstable point by a
controller that sees only the encoders, in the files' own convention.

`swingup_twin` (energy pumping, then LQR balance; 500 Hz, 2048 counts/rev) and `balance_twin` (a
noisy policy, jittered stamps, a deadband) return angles-only records in `FILE_CONVENTION`
(pendulum zero upright, a positive voltage turning q1 negative); hold and delay are exact.
"""

from __future__ import annotations

import math
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._model.effects import ArmSpring, CoulombArm, Deadzone
from .._model.model import G, Model, qube_servo2
from .._model.trajectory import Convention, Trajectory
from .._signals.quantise import COUNTS_PER_REV
from .twin import rk4

#: The convention of the records: pendulum zero upright, positive voltage turns q1 negative.
FILE_CONVENTION = Convention(pendulum_zero="up", arm_sign=-1, pendulum_sign=1)

#: The swing-up controller hands over to the balance controller within this angle of upright
#: [rad], and back to pumping beyond `DROP`.
CATCH, DROP = 0.3, 0.6
RK4_STEPS = 6  # RK4 steps between two events (events are at most 3 ms apart)


class TwinRun(eqx.Module):
    """One closed-loop record and its truth. Final.

    **Fields:** `traj` (the record, in `FILE_CONVENTION`, angles quantised, no velocities),
    `model` (the true `Model`, lab convention), `catch` (time of the first catch [s], None
    for a balance run), `counts_per_rev`.
    """

    traj: Trajectory
    model: Model
    catch: float | None
    counts_per_rev: int


def lqr_gain(model: Model, q: np.ndarray, r: float) -> np.ndarray:
    """The continuous-time LQR gain K (u = -K x) about upright of `model`'s six parameters
    (lab convention), for state weights `q` (4,) and input weight `r`."""
    from scipy.linalg import solve_continuous_are

    nominal = Model(model.params)
    x0 = jnp.zeros(4)
    A = np.asarray(jax.jacfwd(lambda x: nominal.vector_field(x, jnp.asarray(0.0)))(x0))
    B = np.asarray(jax.jacfwd(lambda u: nominal.vector_field(x0, u))(jnp.asarray(0.0)))
    B = B.reshape(4, 1)
    P = solve_continuous_are(A, B, np.diag(q), np.array([[r]]))
    return (B.T @ P / r).ravel()


def _events(t: np.ndarray, delay: float):
    """The merged event list: each time stamp (kind 0: the controller updates) and each stamp
    plus `delay` (kind 1: the motor starts to see that update), in time order, samples first
    on ties. Returns (times, kinds, indices)."""
    times = np.concatenate([t, t + delay])
    kinds = np.concatenate([np.zeros(t.size, int), np.ones(t.size, int)])
    index = np.concatenate([np.arange(t.size), np.arange(t.size)])
    order = np.lexsort((kinds, times))
    keep = times[order] <= t[-1]
    return times[order][keep], kinds[order][keep], index[order][keep]


@partial(jax.jit, static_argnames=("controller",))
def _run(model, x0, times, kinds, index, noise, offset, step, gains, *, controller):
    """Integrate one record between events; the controller `controller(gains, state, q, h,
    noise) -> (u, state)` runs at every time stamp on the quantised lab angles."""
    n = noise.shape[0]

    def event(carry, inp):
        x, t_prev, u_seen, vbuf, cstate, t_last = carry
        t_e, kind, k = inp
        x = rk4(lambda y: model.vector_field(y, u_seen), x, (t_e - t_prev) / RK4_STEPS,
                RK4_STEPS)

        def sample(args):
            vbuf, cstate = args
            q = jnp.round((x[:2] - offset) / step) * step + offset
            u, cstate = controller(gains, cstate, q, t_e - t_last, noise[k])
            return vbuf.at[k].set(u), cstate, q

        def apply(args):
            vbuf, cstate = args
            return vbuf, cstate, jnp.full(2, jnp.nan)

        vbuf, cstate, q = jax.lax.cond(kind == 0, sample, apply, (vbuf, cstate))
        u_seen = jnp.where(kind == 1, vbuf[k], u_seen)
        t_last = jnp.where(kind == 0, t_e, t_last)
        return (x, t_e, u_seen, vbuf, cstate, t_last), (x, q)

    cstate0 = controller(gains, None, None, None, None)
    carry0 = (x0, times[0], jnp.asarray(0.0), jnp.zeros(n), cstate0, times[0])
    carry, (xs, qs) = jax.lax.scan(event, carry0, (times, kinds, index))
    return xs, qs, carry[3]


# ------------------------------------------------------------------------ the controllers


def _filtered_rate(w, q, q_prev, h, cutoff):
    """A first-order filtered difference (Quanser's 50 s / (s + 50) in discrete form)."""
    a = 1.0 - jnp.exp(-cutoff * h)
    raw = (q - q_prev) / jnp.where(h > 0, h, 1.0)
    return jnp.where(h > 0, w + a * (raw - w), w)


def _swingup(gains, state, q, h, noise):
    """Energy pumping, then LQR within `CATCH` of upright (back to pumping beyond `DROP`).
    `gains`: (K (4,), a2, g a4, pump gain, pump limit, centring gain, centring damping,
    voltage limit, velocity filter cutoff, energy target before the catch is armed).
    `noise`: (armed, unused): before the catch is armed the pump aims below the top, so that
    the catch comes when the run's plan says. `state`: (previous angles, filtered rates,
    balancing flag, started flag)."""
    if state is None:
        return (jnp.zeros(2), jnp.zeros(2), jnp.asarray(0.0), jnp.asarray(0.0))
    K, a2, ga4, k_e, u_pump, k_c, d_c, vmax, cutoff, e_low = (
        gains[:4], *[gains[i] for i in range(4, 13)])
    q_prev, w, balancing, started = state
    q_prev = jnp.where(started > 0, q_prev, q)
    w = _filtered_rate(w, q, q_prev, h, cutoff)
    armed = noise[0] > 0
    q1, q2 = q[0], q[1]
    q2w = jnp.arctan2(jnp.sin(q2), jnp.cos(q2))  # upright at 0
    energy = (0.5 * a2 * w[1] ** 2 + ga4 * (jnp.cos(q2) - 1.0)) / ga4
    target = jnp.where(armed, 0.0, e_low)
    # dE/dt = -coupling cos(q2) q2d q1dd: accelerate the arm against cos(q2) q2d to pump.
    pump = jnp.clip(k_e * (target - energy), -1.0, 1.0) * u_pump * -jnp.tanh(
        jnp.cos(q2) * w[1] / 0.3) - k_c * q1 - d_c * w[0]
    x = jnp.stack([q1, q2w, w[0], w[1]])
    hold = -K @ x
    balancing = jnp.where(armed & (jnp.abs(q2w) < CATCH), 1.0,
                          jnp.where(jnp.abs(q2w) > DROP, 0.0, balancing))
    u = jnp.clip(jnp.where(balancing > 0, hold, pump), -vmax, vmax)
    return u, (q, w, balancing, jnp.asarray(1.0))


def _policy(gains, state, q, h, noise):
    """A noisy linear policy on raw count differences (what a learned policy trained on a
    simulator often is near upright), with a slowly wandering arm set point.
    `gains`: (K (4,), voltage limit, noise std, wander std, wander time constant);
    `noise`: (2,) standard normal draws (the action noise and the set point's)."""
    if state is None:
        return (jnp.zeros(2), jnp.zeros(2), jnp.asarray(0.0), jnp.asarray(0.0))
    K, vmax, sigma, wander, tau = gains[:4], gains[4], gains[5], gains[6], gains[7]
    q_prev, w, target, started = state
    q_prev = jnp.where(started > 0, q_prev, q)
    w = jnp.where(h > 0, (q - q_prev) / jnp.where(h > 0, h, 1.0), w)
    # The set point is an Ornstein-Uhlenbeck process: the arm wanders, as a policy's does.
    decay = jnp.exp(-h / tau)
    target = decay * target + wander * jnp.sqrt(1.0 - decay**2) * noise[1]
    x = jnp.stack([q[0] - target, jnp.arctan2(jnp.sin(q[1]), jnp.cos(q[1])), w[0], w[1]])
    u = jnp.clip(-K @ x + sigma * noise[0], -vmax, vmax)
    return u, (q, w, target, jnp.asarray(1.0))


# ------------------------------------------------------------------------------- the twins


def swingup_model(delay: float = 0.002, friction: float = 0.03, stiffness: float = 0.02,
                  rest: float = 0.1) -> Model:
    """The swing-up twin's plant (lab convention): the QUBE-Servo 2 preset, an input `delay`
    [s], Coulomb `friction` on the arm [V-equivalent] and a cable spring of `stiffness`
    [V/rad] about the arm angle `rest` [rad]."""
    return Model(qube_servo2(), delay, (CoulombArm(friction),
                                        ArmSpring(stiffness, stiffness * rest)))


def balance_model(delay: float = 0.0, deadzone: float = 0.65) -> Model:
    """The balance twin's plant (lab convention): the QUBE-Servo 2 preset, an input `delay`
    [s] and an amplifier deadband of `deadzone` [V]."""
    return Model(qube_servo2(), delay, (Deadzone(deadzone),))


def _quantised_record(model, x0, t, delay, counts_per_rev, rng, noise, gains, controller):
    step = 2 * math.pi / counts_per_rev
    offset = rng.uniform(0, step, size=2)
    times, kinds, index = _events(t, delay)
    xs, qs, v = _run(model, jnp.asarray(x0), jnp.asarray(times), jnp.asarray(kinds),
                     jnp.asarray(index), jnp.asarray(noise), jnp.asarray(offset),
                     jnp.asarray(step), jnp.asarray(gains), controller=controller)
    xs, qs = np.asarray(xs), np.asarray(qs)
    at = kinds == 0
    lab = Trajectory(t, qs[at], np.asarray(v))
    return lab.in_convention(FILE_CONVENTION), xs[at]


def swingup_twin(seed: int = 0, *, run: int = 0, seconds: float = 10.0, rate: float = 500.0,
                 delay: float | None = None, counts_per_rev: int = COUNTS_PER_REV) -> TwinRun:
    """One swing-up-and-balance record (docs/design/simulation.md).

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `seed`: the rig (its delay) and, with `run`, the record (start, catch time, encoder
      offsets) are deterministic functions of it.
    - `run`: which run of that rig (runs of one seed share the rig).
    - `seconds`, `rate`: length [s] and sample rate [Hz].
    - `delay`: input delay [s]; default drawn from 1-3 ms.
    - `counts_per_rev`: encoder resolution (both encoders).

    **Returns:** a `TwinRun`.
    """
    rig = np.random.default_rng([seed, 25, 1])
    delay = float(rig.uniform(0.001, 0.003)) if delay is None else float(delay)
    rng = np.random.default_rng([seed, 25, 1, run])
    model = swingup_model(delay)
    p = model.params
    K = lqr_gain(model, np.array([2.0, 20.0, 0.2, 0.5]), 1.0)
    # Before the catch is armed (1.8-3.5 s in) the pump aims at swings that turn about 0.55 rad
    # short of upright (energy -0.15 of the gravity moment's), so the catch comes then.
    gains = np.concatenate([K, [float(p.pendulum_inertia), G * float(p.gravity_moment), 2.0,
                                10.0, 3.0, 0.05, 10.0, 100.0, -0.15]])
    n = int(round(seconds * rate)) + 1
    t = np.arange(n) / rate
    armed = (t >= rng.uniform(1.8, 3.5)).astype(float)
    x0 = np.array([rng.uniform(-0.2, 0.2), math.pi + rng.uniform(-0.1, 0.1),
                   rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)])
    noise = np.stack([armed, np.zeros(n)], axis=1)
    traj, xs = _quantised_record(model, x0, t, delay, counts_per_rev, rng, noise, gains,
                                 _swingup)
    q2w = np.abs(np.arctan2(np.sin(xs[:, 1]), np.cos(xs[:, 1])))
    caught = np.flatnonzero(q2w < CATCH)
    return TwinRun(traj, model, float(t[caught[0]]) if caught.size else None, counts_per_rev)


def balance_twin(seed: int = 0, *, run: int = 0, seconds: float = 10.0,
                 counts_per_rev: int = COUNTS_PER_REV, delay: float = 0.0,
                 deadzone: float = 0.65) -> TwinRun:
    """One record of a rig balanced upright by a noisy policy (docs/design/simulation.md), with
    time stamps jittered about 2 ms (0.5-3 ms).

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `seed`, `run`: the record is a deterministic function of them.
    - `seconds`: length [s].
    - `counts_per_rev`: encoder resolution; `delay` [s]; `deadzone`: the deadband [V].

    **Returns:** a `TwinRun`.
    """
    rng = np.random.default_rng([seed, 25, 2, run])
    model = balance_model(delay, deadzone)
    K = lqr_gain(model, np.array([4.0, 10.0, 0.5, 0.5]), 2.0)
    gains = np.concatenate([K, [3.5, 0.4, 0.25, 1.5]])
    # Intervals of 0.5-3 ms around a median of 2 ms: a triangular law, as a USB host's
    # receive times are.
    h = rng.triangular(0.0005, 0.0022, 0.003, size=int(seconds / 0.0018) + 10)
    t = np.concatenate([[0.0], np.cumsum(h)])
    t = t[t <= seconds]
    x0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.03, 0.03), 0.0, 0.0])
    traj, _ = _quantised_record(model, x0, t, delay, counts_per_rev, rng,
                                rng.standard_normal((t.size, 2)), gains, _policy)
    return TwinRun(traj, model, None, counts_per_rev)


__all__ = ["TwinRun", "swingup_twin", "balance_twin", "swingup_model", "balance_model",
           "lqr_gain", "FILE_CONVENTION"]
