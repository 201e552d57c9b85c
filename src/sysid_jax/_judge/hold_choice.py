"""Whether a file's input was held between samples or continuous, read from the data.

A held input (a DAC or PWM updated once per sample, what a rig records) is constant between the
samples, so the power the motor puts in over an interval is v_k times the arm's angle change. A
continuous input (what a Simulink model logs from a continuous plant) changes within the
interval, and its power needs the voltage interpolated. Read as held, a continuous input looks
like an input delay of minus half a sample, which the energy balance can measure: its input side
under a hold mixing the two readings, d_zoh + beta (d_continuous - d_zoh), is linear in beta, so
beta is one more column of the regressor (`hold_share`), estimated with the six parameters by
the same least squares. A held input gives beta near 0, a continuous one near 1.

`detect_hold` takes "continuous" when beta is above `THRESHOLD` (on 1 kHz records with 2048
counts/rev, beta is -0.02-0.02 for held inputs and 0.95-0.98 for continuous ones,
`benchmarks/bench_continuous.py`). The residual alone cannot tell them: quantisation noise
dominates it, and the two readings' residuals differ by a few per cent.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .._estimate.energy import default_quadrature, energy_rows
from .._model.trajectory import Trajectory
from .._signals.velocity import estimate_velocities

#: beta above this reads the input as continuous.
THRESHOLD = 0.5


@dataclass(frozen=True)
class HoldReport:
    """`detect_hold`'s answer: `hold` ("zoh" or "continuous"), `beta` (the share of the
    continuous reading in the input power that fits best) and `evidence` (one line)."""

    hold: str
    beta: float
    evidence: str


def hold_share(traj: Trajectory) -> float:
    """beta (module doc): the least-squares share of the continuous reading of the input
    power. Velocities are estimated from the angles when `traj` has none."""
    estimated = traj.qd is None
    tr = estimate_velocities(traj) if estimated else traj
    quad = default_quadrature(estimated)
    rows = {}
    for hold in ("zoh", "continuous"):
        held = Trajectory(*(None if x is None else jnp.asarray(x)
                            for x in (tr.t, tr.q, tr.v, tr.qd, tr.mask)),
                          hold=hold, convention=tr.convention)
        rows[hold] = energy_rows(held, quadrature=quad, stride=1)
    A, d0, w = (np.asarray(x, dtype=float) for x in rows["zoh"])
    d1 = np.asarray(rows["continuous"][1], dtype=float)
    M = np.column_stack([A, d0 - d1]) * w[:, None]
    scale = np.maximum(np.linalg.norm(M, axis=0), 1e-300)
    sol, *_ = np.linalg.lstsq(M / scale, d0 * w, rcond=None)
    return float(sol[-1] / scale[-1])


def detect_hold(traj: Trajectory) -> HoldReport:
    """The hold of `traj`'s input ("zoh" or "continuous"), from `hold_share` (module doc);
    `traj.hold` is ignored."""
    beta = hold_share(traj)
    hold = "continuous" if beta > THRESHOLD else "zoh"
    evidence = (f"the energy balance fits best with {beta:.2f} of the continuous reading of "
                f"the input (0: held, 1: continuous; continuous above {THRESHOLD})")
    return HoldReport(hold, beta, evidence)


__all__ = ["detect_hold", "hold_share", "HoldReport", "THRESHOLD"]
