"""A QUBE-Servo-2-like "twin": data that behave like recordings from a real commercial rig.

`qube_twin` gives 125 Hz runs of 4 s driven by a bang-bang input of +-`voltage` from a
closed-loop operator, with Coulomb friction on the arm, an input delay and angles quantised to
`counts_per_rev` counts (only angles and input, lab convention). The plant is `Model.vector_field`
under RK4, exact in the delay and the hold, within ~1e-6 rad over 1 s of hard swinging (float64).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .._model.effects import CoulombArm
from .._model.model import FurutaParams, G, Model, qube_servo2
from .._model.trajectory import Trajectory
from .._signals.quantise import quantise

RUNS_PER_RECORD = 4
CHUNK = 8  # records are integrated in batches padded to a multiple of this (see `_records`)
#: Probability that a record's first run is cut at power-on (rig at rest).
P_FROM_REST = 0.25
GAP = (0.2, 2.0)  # seconds between consecutive runs of a record
WARMUP = (1.0, 4.0)  # seconds of swinging before a record's first run (unless from rest)
SUBSTEPS = 16  # RK4 steps on either side of the delayed switch within a sample interval

# The operator (all dimensionless; tuned so that the statistics match the report, as
# `benchmarks/twin.py` prints them)
TARGET_SECONDS = 2.5  # mean duration of one target swing
P_OVER_TOP = 0.04  # probability that a target lies above the top (a spin)
ENERGY_GAIN = 6.0  # pumping command per unit of normalised energy error (saturates at 1)
ARM_RANGE = 1.3  # rad: arm angle at which the centring command reaches 1
ARM_SPEED = 40.0  # rad/s: arm speed at which the centring damping reaches 1
HAZARD_DISAGREE = 1.0  # switching probability per sample when the command opposes the sign
HAZARD_NEUTRAL = 0.30  # ... when the command is zero (chattering)
HAZARD_AGREE = 0.01  # ... when the command fully agrees with the sign
AGREE_SHAPE = 0.25  # exponent of the agreement in the hazard (< 1: long holds sooner)


def true_model(delay: float = 0.004, friction: float = 0.02, gain: float = 1.0) -> Model:
    """The twin's plant: the QUBE-Servo 2 preset (`qube_servo2()`, lab convention, the
    twin's true base parameters) with a motor `gain` times the preset's (every parameter is
    divided by the gain, as the friction in volts is), input `delay` [s], Coulomb arm
    `friction` [V at the preset's gain]."""
    theta = np.asarray(qube_servo2().to_vector()) / gain
    return Model(FurutaParams.from_vector(theta), delay, (CoulombArm(friction / gain),))


def rk4(f, x, h, n):
    """`n` classical Runge-Kutta steps of size `h` of dx/dt = f(x), in a `lax.scan`."""
    def step(x, _):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), None

    return jax.lax.scan(step, x, None, length=n)[0]


@partial(jax.jit, static_argnames=("lag", "substeps"))
def _closed_loop(model, x0, sign0, uniform, target, *, dt, frac, lag, substeps, voltage):
    """Integrate one record (vmapped by the caller) under the operator.

    The motor sees v[k - lag - 1] on [t_k, t_k + frac) and v[k - lag] on [t_k + frac, t_k+1),
    which is v(t - delay) for delay = lag dt + frac exactly. `uniform` drives the switching,
    `target` is the normalised target energy per sample. Returns states (n, 4) at the samples
    and the inputs (n,).
    """
    p = model.params
    scale = p.gravity_moment * G

    def command(x, e_target):
        q1, q2, w1, w2 = x
        c = jnp.cos(q2)
        e = (0.5 * p.pendulum_inertia * w2**2 + p.gravity_moment * G * c) / scale
        # dE/dt contains -coupling cos(q2) q2d q1dd: push the arm against cos(q2) q2d to pump.
        pump = -jnp.tanh(c * w2 / 0.5)
        centre = -q1 / ARM_RANGE - w1 / ARM_SPEED
        # The pumping saturates at 1, so the centring wins beyond ARM_RANGE: the arm stays
        # within about +-2 rad however hard the pendulum is pumped.
        return jnp.tanh(ENERGY_GAIN * (e_target - e)) * pump + centre

    def sample(carry, inputs):
        x, history, current = carry  # history: the last lag + 2 inputs, oldest first
        u01, e_target = inputs
        agree = jnp.clip(command(x, e_target) * current, -1.0, 1.0)
        strength = jnp.abs(agree)
        hazard = HAZARD_NEUTRAL + jnp.where(
            agree < 0, (HAZARD_DISAGREE - HAZARD_NEUTRAL) * strength,
            (HAZARD_AGREE - HAZARD_NEUTRAL) * strength**AGREE_SHAPE)
        current = jnp.where(u01 < hazard, -current, current)
        v = current * voltage
        history = jnp.concatenate([history[1:], v[None]])
        seen_before, seen_after = history[0], history[1]
        x_mid = rk4(lambda y: model.vector_field(y, seen_before), x, frac / substeps, substeps)
        x_new = rk4(lambda y: model.vector_field(y, seen_after), x_mid,
                     (dt - frac) / substeps, substeps)
        return (x_new, history, current), (x, v)

    # Each record starts at rest at power-on: 0 V before its first sample.
    history0 = jnp.zeros((lag + 2,))
    _, (xs, vs) = jax.lax.scan(sample, (x0, history0, sign0), (uniform, target))
    return xs, vs


