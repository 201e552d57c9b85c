"""`sysid-jax demo`: the reference rig simulated, identified, printed and plotted."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import table, written, wrote


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulate the reference rig, identify it, print and plot the result",
        description="Simulate a QUBE-Servo 2 for 10 s at 1 kHz under a saturated swinging "
        "input, quantise the angles to 2048 counts/rev, estimate velocities (Savitzky-Golay) "
        "and identify the six parameters with the energy method.",
    )
    p.add_argument("-o", "--out", "--out-dir", dest="out_dir", default="sysid_demo",
                   type=Path,
                   help="folder for demo.png and demo_fit.json (default: ./sysid_demo)")
    p.add_argument("--seed", type=int, default=None,
                   help="zero the encoders at a random sub-count offset drawn with this seed "
                   "(default: zeroed at the hanging rest position, so the initial state is on "
                   "the quantisation grid)")
    p.add_argument("--no-plot", action="store_true", help="do not write demo.png")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from .._model.model import PARAM_NAMES
    from .._report.fit_json import write_fit
    from .demo_run import run_demo

    res = run_demo(args.seed)
    theta_true = np.asarray(res.true.to_vector())
    theta = np.asarray(res.fit.theta)
    rel = res.relative_error
    worst = int(np.argmax(np.abs(rel)))
    details = res.fit.details()
    fit_pct = res.fit_percent

    print("Reference rig: QUBE-Servo 2, 10 s at 1 kHz, saturated swing input (zero-order "
          f"hold),\nangles quantised to {res.counts_per_rev} counts/rev, velocities by "
          "Savitzky-Golay (20 ms, order 3),\nenergy method with cumulative rows.\n")
    print(table(
        ["parameter", "true", "identified", "rel. error"],
        [[n, f"{a:.6e}", f"{b:.6e}", f"{r:+.2e}"]
         for n, a, b, r in zip(PARAM_NAMES, theta_true, theta, rel, strict=True)],
    ))
    print(f"\nworst relative error: {100 * abs(rel[worst]):.4f} % ({PARAM_NAMES[worst]})")
    print(f"condition number: {details['condition_number']:.4g}   "
          f"residual RMS: {details['residual_rms']:.3e}   rows: {details['n_rows']}")
    print(f"wall time: simulate {res.simulate_seconds:.2f} s, fit {res.fit_seconds:.2f} s "
          "(both include compilation)")
    print(f"re-simulation with the identified parameters: within {res.tolerance} rad of the "
          f"measured angles for {res.horizon:.2f} s;\nfree-run fit over 10 s {fit_pct[0]:.1f} % "
          f"(arm), {fit_pct[1]:.1f} % (pendulum). Near upright the swing is chaotic, so a free "
          "run\neventually departs whatever the parameter error; the horizon is the better "
          "measure.")

    out = Path(args.out_dir)
    paths = [written(write_fit(out / "demo_fit.json", res.fit, files=[], **res.to_json()))]
    if not args.no_plot:
        from .._report.demo_figure import demo_figure

        paths.append(demo_figure(out / "demo.png", res.t, res.q_measured, res.q_resimulated,
                                 PARAM_NAMES, rel, fit_pct, res.horizon, res.tolerance))
    for path in paths:
        wrote(path)
    return 0
