"""Whether a rig's input was held between samples or continuous, read from its data.

`detect_hold` reads one hold for all of a rig's files (a `HoldReport`): held when the stamps
jitter, else "continuous" when the share beta of the continuous reading (`hold_share`, one more
column of the energy regressor) is above `THRESHOLD`; a beta outside `RANGE` is read as held and
the report says so (why, and the numbers: docs/design/judging.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._estimate.energy import default_quadrature, energy_rows
from .._model.experiments import experiments
from .._model.trajectory import Trajectory
from .._signals.velocity import estimate_velocities

#: beta above this reads the input as continuous.
THRESHOLD = 0.5
#: beta outside this range is neither a held nor a continuous input.
RANGE = (-0.25, 1.25)
#: Sample intervals whose spread (max / min - 1, of the middle 98 %) exceeds this jitter.
JITTER = 0.05


class HoldReport(eqx.Module):
    """`detect_hold`'s answer: `hold` ("zoh" or "continuous"), `beta` (the share of the
    continuous reading in the input power that fits best; None where not computed),
    `reading` ("held", "continuous", "neither" or "jitter") and `evidence` (one line).
    Final."""

    hold: str
    beta: float | None
    evidence: str
    reading: str = "held"


def _rows(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """One experiment's regressor with the hold column, and its left side (weighted)."""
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
    return np.column_stack([A, d0 - d1]) * w[:, None], d0 * w


def hold_share(trajs: Sequence[Trajectory]) -> float:
    """beta (docs/design/judging.md): the least-squares share of the continuous reading of the input
    power, over one experiment or several of one rig (one regression). Velocities are
    estimated from the angles where there are none."""
    parts = [_rows(tr) for tr in trajs]
    M = np.concatenate([m for m, _ in parts])
    y = np.concatenate([d for _, d in parts])
    scale = np.maximum(np.linalg.norm(M, axis=0), 1e-300)
    sol, *_ = np.linalg.lstsq(M / scale, y, rcond=None)
    return float(sol[-1] / scale[-1])


def jitter(traj: Trajectory) -> float:
    """The spread of the sample intervals: max / min - 1 over their middle 98 %."""
    h = np.diff(np.asarray(traj.t, dtype=float))
    lo, hi = np.quantile(h, [0.01, 0.99])
    return float(hi / lo - 1.0) if lo > 0 else np.inf


def detect_hold(data: Trajectory | Sequence[Trajectory]) -> HoldReport:
    """The hold of a rig's input ("zoh" or "continuous") from one experiment or all of them
    (docs/design/judging.md); the experiments' own `hold` is ignored."""
    trajs = experiments(data, lab=False, same_hold=False)  # its own `hold` is ignored
    spread = max(jitter(tr) for tr in trajs)
    if spread > JITTER:
        return HoldReport("zoh", None, (
            f"the time stamps jitter (intervals spread by {spread:.0%}): a rig host's log, "
            "whose input is held"), "jitter")
    beta = hold_share(trajs)
    lo, hi = RANGE
    if not lo <= beta <= hi:
        cause = ("an input delay (the motor answers later than the held reading assumes)"
                 if beta < lo else "feedback on the encoders, a deadband or friction")
        return HoldReport("zoh", beta, (
            f"the energy balance fits best with {beta:.2f} of the continuous reading of the "
            f"input, outside [{lo:g}, {hi:g}]: neither held (0) nor continuous (1) explains it; "
            f"most likely {cause}. Read as held"), "neither")
    hold = "continuous" if beta > THRESHOLD else "zoh"
    return HoldReport(hold, beta, (
        f"the energy balance fits best with {beta:.2f} of the continuous reading of the input "
        f"(0: held, 1: continuous; continuous above {THRESHOLD})"),
        "continuous" if hold == "continuous" else "held")


__all__ = ["detect_hold", "hold_share", "jitter", "HoldReport", "THRESHOLD", "RANGE"]
