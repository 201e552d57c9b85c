"""One convention and one hold per rig: what the files of one command share, read from the
flags, each file's own lines and the data of all of them (`reading.read_all`).

Standard library only at module level (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import argparse
import sys

from .common import CliError, one_line
from .flags import CONVENTION_FLAGS, error_in_flags


def with_hold(paths, trajs: list, metas: list[dict], args: argparse.Namespace) -> list:
    """The trajectories with one hold for the rig: `--hold`, else each file's line, else read
    from the data of every file that does not state it (printed when it is not the default
    held reading, or when the data fit neither)."""
    if getattr(args, "hold", None) is not None:
        return trajs
    open_ = [i for i, m in enumerate(metas) if "hold" not in m]
    if not open_:
        return trajs
    from .._judge.hold_choice import detect_hold
    from .._model.trajectory import Trajectory

    try:
        report = detect_hold([trajs[i] for i in open_])
    except ValueError:  # too short or no input power: the fit says so itself
        return trajs
    which = str(paths[open_[0]]) if len(open_) == 1 else f"{len(open_)} files"
    if report.reading in ("continuous", "neither"):
        print(f"{which}: hold {report.hold} (not stated; {report.evidence}); state it with "
              "--hold", file=sys.stderr)
    return [Trajectory(tr.t, tr.q, tr.v, tr.qd, tr.mask, hold=report.hold,
                       convention=tr.convention) if i in open_ else tr
            for i, tr in enumerate(trajs)]


def in_conventions(paths, trajs: list, flagged: dict, metas: list[dict],
                    args: argparse.Namespace) -> list:
    """The trajectories in their conventions: flags first, then each file's line, then the
    data's evidence. The files of one rig share one convention: a part that a file's data do
    not show (a weak input, say) is taken from the files that do, by majority; files whose
    data show different conventions are an error naming them."""
    from .._judge.conventions import ConventionError, detect_convention
    from .._model.trajectory import Trajectory

    args.conventions = {}
    sources, reports, errors = [], [], []
    for traj, meta in zip(trajs, metas, strict=True):
        source = {k: "flag" if x not in (None, "auto") else "file" if k in meta and x is None
                  else "detected" for k, x in flagged.items()}
        sources.append(source)
        report = error = None
        if "detected" in source.values():
            given = {k: getattr(traj.convention, k) for k, s in source.items()
                     if s != "detected"}
            try:
                report = detect_convention(traj, given=given)
            except ConventionError as e:
                error = e
        reports.append(report)
        errors.append(error)
    rig = _rig_parts(paths, sources, reports, errors)
    out = []
    for path, traj, source, report in zip(paths, trajs, sources, reports, strict=True):
        if "detected" in source.values():
            parts = {k: getattr(traj.convention, k) for k in CONVENTION_FLAGS}
            followed = []
            for k in CONVENTION_FLAGS:
                if source[k] != "detected":
                    continue
                if report is not None and report.shows(k) or k not in rig:
                    parts[k] = getattr(report.convention, k) if report is not None else parts[k]
                else:
                    parts[k] = rig[k]
                    followed.append(CONVENTION_FLAGS[k])
            conv = type(traj.convention)(**parts)
            traj = Trajectory(traj.t, traj.q, traj.v, traj.qd, traj.mask, hold=traj.hold,
                              convention=conv)
            flags = " ".join(f"{CONVENTION_FLAGS[k]} {parts[k]}" for k in CONVENTION_FLAGS)
            note = ("" if report is None or report.physical or report.determined
                    else " (uncertain: the energy fit is not physical here)")
            tail = (f" ({', '.join(followed)} from the rig's other files, which show it)"
                    if followed else "")
            evidence = "" if report is None else "; " + "; ".join(report.evidence)
            print(f"{path}: convention {flags}{note}{tail}{evidence}", file=sys.stderr)
        args.conventions[str(path)] = {**{k: getattr(traj.convention, k)
                                          for k in CONVENTION_FLAGS}, "source": source}
        out.append(traj)
    return out


def _rig_parts(paths, sources, reports, errors) -> dict:
    """The detected parts the rig's files show, by majority; raises when no file shows a
    needed part and one failed, or when the files that show a part disagree about it."""
    from collections import Counter

    votes: dict[str, Counter] = {k: Counter() for k in CONVENTION_FLAGS}
    for report in reports:
        if report is None:
            continue
        for k in CONVENTION_FLAGS:
            if report.shows(k):
                votes[k][getattr(report.convention, k)] += 1
    rig = {}
    for k, count in votes.items():
        if not count:
            continue
        (best, n), *rest = count.most_common()
        if rest and rest[0][1] * 3 > n:  # no clear majority: the files disagree
            which = {v: [str(p) for p, r in zip(paths, reports, strict=True)
                         if r is not None and r.shows(k) and getattr(r.convention, k) == v]
                     for v in count}
            raise CliError(
                f"the files disagree about {CONVENTION_FLAGS[k]}: " + "; ".join(
                    f"{CONVENTION_FLAGS[k]} {v} in {', '.join(ps[:3])}"
                    + (f" and {len(ps) - 3} more" if len(ps) > 3 else "")
                    for v, ps in which.items())
                + f". Give {CONVENTION_FLAGS[k]}, or fit the files of each rig separately.")
        rig[k] = best
    for path, source, error in zip(paths, sources, errors, strict=True):
        if error is None:
            continue
        missing = [k for k, s in source.items() if s == "detected" and k not in rig]
        if missing:
            raise CliError(f"{path}: {error_in_flags(error, one_line(error))}") from error
    return rig
