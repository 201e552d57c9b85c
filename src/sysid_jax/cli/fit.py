"""`sysid-jax fit`: identify the parameters from trajectory files, print them, write the JSON."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .._model.names import EFFECT_NAMES, VELOCITY_METHODS
from .common import CliError, table, warnings_held, wrote
from .estimators import effects_option, fit_failures, not_finite, run_fit, shooting_options
from .flags import plausibility_in_flags
from .reading import add_convention_options, columns, read_all


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="identify the parameters from trajectory files",
        description="Identify the six parameters from one or more experiments of one rig "
        "(one joint fit by default). Velocities in the files are used unless --velocity is "
        "given; files without velocities get estimates (see --velocity).",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="trajectory files")
    p.add_argument("--method", choices=("energy", "shooting"), default="energy",
                   help="estimator (default energy)")
    p.add_argument("-o", "--out", "--json", dest="json", type=Path, default=None,
                   metavar="OUT",
                   help="write the result as JSON (only if the fit succeeds)")
    add_convention_options(p)
    p.add_argument("--hold", choices=("zoh", "continuous"), default=None,
                   help="how the input was held between samples (default: the file's, else "
                   "read from the data: continuous when the energy balance says so, else zoh)")
    p.add_argument("--columns", type=columns, default=None, metavar="ROLE=COL,...",
                   help="column names, e.g. q1=theta_arm,q2=theta_pend,v=u_effort")
    p.add_argument("--degrees", action="store_true", help="angles in the files are degrees")
    p.add_argument("--counts-per-rev", type=int, default=None, metavar="N",
                   help="angles in the files are encoder counts, N per revolution")
    p.add_argument("--rows", choices=("cumulative", "windowed"), default="cumulative",
                   help="energy-balance rows from t0 or over sliding windows (default "
                   "cumulative)")
    p.add_argument("--velocity", choices=("auto", *VELOCITY_METHODS), default=None,
                   help="estimate velocities with this method, ignoring any in the files "
                   "(default for files without velocities: auto, the method that predicts "
                   "held-out data best, printed; the shooting fit, which needs them only to "
                   "start its segments: savgol)")
    p.add_argument("--allow-unphysical", action="store_true",
                   help="keep a result no real rig can have (negative inertia, damping, "
                   "coupling or gravity moment), labelled as such, instead of refusing it")
    p.add_argument("--independent", action="store_true",
                   help="fit each file on its own instead of one joint fit")
    p.add_argument("--estimate-delay", action="store_true",
                   help="shooting: estimate the input delay too")
    p.add_argument("--effects", default=None, metavar="NAME[,NAME...]",
                   help="shooting: extend the model with these effects and fit their "
                   f"parameters too ({', '.join(EFFECT_NAMES)}; input_delay is "
                   "--estimate-delay); `sysid-jax diagnose` tells which the data need")
    shooting = p.add_argument_group(
        "shooting fit", "settings of --method shooting (the ways out when it does not converge)")
    shooting.add_argument("--start", default=None, metavar="FIT.json|preset",
                          help="start from this model (a fit's JSON, or preset: Quanser's "
                          "QUBE-Servo 2 values; default: the better of the energy fit and a "
                          "regression of the equations of motion)")
    shooting.add_argument("--fix", default=None, metavar="NAME[,NAME...]",
                          help="hold these quantities at their start values (parameter "
                          "names as in the table, e.g. pendulum_damping)")
    shooting.add_argument("--max-steps", type=int, default=None, metavar="N",
                          help="Levenberg-Marquardt steps per stage (default 100)")
    shooting.add_argument("--segment", default=None, metavar="SECONDS",
                          help="longest segment [s] (default auto: 0.25 s, shorter where the "
                          "model amplifies errors, as near upright; once more with 0.1 s "
                          "where that fit fails)")
    shooting.add_argument("--prior", default=None, metavar="preset|FIT.json",
                          help="a log-normal prior on the six parameters centred on this "
                          "model, which keeps what the data barely determine near it")
    shooting.add_argument("--prior-spread", type=float, default=0.5, metavar="S",
                          help="the prior's standard deviation in log units (default 0.5, "
                          "about a factor 1.6)")
    p.add_argument("--bootstrap", type=int, default=None, metavar="N",
                   help="energy fit of one file: an honest std (and the velocity filter's "
                   "bias) from N re-simulated, re-quantised replicates (sysid_jax."
                   "energy_bootstrap; 60 gives a stable std, ~1 s per replicate per 10 s of data)")
    p.set_defaults(func=run)


def _check_bootstrap(args: argparse.Namespace) -> None:
    if args.bootstrap is None:
        return
    if args.method != "energy" or len(args.files) != 1 or args.independent:
        raise CliError("--bootstrap works with the energy fit of one file (the shooting "
                       "fit reports its own std); drop it or fit one file.")
    if args.bootstrap < 2:
        raise CliError(f"--bootstrap needs at least 2 replicates, got {args.bootstrap}.")


def _bootstrap(fit, trajectories: list, args: argparse.Namespace, name: str) -> dict:
    """`--bootstrap N`: the energy bootstrap's std, bias and corrected estimate (JSON-ready)."""
    from .._judge.bootstrap import energy_bootstrap

    if not fit.velocity_kwargs:
        raise CliError(f"--bootstrap models velocities estimated from the angles, but {name} "
                       "has velocities; add --velocity auto to estimate them instead.")
    # The fit's own velocity choice, so that the replicates repeat this analysis.
    boot = energy_bootstrap(trajectories[0], n=args.bootstrap, rows=args.rows,
                            progress=getattr(args, "show_progress", False), **fit.velocity_kwargs)
    return {"replicates": args.bootstrap, "std": boot.std.tolist(), "bias": boot.bias.tolist(),
            "theta_bias_corrected": boot.theta.tolist()}


