"""`sysid-jax export`: a fit's model to take away, linearised about an equilibrium (A, B, C,
D, eigenvalues) and, given the motor constants, in physical units with their uncertainty."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import CliError, positive, wrote

FORMATS = ("json", "mat", "python")
SUFFIX = {"json": ".json", "mat": ".mat", "python": ".py"}


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="a fit's model as a state-space model (json, .mat, python-control)",
        description="Linearise the model of a fit's JSON file about the pendulum upright or "
        "hanging (states q1, q2, q1d, q2d in the lab convention, input v, outputs the "
        "angles; the effects with a linear part included, the input delay beside it), and "
        "with --physical give the physical quantities the six parameters determine, with "
        "their standard deviations. JSON goes to stdout unless -o is given.")
    p.add_argument("fit", type=Path, metavar="FIT.json", help="a fit (`sysid-jax fit -o`)")
    p.add_argument("--linearize", choices=("up", "down"), default="up",
                   help="the equilibrium (default up)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="json, mat (a MATLAB struct `sysid`) or python (a module with the "
                   "arrays and a control.StateSpace); default from the -o suffix, else json")
    p.add_argument("-o", "--out", type=Path, default=None,
                   help="file to write (default: JSON on stdout)")
    p.add_argument("--physical", action="store_true",
                   help="also the physical quantities (needs --Rm and --kt)")
    p.add_argument("--Rm", type=float, default=None, metavar="OHM",
                   help="motor resistance [ohm]")
    p.add_argument("--kt", type=float, default=None, metavar="NM_PER_A",
                   help="motor torque constant [N m/A]")
    p.add_argument("--km", type=float, default=None, metavar="V_S_PER_RAD",
                   help="back-EMF constant [V s/rad] (separates the arm's friction)")
    p.set_defaults(func=run)


def _format(args) -> str:
    if args.format is not None:
        return args.format
    if args.out is None:
        return "json"
    by_suffix = {v: k for k, v in SUFFIX.items()}
    fmt = by_suffix.get(args.out.suffix.lower())
    if fmt is None:
        raise CliError(f"--out {args.out}: give --format (json, mat or python), or a name "
                       "ending in .json, .mat or .py.")
    return fmt


def run(args: argparse.Namespace) -> int:
    from .._model.linear import linearize
    from .._report.export import export_document, physical, write_mat, write_python
    from .._report.fit_json import model_from_json, write_json

    fmt = _format(args)
    if fmt != "json" and args.out is None:
        raise CliError(f"--format {fmt} writes a file: give -o FILE{SUFFIX[fmt]}.")
    if args.physical and (args.Rm is None or args.kt is None):
        raise CliError("--physical needs the motor's --Rm OHM and --kt NM_PER_A (and --km "
                       "V_S_PER_RAD to separate the arm's friction from back-EMF).")
    for flag, value in (("--Rm", args.Rm), ("--kt", args.kt), ("--km", args.km)):
        if value is not None:
            positive(flag, value)
    try:
        record = json.loads(args.fit.read_text())
        model = model_from_json(record)
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise CliError(f"{args.fit}: not a fit's JSON file ({' '.join(str(e).split())}); "
                       "write one with `sysid-jax fit FILE -o FIT.json`.") from e
    linear = linearize(model, args.linearize)
    phys = None
    if args.physical:
        cov = _covariance(record)
        phys = physical(model.params, cov, kt=args.kt, Rm=args.Rm, km=args.km)
    doc = export_document(model, linear, phys, str(args.fit))
    if args.out is None:
        print(json.dumps(doc, indent=2))
        return 0
    {"json": write_json, "mat": write_mat, "python": write_python}[fmt](args.out, doc)
    wrote(args.out)
    eig = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" if z.imag else f"{z.real:.4g}"
                    for z in linear.eigenvalues)
    where = "upright" if args.linearize == "up" else "hanging"
    notes = [f"linearised about the pendulum {where} at u0 = {linear.u0:.3g} V",
             f"eigenvalues {eig} ({'unstable' if linear.unstable else 'stable'})"]
    if linear.left_out:
        notes.append(f"left out (no linear part): {', '.join(linear.left_out)}")
    if linear.delay:
        notes.append(f"input delay {1e3 * linear.delay:.3g} ms beside it")
    print("; ".join(notes))
    return 0


def _covariance(record: dict):
    """The six parameters' covariance in a fit's JSON (its std squared where an older file has
    no covariance; None where it has neither)."""
    import numpy as np

    from .._model.model import PARAM_NAMES

    names = record.get("names", list(PARAM_NAMES))
    cov = record.get("covariance")
    if cov is not None:
        c = np.array([[np.inf if x is None else x for x in row] for row in cov], dtype=float)
        idx = [names.index(n) for n in PARAM_NAMES]
        return c[np.ix_(idx, idx)]
    std = record.get("std")
    if isinstance(std, dict) and all(isinstance(std.get(n), int | float) for n in PARAM_NAMES):
        return np.diag([std[n] ** 2 for n in PARAM_NAMES])
    return None
