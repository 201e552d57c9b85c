"""Data with a withheld effect: what the diagnosis is checked on.

A plant with the effect is simulated, its angles quantised like a 2048 counts/rev encoder
(with a random sub-count offset, as a real encoder's zero is), and only angles and input are
kept: the diagnosis never sees the label. Needs `jax_enable_x64` for the accuracy the
diagnosis's tests assume.
"""

from __future__ import annotations

import numpy as np

from .._data import excitation
from .._model.effects import EFFECTS
from .._model.model import qube_servo2
from .._model.trajectory import Trajectory
from .._signals.quantise import COUNTS_PER_REV, quantise
from .simulate import simulate

#: Magnitudes at which each effect makes the nominal model's held-out 0.2 s prediction error
#: about 2.3-3x larger than the true model's, on the reference rig and input (as
#: tests/test_diagnose.py::test_reference_magnitudes_double_the_gap checks).
REFERENCE_MAGNITUDE = {
    "coulomb_arm": (0.025,),
    "coulomb_pendulum": (0.01,),
    "input_delay": (0.0007,),
    "deadzone": (0.03,),
    "input_offset": (0.03,),
    "arm_spring": (0.01, 0.0),
    "pendulum_inertia": (0.0001,),
}


def _input(kind: str, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if kind == "swing":
        return excitation.swing(t, f_swing=1.6 + 0.1 * rng.uniform(-1, 1),
                                f_slow=0.23 + 0.05 * rng.uniform(-1, 1))
    if kind == "multisine":
        return excitation.multisine(t, amplitude=3.0, seed=int(rng.integers(1 << 30)))
    raise ValueError(f"`kind` must be 'swing' or 'multisine', got {kind!r}.")


def withheld_data(effects: dict[str, tuple] | None = None, *, seed: int = 0,
                  kind: str = "swing", seconds: float = 10.0, rate: float = 1000.0,
                  scale: float = 1.0) -> Trajectory:
    """Angles-only, quantised data of the QUBE-Servo 2 preset with `effects` in its plant.

    **Arguments:**

    - `effects`: `{name: parameters}` of built-in effects (`sysid_jax.effects.EFFECTS`), e.g.
      `REFERENCE_MAGNITUDE`'s; "input_delay" sets the plant's delay. None: the nominal plant.
    - `seed`: of the input's frequencies and the encoder offsets.
    - `kind`: "swing" (saturated two-sine) or "multisine" input.
    - `seconds`, `rate`: duration [s] and sample rate [Hz]; `scale`: multiplies every
      effect parameter.

    **Returns:** a `Trajectory` of quantised angles and the input (no velocities).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    v = _input(kind, t, rng)
    delay, plant = 0.0, []
    for name, p in (effects or {}).items():
        values = [float(x) * scale for x in p]
        if EFFECTS[name].shifts_input:  # the input delay is the model's, not an effect's
            delay = values[0]
        else:
            plant.append((name, values))
    traj = simulate(qube_servo2(), t, v, delay=delay, effects=plant)
    step = 2 * np.pi / COUNTS_PER_REV
    q = quantise(traj.q, step, offset=rng.uniform(0, step, size=2))
    return Trajectory(traj.t, q, traj.v)
