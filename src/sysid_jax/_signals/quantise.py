"""Encoder quantisation: the quantiser, and the step read back from quantised data (NumPy).

An incremental encoder reports whole counts, so a measured angle lies on a grid of spacing
`step = 2 pi / counts_per_rev`. Where the grid sits is the encoder's *offset*: the grid points
are `offset + k * step` (k whole). `quantise` puts angles on such a grid; `encoder_step` and
`smallest_change` read the spacing back from data.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

#: Counts per turn of the QUBE-Servo 2's encoders (both joints; shared/REFERENCE.md).
COUNTS_PER_REV = 2048


def quantise(angles: ArrayLike, step: float | None = None, *, counts_per_rev: int | None = None,
             offset: ArrayLike = 0.0) -> np.ndarray:
    """Angles as an encoder reports them: each rounded to the nearest point of its grid.

    Sign convention: `offset` is a point of the grid. The result is
    `offset + step * round((angles - offset) / step)`, so an angle equal to `offset` (or to
    `offset` plus whole steps) is reported unchanged. An encoder whose count 0 is at angle `a`
    has `offset=a`; a grid shifted by `+s` is `offset=s`.

    **Arguments:**

    - `angles`: angles [rad], any shape (e.g. (time, 2) for both joints).
    - `step`: the grid spacing [rad]; or give `counts_per_rev` (`step = 2 pi / counts_per_rev`).
    - `counts_per_rev`: encoder counts per revolution.
    - `offset`: a grid point [rad]; a scalar, or one per channel (broadcast against `angles`,
      e.g. shape (2,) for (time, 2) angles).

    **Returns:** the quantised angles [rad], a float array of the broadcast shape.
    """
    if (step is None) == (counts_per_rev is None):
        raise ValueError("give exactly one of `step` [rad] and `counts_per_rev`.")
    if counts_per_rev is not None:
        if not counts_per_rev > 0:
            raise ValueError(f"`counts_per_rev` must be positive, got {counts_per_rev!r}.")
        step = 2 * math.pi / counts_per_rev
    if not step > 0:
        raise ValueError(f"`step` must be a positive angle, got {step!r}.")
    angles = np.asarray(angles, dtype=float)
    offset = np.asarray(offset, dtype=float)
    return np.round((angles - offset) / step) * step + offset


def smallest_change(x: ArrayLike) -> float:
    """The smallest non-zero change between consecutive samples of `x` (time, ...).

    On quantised data that is the encoder step; on continuous data it is merely small (use
    `encoder_step` to tell the two apart). 0 if `x` never changes.
    """
    d = np.abs(np.diff(np.asarray(x, dtype=float), axis=0)).ravel()
    tiny = 1e-12 * max(float(np.max(np.abs(x))), 1.0)
    d = d[d > tiny]
    return float(d.min()) if d.size else 0.0


def encoder_step(q: ArrayLike) -> float:
    """The encoder step of angles `q` (time, 2): the smallest clearly non-zero change, or 0 if
    the angles look continuous (unless more than nine in ten changes are whole multiples of
    it)."""
    dq = np.abs(np.diff(np.asarray(q, dtype=float), axis=0)).ravel()
    dq = dq[dq > 1e-12]
    if dq.size == 0:
        return 0.0
    step = float(np.min(dq))
    multiples = dq / step
    on_grid = np.abs(multiples - np.round(multiples)) < 1e-3
    return step if on_grid.mean() > 0.9 else 0.0
