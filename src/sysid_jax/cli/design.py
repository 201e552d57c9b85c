"""`sysid-jax design`: design an excitation for the rig (D-optimal, within its limits) and
write it as an excitation file that `record --excitation-file` and `simulate
--excitation-file` play."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .._model.names import VELOCITY_METHODS
from .common import (
    CliError,
    load_model_and_std,
    positive,
    replacing,
    table,
    warnings_held,
    written,
    wrote,
)
from .reading import add_convention_options, columns


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "design", help="design an excitation that determines the parameters best",
        description="Optimise a smooth input (harmonics squashed into the voltage limit) for "
        "the precision of the model's parameters under the encoders' rounding (the "
        "information of the trajectory fit and the energy fit's own scatter), "
        "within the voltage limit, the arm's range and optionally a slew rate and no full "
        "pendulum turns; check it in simulation and write it as a CSV file with the columns "
        "t,v. Prints the expected standard deviation of each parameter.")
    p.add_argument("--seconds", type=float, required=True, help="duration [s]")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--limit", type=float, required=True, help="voltage limit [V]")
    p.add_argument("--arm-range", type=float, required=True, metavar="RAD",
                   help="largest arm angle from the start [rad]")
    p.add_argument("--no-full-turns", action="store_true",
                   help="keep the pendulum from swinging over the top")
    p.add_argument("--slew", type=float, default=None, metavar="V_PER_S",
                   help="largest input slew rate [V/s] (default: none)")
    p.add_argument("-o", "--out", type=Path, default=Path("excitation.csv"),
                   help="excitation CSV file to write (default excitation.csv)")
    p.add_argument("--params", default=None, metavar="FIT.json",
                   help="the rig's model: a fit's JSON (`fit --json`) or inline JSON as for "
                   "`simulate --params` (default: the QUBE-Servo 2 preset)")
    p.add_argument("--pilot", default=None, metavar="RECORD.csv",
                   help="a short record of a standard input on the rig (e.g. `record "
                   "--excitation multisine`): fit it (the energy fit, as `fit` does) and "
                   "design for the fitted model; the reading flags of `fit` apply to it")
    p.add_argument("--spread", choices=("auto", "box", "none"), default="auto",
                   help="the models the design must serve, its criterion averaged over "
                   "them and every limit kept on each: box: the motor gain x/1.25, the arm "
                   "damping x/3 and the pendulum damping x/10 (what a datasheet does not "
                   "pin down; conservative: the arm range holds for the least damped, "
                   "strongest member); none: the model alone; auto (default): 2 std of each "
                   "parameter either way for a fit (--pilot, or --params with std), else "
                   "none")
    p.add_argument("--for", dest="fits", default="shooting,energy", metavar="FITS",
                   help="the fits to design for: shooting, energy or shooting,energy "
                   "(default both)")
    p.add_argument("--criterion", choices=("worst", "A", "D"), default="worst",
                   help="worst: a power mean of the relative variances that the least "
                   "determined parameter dominates (default); A: their mean; D: the "
                   "log-determinant of the information (D-optimal)")
    p.add_argument("--separate", default=None, metavar="EFFECTS",
                   help="effects whose parameters join the criterion, comma-separated (e.g. "
                   "coulomb_arm,deadzone: an input that tells them apart)")
    p.add_argument("--delay", action="store_true", help="include the input delay")
    p.add_argument("--counts-per-rev", type=int, default=2048, metavar="N",
                   help="encoder counts per turn (the noise; default 2048)")
    p.add_argument("--bandwidth", type=float, default=4.0, metavar="HZ",
                   help="highest frequency of the input [Hz] (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the start (default 0)")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                   help="write the design's figure (input, arm, pendulum, expected stds)")
    g = p.add_argument_group("reading --pilot (as for `fit`; its angles in rad, or --degrees)")
    add_convention_options(g)
    g.add_argument("--hold", default=None, choices=("zoh", "continuous"), help="as for `fit`")
    g.add_argument("--columns", type=columns, default=None, metavar="ROLE=COL,...",
                   help="as for `fit`")
    g.add_argument("--degrees", action="store_true", help="as for `fit`")
    g.add_argument("--velocity", default=None, choices=VELOCITY_METHODS, help="as for `fit`")
    p.set_defaults(func=run)


def _pilot(args: argparse.Namespace):
    """`--pilot`: the energy fit of the record, as `fit` runs it (velocity choice
    included); its model, and its six std (None where one is not finite)."""
    import copy

    import numpy as np

    from .estimators import fit_failures, run_fit
    from .reading import read_all

    if args.params is not None:
        raise CliError("--pilot fits the model from the record; drop --params (or --pilot).")
    ns = copy.copy(args)
    ns.files, ns.rows, ns.independent = [args.pilot], "cumulative", False
    ns.allow_unphysical = False
    ns.counts_per_rev = None  # design's own --counts-per-rev is the noise, not the file's unit
    trajectories = read_all(ns)
    with warnings_held(not getattr(args, "debug", False)), fit_failures(ns, trajectories):
        fit = run_fit("energy", trajectories, ns)
    std = np.asarray(fit.std, dtype=float)
    print(f"pilot {args.pilot}: energy fit, velocities {fit.velocity}; designing for the "
          "fitted model", file=sys.stderr)
    return fit.model, (std if np.all(np.isfinite(std)) else None)


def _spread(choice: str, model, std):
    """The `Spread` of `--spread` (`std`: the six parameters' of a fit of `model`, or None)."""
    import numpy as np

    from .._design.settings import Spread

    if choice == "box":
        return Spread.box()
    if choice == "none" or std is None:
        return None
    return Spread.of_std(np.asarray(model.params.to_vector()), std)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from .._data.excitation import write_excitation
    from .._design.design import DesignError, design_excitation
    from .._design.information import value_of
    from .._design.settings import InputDesign, Limits
    from .._model.effects import EFFECTS
    from .._model.model import Model, qube_servo2

    for flag, value in (("--seconds", args.seconds), ("--rate", args.rate),
                        ("--limit", args.limit), ("--arm-range", args.arm_range),
                        ("--counts-per-rev", args.counts_per_rev),
                        ("--bandwidth", args.bandwidth)):
        positive(flag, value)
    if args.slew is not None:
        positive("--slew", args.slew)
    fits = tuple(f.strip() for f in args.fits.split(",") if f.strip())
    if not fits or set(fits) - {"shooting", "energy"}:
        raise CliError(f"--for {args.fits}: give shooting, energy or shooting,energy.")
    effects = () if not args.separate else tuple(
        e.strip() for e in args.separate.split(",") if e.strip())
    unknown = [e for e in effects if e not in EFFECTS or e == "input_delay"]
    if unknown:
        raise CliError(f"--separate: unknown effect(s) {unknown}; known: "
                       f"{[e for e in EFFECTS if e != 'input_delay']} (the delay is --delay).")
    if args.pilot is not None:
        model, std = _pilot(args)
    elif args.params is None:
        model, std = Model(qube_servo2()), None
    else:
        model, std = load_model_and_std(args.params)
    limits = Limits(args.limit, args.arm_range, full_turns=not args.no_full_turns,
                    slew=args.slew)
    method = InputDesign(effects=effects, estimate_delay=args.delay,
                         counts_per_rev=args.counts_per_rev, bandwidth=args.bandwidth,
                         seed=args.seed, fits=fits, criterion=args.criterion,
                         spread=_spread(args.spread, model, std))
    show = getattr(args, "show_progress", False)

    def say(line):
        if show:
            print(line, file=sys.stderr, flush=True)

    try:
        d = design_excitation(model, args.seconds, args.rate, limits, method=method,
                              progress=say)
    except DesignError as e:
        raise CliError(str(e).replace("arm range", "arm range (--arm-range)")
                       .replace("voltage limit", "voltage limit (--limit)")) from None
    comment = (f"designed by sysid-jax design: {args.seconds:g} s at {args.rate:g} Hz, "
               f"limit {args.limit:g} V, arm range {args.arm_range:g} rad"
               + ("" if args.slew is None else f", slew {args.slew:g} V/s")
               + (", no full turns" if args.no_full_turns else "")
               + f"; for {','.join(fits)}, criterion {args.criterion}"
               + (f"; separating {','.join(effects)}" if effects else "")
               + (f"; robust over {d.spread.source}" if d.spread.size > 1 else "")
               + (f"; for the fit of the pilot {args.pilot}" if args.pilot else "")
               + f"\nplay it held (zero-order hold) at {args.rate:g} Hz from rest")
    written(write_excitation(args.out, d.t, d.v, comment))
    rows, ranges = [], d.relative_spread() if d.spread.size > 1 else {}
    for i, n in enumerate(d.names):
        v = value_of(d.model, n)
        rel = f"{100 * d.std[i] / abs(v):.3g} %" if v else "-"
        e = ("" if d.energy_std is None or i >= 6
             else f"{d.energy_std[i]:.3g} ({100 * d.energy_std[i] / abs(v):.3g} %)")
        lo, hi = ranges.get(n, (np.nan, np.nan))
        rows.append([n, f"{v:.5g}", f"{d.std[i]:.3g}", rel, e]
                    + ([f"{100 * lo:.3g}-{100 * hi:.3g} %"] if ranges else []))
    print(table(["quantity", "value", "expected std (trajectory fit)", "relative",
                 "energy fit"] + (["relative over the spread"] if ranges else []), rows))
    if ranges:
        print(f"\nspread: {d.spread.size} models, {d.spread.source}; every limit is kept on "
              f"each (arm within {float(np.max(d.spread_arm)):.3g} rad on all)")
    arm = float(abs(d.q[:, 0] - d.q[0, 0]).max())
    print(f"\nwrote {args.out}{replacing(args.out)}: {d.t.size} samples, "
          f"|v| <= {abs(d.v).max():.3g} V, arm within "
          f"{arm:.3g} rad in simulation; designed in {d.seconds_taken:.0f} s ({d.steps} "
          "steps)")
    if args.plot is not None:
        from .._report.design_figure import design_figure

        wrote(design_figure(d, args.plot))
    return 0

