"""The shared real logs of a home-built Furuta pendulum (macstepien/furuta_pendulum), in one call.

`load_macstepien` returns the logs (`<data>/furuta_macstepien/*.csv.gz`) with time stamps as
recorded (never resampled), angles unwrapped, `pendulum_zero="down"`, `arm_sign=+1`,
`pendulum_sign=-1`, `hold="zoh"`; it warns (`DataQualityWarning`) when the arm turns before the
first logged command. The logs' quirks: docs/design/signals-and-data.md.
"""

from __future__ import annotations

import gzip
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .files import check_arrays, read_trajectory

if TYPE_CHECKING:
    from .._model.trajectory import Trajectory

ENV_VAR = "SYSID_JAX_DATA"
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[4] / "shared" / "data" / "furuta_macstepien"
CONVENTION = {"pendulum_zero": "down", "arm_sign": 1, "pendulum_sign": -1, "hold": "zoh"}
UNLOGGED_TRAVEL = 0.5  # rad the arm may turn before the first logged command (held arm: 0.01)


def unlogged_motion(traj: Trajectory) -> tuple[int, int, float] | None:
    """Where the arm turns more than `UNLOGGED_TRAVEL` while the logged input is still 0,
    before its first command (a log that starts with the first command it hears, zeros
    before): (the first command's sample, the last sample before it where the arm is at rest,
    how far it turns [rad]); None where the input moves from the start, never moves, or the
    arm waits for it."""
    t, q1, v = (np.asarray(x, dtype=float) for x in (traj.t, traj.q[..., 0], traj.v))
    if not np.any(v != 0):
        return None
    first = int(np.argmax(v != 0))
    moved = np.abs(q1[: first + 1] - q1[0])
    if moved.max() <= UNLOGGED_TRAVEL:
        return None
    return first, _left_rest(t, q1, first), float(moved.max())


def _left_rest(t: np.ndarray, q1: np.ndarray, first: int) -> int:
    """The last sample before `first` at which the arm is at rest (within 1e-3 rad of where it
    was 50 ms before), 0 where there is none."""
    back = np.searchsorted(t, t[: first + 1] - 0.05)
    still = np.abs(q1[: first + 1] - q1[back]) <= 1e-3
    still[back == np.arange(first + 1)] = False  # the first 50 ms: no history to judge
    at = np.flatnonzero(still)
    return int(at[-1]) if at.size else 0


def backfilled(traj: Trajectory) -> Trajectory:
    """`traj` with its first logged command applied from where the arm last rests before it
    (`unlogged_motion`'s onset): the repair of a log whose logger joined after the command's
    first message, right for a step.

    **Raises:** `ValueError` where the arm does not turn before the first logged command, or
    where its mean velocity changes sign there (another command moved it before).
    """
    from .._model.trajectory import Trajectory

    missing = unlogged_motion(traj)
    if missing is None:
        raise ValueError("the arm does not turn before the first logged command: there is "
                         "no missing command to fill in.")
    first, begin, _ = missing
    t, q1 = (np.asarray(x, dtype=float) for x in (traj.t, traj.q[..., 0]))
    after = min(traj.n_samples - 1, first + (first - begin))
    before_v = (q1[first] - q1[begin]) / (t[first] - t[begin])
    after_v = (q1[after] - q1[first]) / max(t[after] - t[first], 1e-12)
    if np.sign(before_v) != np.sign(after_v):
        raise ValueError(
            f"the arm turns at {before_v:.3g} rad/s on average before the first logged command "
            f"(t = {t[first]:.3f} s) and at {after_v:.3g} rad/s after it: another command "
            "moved it, which the log does not have.")
    v = np.array(traj.v, dtype=float)
    v[begin:first] = v[first]
    return Trajectory(traj.t, traj.q, v.astype(np.asarray(traj.v).dtype), traj.qd, traj.mask,
                      traj.hold, traj.convention)


class DataQualityWarning(UserWarning):
    """A data file has a known defect that biases identification (the message says which)."""


def data_dir() -> Path:
    """The folder of the logs: `$SYSID_JAX_DATA` (or its `furuta_macstepien` subfolder when it
    has one) if set, else `DEFAULT_DATA_DIR` (`<repo>/../shared/data/furuta_macstepien`)."""
    env = os.environ.get(ENV_VAR)
    if not env:
        return DEFAULT_DATA_DIR
    root = Path(env).expanduser()
    return root / "furuta_macstepien" if (root / "furuta_macstepien").is_dir() else root