def _record_samples(seconds: float, rate: float) -> int:
    """Samples integrated per record: enough for the longest plan (a fixed number, so that a
    record's random draws do not depend on the other records)."""
    n_run = int(round(seconds * rate))
    return int(round(WARMUP[1] * rate)) + RUNS_PER_RECORD * (n_run + 1 + int(round(GAP[1] * rate)))


def _record_plan(rng: np.random.Generator, seconds: float, rate: float):
    """Cut points (sample indices) of one record's runs and a run's length in samples."""
    n_run = int(round(seconds * rate))
    from_rest = rng.uniform() < P_FROM_REST
    start = 0 if from_rest else int(round(rng.uniform(*WARMUP) * rate))
    starts = []
    for _ in range(RUNS_PER_RECORD):
        starts.append(start)
        start += n_run + 1 + int(round(rng.uniform(*GAP) * rate))
    return starts, n_run + 1


def _target_energy(rng: np.random.Generator, n: int, rate: float) -> np.ndarray:
    """Piecewise-constant target of the normalised pendulum energy E / (gravity_moment g):
    -1 hanging at rest, +1 at rest upright. Mostly swings of 1.2-2.4 rad amplitude, sometimes
    a spin over the top."""
    out = np.empty(n)
    i = 0
    while i < n:
        length = max(1, int(round(rng.exponential(TARGET_SECONDS) * rate)))
        if rng.uniform() < P_OVER_TOP:
            e = rng.uniform(1.05, 1.4)
        else:
            e = -math.cos(rng.uniform(1.2, 2.4))
        out[i:i + length] = e
        i += length
    return out


def _records(n_records: int, *, seed: int, seconds: float, rate: float, delay: float,
             friction: float, voltage: float, gain: float = 1.0):
    """Integrate `n_records` records; returns the record plans, the per-record RNGs (for the
    encoder offsets) and the states (records, samples, 4) and inputs (records, samples)."""
    dt = 1.0 / rate
    lag = int(math.floor(delay / dt + 1e-12))
    frac = delay - lag * dt
    plans, rngs = [], []
    for r in range(n_records):
        # One generator per record, keyed by (seed, record): a record is the same whatever
        # the number of runs asked for, so qube_twin(4) is a prefix of qube_twin(150).
        rng = np.random.default_rng([seed, r])
        plans.append(_record_plan(rng, seconds, rate))
        rngs.append(rng)
    n = _record_samples(seconds, rate)
    uniform = np.empty((n_records, n))
    target = np.empty((n_records, n))
    x0 = np.zeros((n_records, 4))
    sign0 = np.empty(n_records)
    for r, rng in enumerate(rngs):
        uniform[r] = rng.uniform(size=n)
        target[r] = _target_energy(rng, n, rate)
        x0[r] = (rng.uniform(-0.1, 0.1), math.pi + rng.uniform(-0.01, 0.01), 0.0, 0.0)
        sign0[r] = rng.choice([-1.0, 1.0])
    model = true_model(delay, friction, gain)
    run = jax.vmap(lambda a, b, c, d: _closed_loop(
        model, a, b, c, d, dt=dt, frac=frac, lag=lag, substeps=SUBSTEPS, voltage=voltage))
    # Pad the batch to a multiple of CHUNK records: XLA's CPU code for a batch that is not a
    # multiple of the vector width handles the remainder differently (to the last bit), and the
    # swinging pendulum amplifies such bits into a count's difference within seconds. Padded,
    # a record comes out bitwise the same whatever the number of records.
    pad = -n_records % CHUNK
    padded = [np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (x0, sign0, uniform,
                                                                            target)]
    xs, vs = run(*(jnp.asarray(a) for a in padded))
    return plans, rngs, np.asarray(xs)[:n_records], np.asarray(vs)[:n_records]


