"""Reading trajectory files at the command line: the reading flags, the angle convention
(stated by a flag, by the file, or detected from the data), and library messages in flags.

Standard library only at module level (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import argparse
import math
import sys

from .._model.names import VELOCITY_METHODS
from .common import CliError, one_line
from .flags import CONVENTION_FLAGS, in_flags


def columns(text: str) -> dict[str, str]:
    """`--columns ROLE=COL,...` as a dict (an argparse type)."""
    out = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise argparse.ArgumentTypeError(
                f"expected ROLE=COLUMN pairs separated by commas (e.g. "
                f"q1=theta_arm,q2=theta_pend,v=u_effort), got {item!r}")
        out[key.strip()] = value.strip()
    return out


def sign(text: str) -> int | str:
    """`--arm-sign` / `--pendulum-sign`: 1, -1 or auto (an argparse type)."""
    if text == "auto":
        return text
    if text.strip() in ("1", "+1", "-1"):
        return int(text)
    raise argparse.ArgumentTypeError(f"expected 1, -1 or auto, got {text!r}")


def add_convention_options(p) -> None:
    """The convention and unit flags every command that reads files takes."""
    p.add_argument("--pendulum-zero", choices=("up", "down", "auto"), default=None,
                   help="pendulum angle 0 upright or hanging in the files (default: the "
                   "file's, else detected from the data)")
    p.add_argument("--arm-sign", type=sign, default=None, metavar="{1,-1,auto}",
                   help="sign of the arm angle relative to positive voltage (default: the "
                   "file's, else detected)")
    p.add_argument("--pendulum-sign", type=sign, default=None, metavar="{1,-1,auto}",
                   help="direction of the pendulum angle (default: the file's, else detected)")
    p.add_argument("--time-unit", choices=("s", "ms", "us"), default="s",
                   help="unit of the time column (default s)")
    p.add_argument("--no-unit-check", action="store_true",
                   help="keep angles that look like degrees and times that do not look like "
                   "seconds (they are checked by default)")
    p.add_argument("--crop", type=crop, default=None, metavar="T0:T1",
                   help="keep only the samples from T0 to T1 seconds of each file (either may "
                   "be left out: 2:, :8)")
    p.add_argument("--backfill-command", action="store_true",
                   help="the log missed its first command (a logger that joined late): apply "
                   "the first logged command from where the arm last rested before it (a "
                   "step); refused where the arm turns the other way after it")


def crop(text: str) -> tuple[float | None, float | None]:
    """`--crop T0:T1` as (T0, T1), either None (an argparse type)."""
    start, sep, end = text.partition(":")
    try:
        if not sep:
            raise ValueError
        out = tuple(float(x) if x.strip() else None for x in (start, end))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected T0:T1 in seconds (e.g. 2:8, 2: or :8), got {text!r}") from None
    if out[0] is not None and out[1] is not None and not out[1] > out[0]:
        raise argparse.ArgumentTypeError(f"T1 must be after T0, got {text!r}")
    return out


def _cropped(path, traj, window):
    """`traj`'s samples within `window` (`--crop`), its times kept."""
    import numpy as np

    from .._data.files import MIN_SAMPLES
    from .._model.trajectory import Trajectory

    if window is None:
        return traj
    t = np.asarray(traj.t)
    lo = -np.inf if window[0] is None else window[0]
    hi = np.inf if window[1] is None else window[1]
    keep = (t >= lo) & (t <= hi)
    if keep.sum() < MIN_SAMPLES:
        raise CliError(f"{path}: --crop {lo:g}:{hi:g} keeps {int(keep.sum())} samples (the "
                       f"file's times run from {t[0]:g} to {t[-1]:g} s); the fit needs at "
                       f"least {MIN_SAMPLES}.")
    take = lambda x: None if x is None else x[keep]  # noqa: E731
    return Trajectory(take(traj.t), take(traj.q), take(traj.v), take(traj.qd), None,
                      traj.hold, traj.convention)


