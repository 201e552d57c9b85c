"""`sysid-jax identifiability`: what a recording or a planned input can determine (expected
standard deviations, weakest combinations, effect pairs it cannot separate)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import CliError, load_model, positive, table, wrote
from .reading import add_reading_options, read_all


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "identifiability",
        help="what a recording or planned input determines, before or after recording",
        description="For a recording (a trajectory file) or a planned input (an excitation "
        "file with the columns t,v, played from rest): the expected standard deviation of "
        "each parameter under the encoders' rounding, the weakest parameter combinations, "
        "and the effect pairs the experiment cannot separate (the distance between their "
        "predictions, in noise standard deviations).")
    p.add_argument("file", type=Path, metavar="FILE",
                   help="a recording (any trajectory file) or an excitation CSV (t,v)")
    p.add_argument("--params", default=None, metavar="FIT.json",
                   help="the rig's model (default: the QUBE-Servo 2 preset for a planned "
                   "input, the energy fit of a recording)")
    p.add_argument("--estimate", default=None, metavar="EFFECTS",
                   help="effects (and input_delay) whose parameters join the six, "
                   "comma-separated")
    p.add_argument("--threshold", type=float, default=3.0, metavar="D",
                   help="distance [noise std] below which a pair is inseparable (default 3)")
    p.add_argument("-o", "--out", "--json", dest="json", type=Path, default=None,
                   metavar="OUT",
                   help="write the report as JSON")
    add_reading_options(p, velocity=False)
    p.set_defaults(func=run)


def _is_planned(path: Path) -> bool:
    """An excitation file: a CSV whose header has `t` and `v` and no angle column."""
    if path.suffix.lower() != ".csv" or not path.is_file():
        return False
    with open(path, errors="replace") as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            cols = {c.strip() for c in line.split(",")}
            return {"t", "v"} <= cols and not cols & {"q1", "q2"}
    return False


def run(args: argparse.Namespace) -> int:
    from .._data.excitation import read_excitation
    from .._design.identifiability import identifiability
    from .._model.effects import EFFECTS
    from .._report.fit_json import write_json

    positive("--threshold", args.threshold)
    estimate = [] if not args.estimate else [e.strip() for e in args.estimate.split(",")
                                             if e.strip()]
    unknown = [e for e in estimate if e not in EFFECTS]
    if unknown:
        raise CliError(f"--estimate: unknown effect(s) {unknown}; known: {list(EFFECTS)}.")
    model = None if args.params is None else load_model(args.params)
    if not args.file.exists():
        raise CliError(f"{args.file}: no such file.")
    if _is_planned(args.file):
        try:
            data = read_excitation(args.file)
        except ValueError as e:
            raise CliError(str(e)) from None
        what = "planned input, from rest"
    else:
        args.files = [args.file]
        (data,) = read_all(args)
        what = "recording"
    try:
        rep = identifiability(model, data, counts_per_rev=args.counts_per_rev, estimate=estimate,
                              threshold=args.threshold)
    except ValueError as e:
        raise CliError(f"{args.file}: {e}".replace("(`model=`)", "(--params FIT.json)")) from None
    print(f"{args.file} ({what}):")
    for line in rep.lines():
        print(line.replace("`counts_per_rev=`", "--counts-per-rev N"))
    if rep.pairs:
        print()
        print(table(["effect pair", "distance [noise std]", "separable"],
                    [[f"{p.first} / {p.second}", f"{p.distance:.3g}",
                      "no" if p.distance < rep.threshold else "yes"] for p in rep.pairs]))
    if args.json is not None:
        write_json(args.json, rep.to_json())
        wrote(args.json)
    return 0