def macstepien_logs() -> list[str]:
    """The names of the logs found in `data_dir()`, e.g. `"hardware_signal_response"`."""
    folder = data_dir()
    files = sorted(folder.glob("*.csv.gz")) + sorted(folder.glob("*.csv"))
    return [p.name.removesuffix(".gz").removesuffix(".csv") for p in files]


def _resolve(name_or_path: str | os.PathLike) -> Path:
    path = Path(name_or_path)
    if path.exists() and path.is_file():
        return path
    if path.name != str(name_or_path) or path.suffix in (".csv", ".gz"):
        raise FileNotFoundError(f"{path}: no such file.")
    folder = data_dir()
    for candidate in (folder / f"{path.name}.csv.gz", folder / f"{path.name}.csv"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(
        f"no log named {str(name_or_path)!r} in {folder} (set ${ENV_VAR} to the folder of the "
        f"logs); available: {', '.join(macstepien_logs()) or 'none'}."
    )


def load_macstepien(
    name_or_path: str | os.PathLike,
    *,
    use_velocities: bool = False,
    start: float | str | None = None,
) -> Trajectory:
    """Load one of the shared real logs as a `Trajectory` (see the module notes for its quirks).

    Maps `theta_arm` -> q1, `theta_pend` -> q2, `u_effort_corrected` (when present, else
    `u_effort`) -> v, and `dtheta_arm`, `dtheta_pend` -> qd only when `use_velocities`. The
    convention is `Convention("down", arm_sign=1, pendulum_sign=-1)` (evidence in the module
    notes), `hold="zoh"`; time stamps are kept as logged.

    **Arguments:**

    - `name_or_path`: a bare name such as `"hardware_signal_response"` (looked up in
      `data_dir()`: `$SYSID_JAX_DATA` or `DEFAULT_DATA_DIR`) or a path to a log.
    - `use_velocities`: also return the drive's velocity estimates as `qd`.
    - `start`: keep only samples with `t >= start` [s] (times are not shifted), e.g. the time
      of the first logged command where the warning below says the input is missing before it;
      `"command"` does exactly that where a command is missing (and keeps every sample of a
      complete log).

    **Returns:** the `Trajectory`, in the log's own convention (`.to_lab()` to convert).

    **Warns:** `DataQualityWarning` when the arm turns more than 0.5 rad before the first
    logged command (the command that moved it is missing from the log) and `start` does not
    drop those samples.
    """
    from .._model.trajectory import Trajectory

    path = _resolve(name_or_path)
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt") as f:
        header = f.readline().strip().split(",")
    columns = {"q1": "theta_arm", "q2": "theta_pend", "w1": "dtheta_arm", "w2": "dtheta_pend",
               "v": "u_effort_corrected" if "u_effort_corrected" in header else "u_effort"}
    traj = read_trajectory(path, columns=columns, use_velocities=use_velocities, **CONVENTION)
    t = np.asarray(traj.t)
    missing = unlogged_motion(traj)
    if isinstance(start, str):
        if start != "command":
            raise ValueError(f"`start` must be a time [s], 'command' or None, got {start!r}.")
        start = None if missing is None else float(t[missing[0]])
    if missing is not None and (start is None or start < t[missing[0]]):
        first, onset, travel = missing
        warnings.warn(
            f"{path}: the arm turns {travel:.3g} rad from t = {t[onset]:.4f} s while "
            f"`{columns['v']}` is 0, before the first logged command at t = {t[first]:.4f} s: "
            f"the command that moved it is missing from the log. Pass `start={float(t[first])!r}` "
            "to drop those samples.",
            DataQualityWarning,
            stacklevel=2,
        )
    if start is None:
        return traj
    keep = t >= start
    fields = [np.asarray(x)[keep] for x in (traj.t, traj.q, traj.v)]
    qd = None if traj.qd is None else np.asarray(traj.qd)[keep]
    check_arrays(*fields, qd, f"{path} (samples from `start`={start})")
    import jax.numpy as jnp

    return Trajectory(*(jnp.asarray(x) for x in fields),
                      qd=None if qd is None else jnp.asarray(qd),
                      hold=traj.hold, convention=traj.convention)
