"""Reading and writing trajectories: CSV (optionally gzipped), NPZ and MATLAB `.mat` files.

Only NumPy (and SciPy for `.mat`) at import. Files keep their own angle convention (the returned
`Trajectory`'s `Convention`) and their time stamps exactly as recorded. Every problem with a file
raises `ValueError` naming the file, the column or argument at fault and what was expected.
"""

from __future__ import annotations

import contextlib
import math
import os
import secrets
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .formats import READERS, WRITERS, assemble, file_suffix, gaps_of
from .formats import SUFFIXES as SUFFIXES

if TYPE_CHECKING:  # annotations only: importing jaxtyping's jax names would import jax
    from jaxtyping import Float
    from numpy.typing import ArrayLike

    from .._model.trajectory import Trajectory

NAMES = ("t", "q1", "q2", "v", "w1", "w2")
MIN_SAMPLES = 7  # six parameters need at least seven samples (six energy differences)
# Speeds no rig reaches [rad/s]: the QUBE motor's no-load speed at its 15 V maximum is
# 15 / 0.042 = 357 rad/s; a pendulum falling from upright reaches about 20-40 rad/s.
# Sample rates a rig's log can have [Hz]; outside them the time column is in another unit.
MIN_RATE, MAX_RATE = 10.0, 1e5
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}

# Radian data in degrees moves 57x faster, so these flag all but very slow motions.
MAX_SPEED = {"q1": 400.0, "q2": 150.0}


# ------------------------------------------------------------------------------- validation


def _excursions(x: np.ndarray, hysteresis: float) -> np.ndarray:
    """Peak-to-peak swings between turning points (reversals under `hysteresis` ignored)."""
    out, last_turn, ext, direction = [], x[0], x[0], 0
    for xi in x[1:]:
        if direction == 0:
            if abs(xi - x[0]) > hysteresis:
                direction, ext = (1 if xi > x[0] else -1), xi
        elif direction * (xi - ext) > 0:
            ext = xi
        elif direction * (ext - xi) > hysteresis:
            out.append(abs(ext - last_turn))
            last_turn, ext, direction = ext, xi, -direction
    return np.asarray(out)


def _degrees_reason(name: str, t: np.ndarray, x: np.ndarray) -> str | None:
    """Why the angle `x` looks like degrees (None if it looks like radians)."""
    dt = float(np.median(np.diff(t)))  # receive-time jitter must not fake speeds: use median
    step = np.abs(np.diff(x))
    # A wrapped radian angle jumps by about 2 pi k once per turn: not a sign of degrees.
    k = np.round(step / (2 * math.pi))
    fast = (step / dt > MAX_SPEED[name]) & ~((k > 0) & (np.abs(step - 2 * math.pi * k) < 0.5))
    if fast.sum() >= max(3, 0.01 * step.size):
        return (
            f"{int(fast.sum())} steps imply more than {MAX_SPEED[name]:g} rad/s at the median "
            f"sample interval {dt:.3g} s (largest step {step.max():.3g})"
        )
    # A swinging pendulum reverses within +-pi, and goes over the top and back only now and
    # then (a swing-up). In degrees every swing of more than about 5 degrees makes a
    # back-and-forth excursion of more than 1.5 "turns": flag when most excursions are that big.
    if name == "q2" and np.ptp(x) > 3 * math.pi:
        swings = _excursions(x, hysteresis=0.1)
        big = int(np.sum(swings > 3 * math.pi))
        if big >= 3 and big >= 0.5 * swings.size:
            return (
                f"{big} of its {swings.size} swings go back and forth over more than 1.5 turns "
                f"(range {x.min():.4g} to {x.max():.4g})"
            )
    return None