def _backfilled(path, traj):
    """`traj` with its first logged command filled in (`--backfill-command`); errors name
    the file and the flag."""
    from .._data.datasets import backfilled, unlogged_motion

    if unlogged_motion(traj) is None:  # nothing missing in this file: it is kept as it is
        return traj
    try:
        return backfilled(traj)
    except ValueError as e:
        raise CliError(f"{path}: --backfill-command: {e}") from e


def missing_first_command(traj) -> str | None:
    """A warning where the arm turns while the logged input is still 0, before its first
    command (`unlogged_motion`): no model fits a motion without its cause; else None."""
    import numpy as np

    from .._data.datasets import unlogged_motion

    missing = unlogged_motion(traj)
    if missing is None:
        return None
    from .._data.datasets import backfilled

    first, onset, travel = missing
    t = np.asarray(traj.t, dtype=float)
    at = math.ceil(t[first] * 100 - 1e-6) / 100  # rounded up: no zero-input sample kept
    try:
        backfilled(traj)
        step = (f" If that command was already applied from there (a step), "
                f"--backfill-command applies it from t = {t[onset]:.2f} s, which keeps the "
                "arm's spin-up in the fit.")
    except ValueError:
        step = ""
    return (f"the arm turns {travel:.3g} rad from t = {t[onset]:.2f} s while the input is "
            f"logged as 0, until its first command at t = {t[first]:.3f} s: the log lacks the "
            f"command that moved it. Fit from the first logged command with --crop "
            f"{at:.2f}: or give the column that has it (--columns v=NAME).{step}")


def add_reading_options(p, velocity: bool) -> None:
    """The file-reading flags of `fit`, for the commands that read trajectories after it."""
    add_convention_options(p)
    for flag, kw in (("--hold", {"choices": ("zoh", "continuous")}),
                     ("--columns", {"type": columns, "metavar": "ROLE=COL,..."}),
                     ("--counts-per-rev", {"type": int, "metavar": "N"})):
        p.add_argument(flag, default=None, help="as for `fit`", **kw)
    p.add_argument("--degrees", action="store_true", help="as for `fit`")
    if velocity:
        p.add_argument("--velocity", default=None, choices=VELOCITY_METHODS,
                       help="as for `fit`")
    else:  # angles only: the file's velocities are never read
        p.add_argument("--velocity", default=None, help=argparse.SUPPRESS)


def read_all(args: argparse.Namespace) -> list:
    """The trajectories of `args.files`, read with the reading flags, in one convention and
    one hold per rig (stated by a flag, by each file, or detected from the data of all the
    files); errors name the file.

    Sets `args.conventions`: per file, the convention's flags and where each part came from.
    """
    from .._data.files import read_with_metadata

    read, metas = [], []
    flagged = {k: getattr(args, k, None) for k in CONVENTION_FLAGS}
    for path in args.files:
        try:
            traj, meta = read_with_metadata(
                path, columns=args.columns, degrees=args.degrees,
                counts_per_rev=args.counts_per_rev, hold=args.hold,
                use_velocities=args.velocity is None, time_unit=getattr(args, "time_unit", "s"),
                check_units=not getattr(args, "no_unit_check", False),
                **{k: (None if x == "auto" else x) for k, x in flagged.items()})
        except (ValueError, OSError, KeyError) as e:
            msg = in_flags(one_line(e))
            raise CliError(msg if str(path) in msg else f"{path}: {msg}") from e
        if getattr(args, "backfill_command", False):
            traj = _backfilled(path, traj)
        read.append(_cropped(path, traj, getattr(args, "crop", None)))
        metas.append(meta)
        note = missing_first_command(read[-1])
        if note:
            print(f"{path}: warning: {note}", file=sys.stderr)
    from .rig import in_conventions, with_hold

    read = in_conventions(args.files, read, flagged, metas, args)
    return with_hold(args.files, read, metas, args)
