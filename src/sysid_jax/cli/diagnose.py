"""`sysid-jax diagnose`: which unmodelled effect separates the model from the data."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import load_model, positive, table, wrote
from .flags import flag_words
from .reading import add_reading_options, read_all


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "diagnose",
        help="find which unmodelled effect separates the model from the data",
        description="Fit the nominal model on part of the data, then try each candidate effect "
        "(Coulomb friction, input delay, deadzone, input offset, arm spring, pendulum inertia) "
        "and keep those that shrink the held-out k-step prediction error beyond chance. "
        "Several files = several experiments of one rig (every third is held out); one file "
        "is split in time. When a significant gap remains, a residual torque is fitted from "
        "a dictionary of state and input features and reported as what is left unexplained.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="trajectory files")
    p.add_argument("-o", "--out", "--json", dest="json", type=Path,
                   default=Path("diagnosis.json"), metavar="OUT",
                   help="the report (default diagnosis.json)")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png", help="the figure")
    p.add_argument("--candidates", default=None, metavar="NAME,...",
                   help="effects to try (default: all built-in ones)")
    p.add_argument("--horizon", type=float, default=0.2, help="prediction horizon [s]")
    p.add_argument("--holdout", type=float, default=1 / 3,
                   help="fraction held out in time for a single experiment")
    p.add_argument("--params", default=None, metavar="FIT.json",
                   help="start the fits from this model (the JSON of `fit --json`, or inline "
                   "JSON as for `simulate --params`; default: the energy fit of the data)")
    add_reading_options(p, velocity=False)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .._judge.diagnose import diagnose
    from .._judge.search import EffectSearch
    from .._report.fit_json import write_json

    positive("--horizon", args.horizon)
    start = {} if args.params is None else {"start": load_model(args.params)}
    trajs = read_all(args)
    cands = None if args.candidates is None else [c.strip() for c in args.candidates.split(",")]
    search = EffectSearch(candidates=cands, horizon=args.horizon, holdout=args.holdout)
    diag = diagnose(trajs, search=search,
                    progress=(lambda line: print(line, file=sys.stderr, flush=True))
                    if getattr(args, "show_progress", False) else None, **start)
    # One report, its suggested settings said as this command's flags.
    record = {**diag.to_json(advice=flag_words), "files": [str(f) for f in args.files]}
    print()
    print(table(["effect", "score", "gap before (arm / pend.)", "gap after", "reduction",
                 "z / needed", ""], [_row(e) for e in record["effects"]]))
    print(f"\nverdict: {', '.join(record['verdict']) or 'none'}\n{record['conclusion']}")
    if record["where"]["strongest_regions"]:
        print("where (nominal model):")
        for line in record["where"]["strongest_regions"][:4]:
            print(f"  - {line}")
    for line in unexplained_lines(record["unexplained"]):
        print(line)
    print(f"({record['seconds']:.0f} s)")
    if args.plot is not None:
        from .._report.diagnosis_figure import diagnosis_figure

        wrote(diagnosis_figure(diag, args.plot, title=", ".join(map(str, args.files)),
                               advice=flag_words))
    wrote(write_json(args.json, record))
    return 0


def _row(e: dict) -> list[str]:
    """A candidate's row of the table: a candidate the screen did not refit has its score
    only."""
    ev = e["evidence"]
    gap = lambda g: f"{g['arm']:.2e} / {g['pendulum']:.2e}"  # noqa: E731
    if not ev["refitted"]:
        return [e["name"], f"{ev['score']:.0f}", gap(e["gap_before"]), "-", "-", "-",
                "not refitted"]
    note = ("selected" if e["selected"] else "passes" if ev["passes"] else
            "did not converge" if not ev["converged"] else
            "unphysical" if ev["bound"] else "")
    return [e["name"], f"{ev['score']:.0f}", gap(e["gap_before"]), gap(e["gap_after"]),
            f"{100 * e['reduction']:.0f} %", f"{ev['z']:.3f} / {ev['z_critical']:.3f}", note]


def unexplained_lines(unexplained: dict) -> list[str]:
    """What the verdict leaves, in lines to print: the share of the nominal held-out gap
    above the noise floor, then each discovered residual torque (`Diagnosis.unexplained`)."""
    lines = [f"unexplained: the verdict leaves {100 * unexplained['gap_share']:.0f} % of the "
             "nominal held-out gap (above the noise floor)"]
    found = unexplained["discovered"]
    if not unexplained["searched"]:
        lines.append("  the remaining gap is within noise (not searched)")
    elif not found:
        tried = unexplained["tried"]
        best = max(tried, key=lambda t: t["z"], default=None)
        lines.append("  nothing significant left" + (
            "" if best is None else f" ({len(tried)} tried; the strongest: {best['joint']}, "
            f"{best['description']}, {100 * best['reduction']:.0f} %, z {best['z']:.1f})"))
    for d in found:
        lines.append(f"  - {d['joint']}: {d['description']}; removes "
                     f"{100 * d['reduction']:.0f} % of the remaining gap "
                     f"(depends on {', '.join(d['features'])})")
    return lines