def check_arrays(
    t: Float[ArrayLike, " time"],
    q: Float[ArrayLike, "time 2"],
    v: Float[ArrayLike, " time"],
    qd: Float[ArrayLike, "time 2"] | None = None,
    source: str = "data",
    *,
    names: Mapping[str, str] | None = None,
    check_units: bool = True,
) -> tuple[Float[np.ndarray, " time"], Float[np.ndarray, "time 2"], Float[np.ndarray, " time"],
           Float[np.ndarray, "time 2"] | None]:
    """Validate one experiment's arrays; shared by the file readers and the hardware reader.

    **Arguments:**

    - `t`: sample times [s], shape `(time,)`.
    - `q`: angles [rad] (arm, pendulum), shape `(time, 2)`.
    - `v`: input [V], shape `(time,)`.
    - `qd`: velocities [rad/s], shape `(time, 2)`, or None.
    - `source`: what the arrays came from (a file name), quoted in every message.
    - `names`: the source's names for `t, q1, q2, v, w1, w2`, quoted next to ours.
    - `check_units`: False skips the checks for angles that look like degrees and for times
      that cannot be seconds.

    **Returns:** `(t, q, v, qd)` as float64 NumPy arrays.

    **Raises:** `ValueError` naming `source` and the column when shapes or lengths disagree,
    there are fewer than 7 samples, a value is NaN or infinite (first bad row, counting data
    rows from 0), times are not strictly increasing (first offending row), or an angle looks
    like degrees (suggesting `degrees=True` or `counts_per_rev=`).
    """
    names = dict(names or {})
    label = lambda n: n if names.get(n, n) == n else f"{n} ({names[n]!r} in the file)"  # noqa: E731
    try:
        t, q, v = (np.asarray(a, dtype=float) for a in (t, q, v))
        qd = None if qd is None else np.asarray(qd, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: the data are not numeric arrays ({e}).") from None
    if t.ndim != 1:
        raise ValueError(f"{source}: times {label('t')} must be one column, got shape {t.shape}.")
    n = t.shape[0]
    for what, arr, shape in (("angles q", q, (n, 2)), ("input " + label("v"), v, (n,)),
                             ("velocities qd", qd, (n, 2))):
        if arr is not None and arr.shape != shape:
            raise ValueError(
                f"{source}: {what} must have shape {shape} to match the {n} time samples of "
                f"{label('t')}, got {arr.shape}: input and angles must have the same length."
            )
    if n < MIN_SAMPLES:
        raise ValueError(
            f"{source}: only {n} samples; identifying the six parameters needs at least "
            f"{MIN_SAMPLES}."
        )
    cols = {"t": t, "q1": q[:, 0], "q2": q[:, 1], "v": v}
    if qd is not None:
        cols.update(w1=qd[:, 0], w2=qd[:, 1])
    for name, col in cols.items():
        bad = ~np.isfinite(col)
        if bad.any():
            row = int(np.argmax(bad))
            raise ValueError(
                f"{source}: column {label(name)} has {int(bad.sum())} NaN, infinite or "
                f"unreadable values, the first at row {row} (data rows counted from 0) "
                f"(value {col[row]}); remove or fill them."
            )
    dt = np.diff(t)
    if not (dt > 0).all():
        row = int(np.argmax(dt <= 0)) + 1
        raise ValueError(
            f"{source}: times {label('t')} must be strictly increasing; row {row} (data rows "
            f"counted from 0) has t = {float(t[row])!r} after t = {float(t[row - 1])!r}."
        )
    if check_units:
        step = float(np.median(dt))
        if not (MIN_RATE <= 1.0 / step <= MAX_RATE):
            guess = "ms" if 1e-3 * step < 0.1 and step >= 0.1 else "us" if step >= 1e2 else None
            raise ValueError(
                f"{source}: times {label('t')} do not look like seconds: the median sample "
                f"interval is {step:g} ({1.0 / step:.3g} samples per unit), outside "
                f"{MIN_RATE:g} Hz - {MAX_RATE:g} Hz"
                + (f"; if they are {guess}, pass `time_unit='{guess}'`" if guess else "")
                + " (or `check_units=False` to keep them).")
        for name in ("q1", "q2"):
            reason = _degrees_reason(name, t, cols[name])
            if reason is not None:
                raise ValueError(
                    f"{source}: angle {label(name)} looks like degrees, not radians: {reason}. "
                    "Read it with `degrees=True` (or `counts_per_rev=...` for encoder counts), "
                    "or `check_units=False` if it really is in radians."
                )
    return t, q, v, qd


# ---------------------------------------------------------------------------------- reading


def read_trajectory(
    path: str | os.PathLike,
    *,
    columns: Mapping[str, str] | None = None,
    degrees: bool = False,
    counts_per_rev: int | None = None,
    pendulum_zero: str | None = None,
    arm_sign: int | None = None,
    pendulum_sign: int | None = None,
    hold: str | None = None,
    use_velocities: bool = True,
    check_units: bool = True,
    time_unit: str = "s",
    gaps: str = "warn",
    _with_metadata: bool = False,
) -> Trajectory | list[Trajectory]:
    """Read one experiment from a `.csv`, `.csv.gz`, `.npz` or `.mat` file.

    Our names are `t` [s], `q1`, `q2` (arm and pendulum angle [rad]), `v` [V] and optionally
    `w1`, `w2` (velocities [rad/s]); `q`/`qd` may stand for `(q1, q2)`/`(w1, w2)` as
    `(time, 2)` arrays in NPZ/MAT files.

    - CSV: a header line naming the columns (extra columns are ignored), then one row per
      sample. Lines starting with `#` are comments; the line
      `# sysid_jax: pendulum_zero=down hold=zoh arm_sign=1 pendulum_sign=1` (written by
      `write_trajectory`) supplies the convention and hold.
    - NPZ: arrays `t`, `q` (time, 2) or `q1`, `q2`, `v`, optional `qd` (time, 2) or `w1`, `w2`,
      and optional metadata strings `pendulum_zero`, `hold`, `arm_sign`, `pendulum_sign`.
    - MAT (MATLAB v5/v7 through `scipy.io.loadmat`; v7.3/HDF5 is not supported), what a
      Simulink "To Workspace" or Scope block saves:
      (a) variables `t`, `q1`, `q2`, `v` as column or row vectors, or `q` as a (time, 2)
      matrix; time may also be Simulink's `tout`;
      (b) "Structure With Time": a struct with `time` and `signals.values` (time x channels).
      The struct is found by its variable name; with several signals (a Scope), each is
      found by its `label` or `blockName` (full path or last component), when unique;
      (c) "Array" data whose first column is time: a variable with one column more than
      expected (`v` as (time, 2), `q` as (time, 3)).
      `name[k]` in `columns` picks column `k` (from 0) of a matrix, e.g.
      `columns={"t": "data[0]", "q1": "data[1]", "q2": "data[2]", "v": "data[3]"}`.
      All time vectors used must be identical. MATLAB objects (timeseries, timetable,
      Dataset) cannot be read: save them as arrays or structures.

    **Arguments:**

    - `path`: the file; its suffix picks the format.
    - `columns`: our name -> the file's name for any of `t, q1, q2, v, w1, w2, q, qd`, e.g.
      `{"q1": "theta_arm", "v": "u_effort_corrected"}`.
    - `degrees`: angles (and velocities) are in degrees (per second); converted to rad.
    - `counts_per_rev`: angles (and velocities) are encoder counts (per second); converted.
    - `pendulum_zero`, `arm_sign`, `pendulum_sign`, `hold`: the data's convention and input
      hold (see `Convention`, `Trajectory`). None takes the file's metadata, else "up", +1,
      +1, "zoh". Arguments given override the metadata.
    - `use_velocities`: False ignores velocity columns even when present.
    - `check_units`: False skips the checks for angles that look like degrees and for times
      that cannot be seconds (a sample rate outside 10 Hz - 100 kHz).
    - `time_unit`: the unit of the time column, "s" (default), "ms" or "us" (velocity
      columns are then per that unit too).
    - `gaps`: what to do where the file marks lost samples (`# sysid_jax gap: ...` lines,
      written by `sysid-jax record`; under `hold=zoh` the row before a gap would claim its
      voltage for the whole gap): "warn" (default) loads the file whole and warns with each
      gap's times; "split" returns the pieces between the gaps, a list of `Trajectory`
      (one piece when there is no gap); "ignore" loads it whole, silently.

    **Returns:** a `Trajectory` in the file's own convention (call `to_lab()` to convert),
    with the recorded time stamps unchanged (a list of them with `gaps="split"`). Arrays are
    built with `jnp.asarray`: enable x64 to keep them in float64.

    **Raises:** `ValueError` naming the file and the column or argument (see `check_arrays`).
    """
    path = Path(path)
    suffix = file_suffix(path)
    columns = dict(columns or {})
    unknown = set(columns) - set(NAMES) - {"q", "qd"}
    if unknown:
        raise ValueError(
            f"`columns` has unknown keys {sorted(unknown)}; use our names "
            f"{', '.join(NAMES)} (or q, qd for (time, 2) arrays) as keys."
        )
    if degrees and counts_per_rev is not None:
        raise ValueError("give either `degrees=True` or `counts_per_rev`, not both.")
    if counts_per_rev is not None and not counts_per_rev > 0:
        raise ValueError(f"`counts_per_rev` must be a positive count, got {counts_per_rev!r}.")
    if time_unit not in TIME_UNITS:
        raise ValueError(f"`time_unit` must be one of {tuple(TIME_UNITS)}, got {time_unit!r}.")
    if gaps not in GAP_CHOICES:
        raise ValueError(f"`gaps` must be one of {GAP_CHOICES}, got {gaps!r}.")
    entries, meta = READERS[suffix](path)
    t, q, v, qd = assemble(entries, path, columns, use_velocities)
    t = np.asarray(t, dtype=float) * TIME_UNITS[time_unit]
    scale = math.pi / 180 if degrees else 1.0
    if counts_per_rev is not None:
        scale = 2 * math.pi / counts_per_rev
    q = np.asarray(q, dtype=float) * scale
    # velocities per unit of the time column: per second after the time's conversion
    qd = None if qd is None else np.asarray(qd, dtype=float) * scale / TIME_UNITS[time_unit]
    names = {k: columns.get(k, k) for k in NAMES}
    t, q, v, qd = check_arrays(t, q, v, qd, str(path), names=names, check_units=check_units)
    convention = _convention(path, meta, pendulum_zero, arm_sign, pendulum_sign, hold)
    marked = gaps_of(meta)
    if gaps == "split":
        cuts = _cuts(t, marked, path)
        traj = [_build(t[a:b], q[a:b], v[a:b], None if qd is None else qd[a:b], *convention)
                for a, b in zip([0, *cuts], [*cuts, len(t)], strict=True)]
    else:
        if marked and gaps == "warn":
            _warn_gaps(path, marked)
        traj = _build(t, q, v, qd, *convention)
    return (traj, meta) if _with_metadata else traj


#: The choices of `read_trajectory(gaps=...)`.
GAP_CHOICES = ("warn", "split", "ignore")


def _cuts(t: np.ndarray, marked, path: Path) -> list[int]:
    """The index of the first row after each marked gap."""
    cuts = []
    for _, after, _ in marked:
        i = int(np.searchsorted(t, after - 1e-9))
        if not (0 < i < len(t)) or abs(t[i] - after) > 1e-6:
            raise ValueError(f"{path}: a gap line names the row at t = {after}, which the file "
                             "does not have; was it edited? Read it with `gaps='ignore'`.")
        cuts.append(i)
    return sorted(set(cuts))


def _warn_gaps(path: Path, marked) -> None:
    import warnings

    shown = ", ".join(f"{a:.3f}-{b:.3f} s ({n} lost)" for a, b, n in marked[:5])
    more = f" and {len(marked) - 5} more" if len(marked) > 5 else ""
    warnings.warn(
        f"{path}: {len(marked)} gap(s) in the recording, where samples were lost: {shown}{more}. "
        "The row before each gap does not hold its voltage over the gap; read it with "
        "`gaps='split'` to fit the pieces as separate experiments.", stacklevel=3)


def read_with_metadata(path: str | os.PathLike, **options) -> tuple[Trajectory, dict[str, str]]:
    """`read_trajectory(path, **options)` and the file's metadata (`key=value` strings), from
    which a caller can tell what the file states (its convention, its hold)."""
    return read_trajectory(path, **options, _with_metadata=True)


def _convention(path, meta, pendulum_zero, arm_sign, pendulum_sign, hold):
    def pick(arg, key, default, allowed, cast=str):
        if arg is not None:
            raw, where = arg, f"`{key}`"
        elif key in meta:
            raw, where = meta[key], f"{path}: metadata {key}"
        else:
            return default
        try:
            value = cast(raw)
        except ValueError:
            value = None
        if value not in allowed:
            raise ValueError(f"{where} must be one of {allowed}, got {raw!r}.")
        return value

    return (pick(pendulum_zero, "pendulum_zero", "up", ("up", "down")),
            pick(arm_sign, "arm_sign", 1, (1, -1), int),
            pick(pendulum_sign, "pendulum_sign", 1, (1, -1), int),
            pick(hold, "hold", "zoh", ("zoh", "continuous")))


def _build(t, q, v, qd, pendulum_zero, arm_sign, pendulum_sign, hold):
    import jax.numpy as jnp

    from .._model.trajectory import Convention, Trajectory

    return Trajectory(
        t=jnp.asarray(t), q=jnp.asarray(q), v=jnp.asarray(v),
        qd=None if qd is None else jnp.asarray(qd), hold=hold,
        convention=Convention(pendulum_zero, arm_sign, pendulum_sign),
    )


# ---------------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", **open_options) -> Iterator:
    """Write `path` all at once: the block writes a temporary file in the same folder, which is
    renamed over `path` only when the block ends well (flushed and `os.fsync`ed first).

    A failure, Ctrl-C included, removes the temporary file and leaves `path` as it was (absent
    or the old file): no reader ever sees a partial file. The file gets the permissions of any
    new file (0666 less the umask; the OS applies the umask as it creates it).

    **Arguments:**

    - `path`: the file to write (its folder must exist).
    - `mode`: "wb" or "w"; `open_options`: passed to `os.fdopen` (`encoding`, `newline`).

    **Yields:** the open file object.
    """
    path = Path(path)
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
        except OSError as e:  # named by the file the caller asked for, not the temporary one
            raise OSError(e.errno, e.strerror, str(path)) from e
    else:
        raise FileExistsError(f"{path}: no free temporary name next to it.")
    _PENDING.add(tmp)
    try:
        with os.fdopen(fd, mode, **open_options) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        _PENDING.discard(tmp)


#: Temporary files of `atomic_write`s in progress (what a hard exit must remove).
_PENDING: set[Path] = set()


def discard_pending() -> None:
    """Remove the temporary files of the atomic writes in progress (before a hard exit)."""
    for tmp in list(_PENDING):
        tmp.unlink(missing_ok=True)


def write_trajectory(path: str | os.PathLike, data: Trajectory) -> Path:
    """Write one experiment to a `.csv`, `.csv.gz`, `.npz` or `.mat` file (by suffix).

    The file carries the convention and hold, so `read_trajectory` returns an equal
    `Trajectory`: CSV as the metadata comment line then columns `t,q1,q2,v` (and `w1,w2` when
    velocities are present) at 17 significant digits (exact in float64); NPZ as arrays `t`, `q`,
    `v`, `qd` plus metadata strings; MAT as column vectors `t`, `q1`, `q2`, `v`, `w1`, `w2` plus
    metadata strings. The data go to a temporary file in the same directory, renamed over
    `path` only once complete: a failed write leaves no partial file (and an existing file
    untouched).

    **Arguments:**

    - `path`: the file to write.
    - `data`: an unbatched `Trajectory` without padding (write batches one file per
      experiment, e.g. over `batch.unpad()`).

    **Returns:** the path written.
    """
    path = Path(path)
    suffix = file_suffix(path)
    if data.batch_shape:
        raise ValueError(
            f"{path}: cannot write a batched Trajectory (batch shape {data.batch_shape}); "
            "write one file per experiment, e.g. `for i, tr in enumerate(batch.unpad())`."
        )
    if data.mask is not None and not np.all(np.asarray(data.mask)):
        raise ValueError(f"{path}: the Trajectory has padded samples (`mask`); unpad it first.")
    c = data.convention
    meta = {"pendulum_zero": c.pendulum_zero, "hold": data.hold,
            "arm_sign": str(c.arm_sign), "pendulum_sign": str(c.pendulum_sign)}
    t, q, v = (np.asarray(a, dtype=float) for a in (data.t, data.q, data.v))
    qd = None if data.qd is None else np.asarray(data.qd, dtype=float)
    with atomic_write(path) as f:
        WRITERS[suffix](f, t, q, v, qd, meta)
    return path

