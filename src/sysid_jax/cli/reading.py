"""Reading trajectory files at the command line: the reading flags, the angle convention
(stated by a flag, by the file, or detected from the data), and library messages in flags.

Standard library only at module level (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import argparse
import re
import sys

from .._model.names import VELOCITY_METHODS
from .common import CliError, one_line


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


#: The convention's parts and their flags.
CONVENTION_FLAGS = {"pendulum_zero": "--pendulum-zero", "arm_sign": "--arm-sign",
                    "pendulum_sign": "--pendulum-sign"}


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


# Library argument names as the command line spells them, for messages raised below it.
_FLAG_PATTERNS = (
    (re.compile(r"`columns=\{'(\w+)': '?([^'}]*)'?\}`"),
     lambda m: f"--columns {m[1]}={'NAME' if m[2].strip() == '...' else m[2]}"),
    (re.compile(r"`counts_per_rev=[^`]*`"), "--counts-per-rev N"),
    (re.compile(r"`check_units=False`"), "--no-unit-check"),
)
_FLAG_WORDS = (
    ("`time_unit='ms'`", "--time-unit ms"), ("`time_unit='us'`", "--time-unit us"),
    ("`check_units=False` to keep them", "--no-unit-check to keep them"),
    ("`degrees=True`", "--degrees"), ("`counts_per_rev=`", "--counts-per-rev"),
    ("`counts_per_rev`", "--counts-per-rev"), ("`columns`", "--columns"),
    ("`allow_unphysical=True`", "--allow-unphysical"), ("`pendulum_zero`", "--pendulum-zero"),
    ("`arm_sign`", "--arm-sign"), ("`pendulum_sign`", "--pendulum-sign"), ("`hold`", "--hold"),
)


def in_flags(message: str) -> str:
    """A library message with its argument names replaced by the command line's flags."""
    for python, flag in _FLAG_WORDS:
        message = message.replace(python, flag)
    for pattern, flag in _FLAG_PATTERNS:
        message = pattern.sub(flag, message)
    return message


def read_all(args: argparse.Namespace) -> list:
    """The trajectories of `args.files`, read with the reading flags, each in its convention
    (stated by a flag, by the file, or detected from the data); errors name the file.

    Sets `args.conventions`: per file, the convention's flags and where each part came from.
    """
    from .._data.files import read_with_metadata

    out = []
    args.conventions = {}
    for path in args.files:
        flagged = {k: getattr(args, k, None) for k in CONVENTION_FLAGS}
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
        traj = _in_convention(path, traj, flagged, meta, args)
        out.append(_with_hold(path, traj, meta, args))
    return out


def _with_hold(path, traj, meta: dict, args: argparse.Namespace):
    """`traj` with its hold: `--hold`, else the file's line, else read from the data (a
    continuous input, as Simulink logs, fits the energy balance as continuous; printed)."""
    if getattr(args, "hold", None) is not None or "hold" in meta:
        return traj
    from .._judge.hold_choice import detect_hold
    from .._model.trajectory import Trajectory

    try:
        report = detect_hold(traj)
    except ValueError:  # too short or no input power: the fit says so itself
        return traj
    if report.hold == traj.hold:
        return traj  # held, as files without a hold line are read by default: nothing to say
    print(f"{path}: hold {report.hold} (the file does not state it; {report.evidence}); "
          f"state it with --hold", file=sys.stderr)
    return Trajectory(traj.t, traj.q, traj.v, traj.qd, traj.mask, hold=report.hold,
                      convention=traj.convention)


def _in_convention(path, traj, flagged: dict, meta: dict, args: argparse.Namespace):
    """`traj` in its convention: flags first, then the file's line, then the data's evidence."""
    source = {k: "flag" if x not in (None, "auto") else "file" if k in meta and x is None
              else "detected" for k, x in flagged.items()}
    conv = traj.convention
    record = {k: getattr(conv, k) for k in CONVENTION_FLAGS}
    if "detected" in source.values():
        from .._judge.conventions import ConventionError, detect_convention
        from .._model.trajectory import Trajectory

        given = {k: record[k] for k, s in source.items() if s != "detected"}
        try:
            report = detect_convention(traj, given=given)
        except ConventionError as e:
            raise CliError(f"{path}: {in_flags(one_line(e))}") from e
        conv = report.convention
        record = {k: getattr(conv, k) for k in CONVENTION_FLAGS}
        traj = Trajectory(traj.t, traj.q, traj.v, traj.qd, traj.mask, hold=traj.hold,
                          convention=conv)
        flags = " ".join(f"{CONVENTION_FLAGS[k]} {record[k]}" for k in CONVENTION_FLAGS)
        note = "" if report.physical else " (uncertain: the energy fit is not physical here)"
        print(f"{path}: convention {flags}{note}; " + "; ".join(report.evidence),
              file=sys.stderr)
    args.conventions[str(path)] = {**record, "source": source}
    return traj


