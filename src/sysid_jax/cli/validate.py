"""`sysid-jax validate`: compare an identified model with a measurement it was not fitted on."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import load_model, positive, table, wrote
from .reading import add_reading_options, read_all


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "validate",
        help="compare an identified model with a measurement (fit %%, residual tests, figure)",
        description="Simulate the model given by --params on the measurement DATA: fit % as "
        "MATLAB's compare defines it for the free run and the k-step-ahead prediction "
        "(--horizon, default 0.2 s), and the residual tests of MATLAB's resid (autocorrelation "
        "and input cross-correlation, lags +-25, 99 % band).",
    )
    p.add_argument("data", type=Path, metavar="DATA", help="trajectory file (not fitted on)")
    p.add_argument("--params", required=True, metavar="FIT.json",
                   help="the JSON that `fit --json` wrote (parameters, delay and effects: the "
                   "whole model), or inline JSON as for `simulate --params`")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                   help="write the validation figure")
    p.add_argument("-o", "--out", "--json", dest="json", type=Path, default=None,
                   metavar="OUT",
                   help="write the validation summary as JSON")
    p.add_argument("--horizon", type=float, default=0.2, help="prediction horizon [s]")
    p.add_argument("--residuals", choices=("prediction", "simulation"), default="prediction",
                   help="residuals the tests use (default: the k-step prediction errors)")
    add_reading_options(p, velocity=True)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .._judge.validate import validate
    from .._report.fit_json import write_json

    model = load_model(args.params)
    delay = float(model.delay)
    positive("--horizon", args.horizon)
    args.files = [args.data]
    (traj,) = read_all(args)
    if args.velocity is not None:
        traj = traj.with_velocities(None)
    val = validate(model, traj, horizon=args.horizon, residuals=args.residuals,
                   velocity=args.velocity or "savgol")
    summary = val.to_json()
    rows = [[joint, f"{summary['fit_simulation_percent'][joint]:.1f}",
             f"{summary['fit_prediction_percent'][joint]:.1f}",
             f"{summary['max_abs_autocorrelation'][joint]:.3f}",
             f"{summary['max_abs_crosscorrelation'][joint]:.3f}",
             "yes" if summary["white"][joint] else "no",
             "yes" if summary["independent_of_input"][joint] else "no"]
            for joint in ("arm", "pendulum")]
    print(table(["joint", "free-run fit %", f"{val.horizon:.3g} s-ahead fit %", "max |autocorr|",
                 "max |xcorr u|", "white", "independent"], rows))
    print(f"\n{summary['n_samples']} samples; residual tests on the {args.residuals} errors, "
          f"lags +-25, {100 * val.confidence:g} % band +-{val.band:.3g}; model: input delay "
          f"{1e3 * delay:.3g} ms, effects {', '.join(model.effect_values()) or 'none'}")
    if not all(summary["white"].values()):
        print("white: whether the residual's autocorrelation stays inside the band at every lag "
              "but 0, as the errors of a model that explains everything predictable would. "
              "Quantised angles fail it even for the true model: the encoder's rounding error "
              "is correlated from sample to sample while the angle moves less than a count per "
              "sample, so \"no\" alone does not mean the model is wrong; compare the fit % and "
              "`sysid-jax diagnose`.")
    if args.plot is not None:
        from .._report.validation_figure import validation_figure

        wrote(validation_figure(val, args.plot, title=str(args.data)))
    if args.json is not None:
        record = {**summary, "data": str(args.data), "params_file": str(args.params),
                  "delay_s": delay, "effects": model.effect_values()}
        wrote(write_json(args.json, record))
    return 0