def _rows(fit, theta, boot: dict | None) -> tuple[list[list[str]], str]:
    """The table of one fit: each quantity with its std (and unit), and the std's label."""
    import numpy as np

    from .._model.model import PARAM_NAMES, PARAM_UNITS

    std = dict(zip(fit.names, np.asarray(fit.std, dtype=float).tolist(), strict=True))
    fmt = lambda s, scale=1.0: "-" if s is None else f"{scale * s:.1e}"  # noqa: E731
    if boot is not None:
        std.update(zip(PARAM_NAMES, boot["std"], strict=True))
        label = "std (bootstrap)"
    else:
        # The energy fit's least-squares formula ignores the correlation of cumulative rows
        # and the velocity filter's bias: --bootstrap measures both. The shooting fit's is
        # Newey-West where its residuals are not white (fit.std_kind).
        label = fit.std_label
    rows = [[n, f"{x:.6e}", fmt(std.get(n)), u]
            for n, x, u in zip(PARAM_NAMES, theta, PARAM_UNITS, strict=True)]
    if fit.method != "shooting":
        return rows, label
    delay, effects = fit.delay_and_effects()
    held = "input_delay" not in fit.estimated
    rows.append(["input_delay", f"{1e3 * delay:.6e}",
                 "fixed" if held else fmt(std.get("input_delay"), 1e3), "ms"])
    for name, values in effects.items():  # units depend on the effect (sysid_jax.effects.EFFECTS)
        for param, x in values.items():
            rows.append([f"{name}.{param}", f"{x:.6e}", fmt(std.get(param)), ""])
    return rows, label


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from .._model.model import PARAM_NAMES, PARAM_UNITS
    from .._report.fit_json import write_fit

    _check_bootstrap(args)
    effects_option(args)  # the flags are checked before any file is read
    shooting_options(args)
    trajectories = read_all(args)
    names = [str(p) for p in args.files]
    start = time.perf_counter()
    boot = None
    with warnings_held(not args.debug), fit_failures(args, trajectories):
        fit = run_fit(args.method, trajectories, args)
        theta = np.asarray(fit.params.to_vector())  # blocks until the fit is done
        bad = not_finite(fit)
        if bad:
            raise CliError(
                f"the {args.method} fit gave NaN or infinite values for {', '.join(bad)}: "
                "the files probably do not match the model's convention or units; check "
                "--pendulum-zero, --arm-sign, --pendulum-sign, --degrees and --counts-per-rev "
                "(and that the input column is the voltage).")
        if args.bootstrap is not None:
            boot = _bootstrap(fit, trajectories, args, names[0])
    wall = time.perf_counter() - start
    delay, effects = fit.delay_and_effects()
    details = fit.details()

    if theta.ndim == 1:
        # With --bootstrap the values printed are the bias-corrected ones (the JSON has both).
        shown = theta if boot is None else np.asarray(boot["theta_bias_corrected"])
        rows, label = _rows(fit, shown, boot)
        value = "value" if boot is None else "value (bias-corrected)"
        print(table(["parameter", value, label, "unit"], rows))
    else:
        heads = [Path(n).name for n in names]
        rows = [[n, *(f"{x:.6e}" for x in theta[:, i]), PARAM_UNITS[i]]
                for i, n in enumerate(PARAM_NAMES)]
        print(table(["parameter", *heads, "unit"], rows))
    summary = [f"{args.method} fit of {len(names)} file{'s' if len(names) > 1 else ''} "
               f"({'independent' if theta.ndim > 1 else 'joint'})"]
    for key, label, fmt in (("condition_number", "condition number", ".4g"),
                            ("residual_rms", "residual RMS", ".3e")):
        if key in details:
            summary.append(f"{label} " + ", ".join(
                format(x, fmt) for x in np.atleast_1d(np.asarray(details[key], dtype=float))))
    if getattr(fit, "velocity", "given") != "given":
        summary.append(f"velocities {fit.velocity}")
    if args.method == "shooting":
        summary.append(f"input delay {1e3 * delay:.3g} ms")
        summary.append("effects " + (", ".join(effects) or "none"))
        summary.append(f"objective {details['objective']}; start {details['start']}")
        held = details.get("held_out") or {}
        if held.get("result", {}).get("score") is not None:
            r, s0 = held["result"], held["start"]
            summary.append(
                f"held-out 0.2 s ahead ({held['windows']} windows): NRMSE arm "
                f"{r['arm']:.3g}, pendulum {r['pendulum']:.3g} (start {s0['arm']:.3g}, "
                f"{s0['pendulum']:.3g})")
    summary.append(f"wall time {wall:.2f} s")
    print("\n" + "; ".join(summary))
    if not fit.physical:
        print("UNPHYSICAL (kept by --allow-unphysical): " + "; ".join(
            plausibility_in_flags(p) for p in fit.plausibility if not p.physical))
    if args.json is not None:
        if "velocity" in details:  # the energy fit says where its velocities came from
            velocity = "from file" if details["velocity"] == "given" else details["velocity"]
            # (an object: {"method", "options", "reason"})
        else:
            velocity = "from file" if args.velocity is None and all(
                tr.qd is not None for tr in trajectories) else (
                "savgol" if args.velocity in (None, "auto") else args.velocity)
        extra = {"files": names, "wall_time_s": wall, "velocity": velocity,
                 "conventions": args.conventions}
        if boot is not None:
            extra["bootstrap"] = boot
        wrote(write_fit(args.json, fit, **extra))
    return 0
