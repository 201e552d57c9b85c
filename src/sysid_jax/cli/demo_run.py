"""The demo: simulate the reference rig, measure it like an encoder, identify it, re-simulate.

`run_demo` is what `sysid-jax demo` prints and plots: a QUBE-Servo 2 under a saturated swing
input, angles quantised to the encoder's counts, velocities by Savitzky-Golay, the energy fit,
and the identified model re-simulated against the measured angles.
"""

from __future__ import annotations

import math
import time

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Float

from .._data import excitation
from .._estimate.energy import EnergyFit, fit_energy
from .._judge.validate import fit_percent
from .._model.model import FurutaParams, qube_servo2
from .._model.trajectory import Trajectory
from .._signals.quantise import quantise
from .._simulate.simulate import simulate


class DemoResult(eqx.Module):
    """What `run_demo` found (NumPy arrays, lab convention). Final.

    **Fields:**

    - `true`: the simulated rig's `FurutaParams`; `fit`: the `EnergyFit` of the measurement.
    - `t`, `v`: sample times [s] and input [V], shape (time,).
    - `q_measured`: the quantised angles [rad], (time, 2); `q_resimulated`: the identified
      model simulated from the first measured angles at rest, (time, 2).
    - `encoder_zero`: the encoders' zero offset [rad], (2,).
    - `relative_error`: identified / true - 1 per parameter, (6,).
    - `fit_percent`: free-run fit % of the re-simulation (arm, pendulum), (2,).
    - `horizon`: time [s] until the re-simulation first departs from the measured angles by
      more than `tolerance` [rad] (the record's end if never).
    - `simulate_seconds`, `fit_seconds`: wall times, compilation included.
    - `counts_per_rev`: the encoder's resolution.
    """

    true: FurutaParams
    fit: EnergyFit
    t: Float[np.ndarray, " time"]
    v: Float[np.ndarray, " time"]
    q_measured: Float[np.ndarray, "time 2"]
    q_resimulated: Float[np.ndarray, "time 2"]
    encoder_zero: Float[np.ndarray, " 2"]
    relative_error: Float[np.ndarray, " 6"]
    fit_percent: Float[np.ndarray, " 2"]
    horizon: float
    tolerance: float
    simulate_seconds: float
    fit_seconds: float
    counts_per_rev: int = eqx.field(static=True)

    def to_json(self) -> dict:
        """The demo's own numbers, JSON-ready (the fit's are `fit.to_json()`)."""
        seconds = float(self.t[-1] - self.t[0])
        rate = (self.t.shape[0] - 1) / seconds
        return {
            "wall_time_s": self.fit_seconds,
            "velocity": "savgol",
            "true_theta": np.asarray(self.true.to_vector()).tolist(),
            "relative_error": self.relative_error.tolist(),
            "resimulation_fit_percent": self.fit_percent.tolist(),
            "resimulation_horizon_s": self.horizon,
            "resimulation_tolerance_rad": self.tolerance,
            "data": f"simulated QUBE-Servo 2, {seconds:g} s at {rate:g} Hz, swing input, "
                    f"{self.counts_per_rev} counts/rev",
            "encoder_zero_offset_rad": self.encoder_zero.tolist(),
        }


def _horizon(t, q, q_hat, tol: float) -> float:
    """The time until `q_hat` first departs from `q` by more than `tol` [rad] (else the end)."""
    off = np.nonzero(np.max(np.abs(q - q_hat), axis=1) > tol)[0]
    return float(t[off[0]] if off.size else t[-1])


def run_demo(seed: int | None = None, *, seconds: float = 10.0, rate: float = 1000.0,
             counts_per_rev: int = 2048, tolerance: float = 0.1) -> DemoResult:
    """Simulate the QUBE-Servo 2, quantise its angles, identify it and re-simulate the fit.

    The rig starts hanging at rest under the saturated swing input (zero-order hold); the
    angles are quantised like an encoder, velocities estimated by Savitzky-Golay (20 ms) and
    the six parameters identified by the energy method. Needs 64-bit floats
    (`jax_enable_x64`) for the errors the command line prints (about 5e-4 relative).

    **Arguments:**

    - `seed`: zero the encoders at a random sub-count offset drawn with this seed; None zeroes
      them at the hanging rest position (the initial state is then on the quantisation grid).
    - `seconds`, `rate`: length [s] and sample rate [Hz] of the simulated record.
    - `counts_per_rev`: encoder resolution.
    - `tolerance`: the angle error [rad] at which the re-simulation counts as departed
      (0.1 rad is about 33 counts of 2048).

    **Returns:** a `DemoResult`.
    """
    if not (seconds > 0 and rate > 0 and seconds * rate >= 10):
        raise ValueError(f"`seconds` and `rate` must be positive with at least 10 samples, got "
                         f"{seconds} s at {rate} Hz.")
    if counts_per_rev < 1:
        raise ValueError(f"`counts_per_rev` must be a positive integer, got {counts_per_rev}.")
    true = qube_servo2()
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    v = excitation.swing(t)
    start = time.perf_counter()
    q_true = np.asarray(simulate(true, t, v, q0=(0.0, math.pi)).q)
    sim_s = time.perf_counter() - start

    step = 2 * math.pi / counts_per_rev
    zero = (np.zeros(2) if seed is None
            else np.random.default_rng(seed).uniform(-0.5, 0.5, 2) * step)
    q_meas = quantise(q_true, step, offset=zero)
    measured = Trajectory(t, q_meas, v, hold="zoh")

    start = time.perf_counter()
    fit = fit_energy(measured, velocity="savgol")
    theta = np.asarray(jax.block_until_ready(fit.theta))
    fit_s = time.perf_counter() - start

    q_resim = np.asarray(simulate(fit.params, t, v, q0=q_meas[0], qd0=(0.0, 0.0)).q)
    return DemoResult(
        true=true, fit=fit, t=t, v=v, q_measured=q_meas, q_resimulated=q_resim,
        encoder_zero=zero, relative_error=theta / np.asarray(true.to_vector()) - 1.0,
        fit_percent=np.asarray(fit_percent(q_meas, q_resim)),
        horizon=_horizon(t, q_meas, q_resim, tolerance), tolerance=tolerance,
        simulate_seconds=sim_s, fit_seconds=fit_s, counts_per_rev=counts_per_rev,
    )