def qube_twin(n_runs: int, *, seed: int = 0, seconds: float = 4.0, rate: float = 125.0,
              delay: float = 0.004, friction: float = 0.02, voltage: float = 7.0,
              counts_per_rev: int = 2048, gain: float = 1.0) -> list[Trajectory]:
    """`n_runs` angles-only runs of the twin rig (docs/design/simulation.md).

    Needs `jax.config.update("jax_enable_x64", True)`: the RK4 accuracy quoted above and the
    bitwise reproducibility are float64's.

    **Arguments:**

    - `n_runs`: number of runs.
    - `seed`: the runs are a deterministic function of the lab's code (and the other arguments);
      the first runs do not depend on `n_runs`.
    - `seconds`, `rate`: length of one run [s] and sampling rate [Hz].
    - `delay`: input delay [s] (the motor sees v(t - delay)); `friction`: Coulomb friction on
      the arm [V-equivalent], smoothed as tanh(q1d / 0.05) like the library's `CoulombArm`.
    - `voltage`: the bang-bang input's level [V].
    - `gain`: the motor's gain relative to the preset's (`true_model`): 1/6 is a rig whose arm
      responds to the logged voltage six times more weakly than the preset predicts.
    - `counts_per_rev`: encoder resolution (both encoders).

    **Returns:** a list of `Trajectory` (lab convention, `qd=None`), each with time
    starting at 0, `seconds * rate + 1` samples, quantised angles and the input.
    """
    if n_runs < 1:
        raise ValueError(f"`n_runs` must be at least 1, got {n_runs}.")
    if delay < 0:
        raise ValueError(f"`delay` must be non-negative, got {delay}.")
    n_records = -(-n_runs // RUNS_PER_RECORD)
    plans, rngs, xs, vs = _records(n_records, seed=seed, seconds=seconds, rate=rate,
                                   delay=delay, friction=friction, voltage=voltage, gain=gain)
    step = 2 * math.pi / counts_per_rev
    runs = []
    for r, ((starts, length), rng) in enumerate(zip(plans, rngs)):
        offset = rng.uniform(0, step, size=2)  # each encoder's zero, a fraction of a count
        for s in starts:
            if len(runs) == n_runs:
                break
            q = xs[r, s:s + length, :2]
            q = quantise(q, step, offset=offset)
            t = np.arange(length) / rate
            runs.append(Trajectory(jnp.asarray(t), jnp.asarray(q),
                                      jnp.asarray(vs[r, s:s + length])))
    return runs


def twin_stats(runs: list[Trajectory], counts_per_rev: int = 2048) -> dict:
    """The report's statistics, computed from angles and input only (as a user would).

    Speeds are central differences of the angles (quantisation adds ~0.2 rad/s). A run
    "starts at rest" when on both encoders the first sample interval moves at most 5 counts
    and at most 1/2.5 of what the second interval moves: from rest under an input step delayed
    by d (interval T), the ratio of the two is ((2T - d) / (T - d))^2 - 1, which is 3 to 8 for
    d in [0, T/2]; a joint already moving at w moves about w T in both. (Speed thresholds do not
    work at 125 Hz: the QUBE's arm reaches ~2.7 rad/s within the first interval from rest.)
    "Over the top" when the pendulum passes an upright angle (a multiple of 2 pi); "full turn"
    when its span is at least 2 pi.
    """
    intervals, switches, spans, pend_speed, arm_speed, arm_range = [], [], [], [], [], []
    over_top = full_turn = in_motion = 0
    for tr in runs:
        t, q, v = (np.asarray(x) for x in (tr.t, tr.q, tr.v))
        dt = t[1] - t[0]
        k = np.flatnonzero(np.diff(np.sign(v)) != 0) + 1
        switches.append(len(k))
        intervals.extend(np.diff(k))
        q2 = q[:, 1]
        spans.append(q2.max() - q2.min())
        full_turn += spans[-1] >= 2 * math.pi
        over_top += np.floor(q2.max() / (2 * math.pi)) != np.floor(q2.min() / (2 * math.pi))
        w = np.gradient(q, dt, axis=0)
        pend_speed.append(np.abs(w[:, 1]).max())
        arm_speed.append(np.abs(w[:, 0]).max())
        arm_range.append(np.abs(q[:, 0]).max())
        d1, d2 = np.abs(q[1] - q[0]), np.abs(q[2] - q[1])
        count = 2 * math.pi / counts_per_rev
        in_motion += not np.all((d1 <= 5.5 * count) & (d2 >= 2.5 * d1))
    intervals = np.asarray(intervals)
    n = len(runs)
    return {
        "runs": n,
        "rate_hz": float(1.0 / dt),
        "levels": sorted({float(x) for tr in runs for x in np.unique(np.asarray(tr.v))}),
        "switch_interval_median_ms": float(np.median(intervals) * dt * 1e3),
        "switch_interval_p95_ms": float(np.quantile(intervals, 0.95) * dt * 1e3),
        "switch_interval_median_samples": float(np.median(intervals)),
        "switches_per_run_median": float(np.median(switches)),
        "switches_per_run_range": (int(np.min(switches)), int(np.max(switches))),
        "pendulum_span_median_rad": float(np.median(spans)),
        "pendulum_max_speed_median_rad_s": float(np.median(pend_speed)),
        "arm_max_speed_median_rad_s": float(np.median(arm_speed)),
        "arm_abs_max_rad": float(np.max(arm_range)),
        "arm_abs_max_median_rad": float(np.median(arm_range)),
        "fraction_over_top": over_top / n,
        "fraction_full_turn": full_turn / n,
        "fraction_start_in_motion": in_motion / n,
    }
