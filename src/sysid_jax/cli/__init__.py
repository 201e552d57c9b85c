"""The command line: `sysid-jax demo | simulate | fit` (console script `sysid-jax`).

Only the standard library is imported at module level, so that `sysid-jax --help` does not
wait for JAX; every command imports what it needs when it runs. (Importing this module still
imports the package `sysid_jax/__init__.py`.)

To add a subcommand `X`, write `_add_X(subparsers)` (which creates the subparser and calls
`set_defaults(func=_cmd_X)`) and `_cmd_X(args) -> int`, and append `_add_X` to `COMMANDS`.
Commands raise `ValueError`/`OSError` with a message for the user; `main` prints it on one
line and returns 2 (`--debug` re-raises instead, with the traceback). Running out of memory is
reported the same way, and Ctrl-C is one line and status 130.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

PROG = "sysid-jax"
COUNTS_QUBE = 2048
VELOCITY_METHODS = ("savgol", "butter", "kalman", "diff")  # = sysid_jax._signals.METHODS
#: For the help text only (= sysid_jax._effects.EFFECTS, which `fit --effects` checks against).
EFFECT_NAMES = ("coulomb_arm", "coulomb_pendulum", "input_delay", "deadzone", "input_offset",
                "arm_spring", "pendulum_inertia")
DIVERGE_RAD = 0.1  # re-simulation "diverged" beyond this angle error (about 33 encoder counts)
CONVENTION_NOTE = (
    "theta is in the seed convention: q1 arm angle, q2 pendulum angle with q2 = 0 upright, both "
    "in rad; positive voltage accelerates q1 positively; the pendulum direction makes the "
    "coupling positive. Every parameter is divided by the motor gain k [N m/V], so the input "
    "power is v * dq1/dt."
)


class CliError(ValueError):
    """A user-facing error: printed as `sysid-jax: error: <message>`, exit status 2."""


#: The files this run of `main` has written so far (what an interrupt leaves behind).
_WRITTEN: list[str] = []


# ----------------------------------------------------------------------------------- helpers


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror.lower()}"
    return " ".join(str(exc).split()) or type(exc).__name__


def _out_of_memory(exc: BaseException) -> bool:
    """Python's `MemoryError`, or XLA's (a `JaxRuntimeError` saying RESOURCE_EXHAUSTED)."""
    return isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc)


@contextlib.contextmanager
def _warnings_held(hold: bool = True):
    """Hold the warnings raised in the block and show them when it ends well; drop them when
    it raises, so that a failure stays one line on stderr (`hold=False`: show them at once)."""
    if not hold:
        yield
        return
    with warnings.catch_warnings(record=True) as caught:
        yield
    for w in caught:
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _write_json_atomic(path: str | os.PathLike, obj) -> Path:
    """Write `obj` as JSON to `path` through a temporary file in the same folder + rename."""
    from .._data.files import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    _WRITTEN.append(str(path))
    return path


def _wrote(path) -> None:
    """Say that `path` was written (and remember it for the interrupt message)."""
    if str(path) not in _WRITTEN:
        _WRITTEN.append(str(path))
    print(f"wrote {path}")


def _table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths]), *map(line, rows)])


def _read_params_json(spec: str):
    """The JSON document of `--params SPEC`: the file SPEC, or SPEC itself as JSON."""
    if Path(spec).is_file():
        text = Path(spec).read_text()
    elif spec.lstrip()[:1] not in ("{", "[", ""):
        raise CliError(f"--params: {spec}: no such file (nor is it inline JSON).")
    else:
        text = spec
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CliError(f"--params: {spec!r} is neither a JSON file nor valid JSON ({e}).") from e


def _load_params(spec: str | None):
    """`--params`: a JSON file or inline JSON: {"theta": [6]}, [6 numbers] or {name: value}.

    A dict of names overrides those parameters of the QUBE-Servo 2 preset.
    """
    from .._model.model import qube_servo2

    if spec is None:
        return qube_servo2()
    obj = _read_params_json(spec)
    if isinstance(obj, dict) and "theta" in obj:
        obj = obj["theta"]
    return _params_of_json(obj)


def _load_model(spec: str):
    """`--params` of `validate` and `diagnose`: the whole `Model`.

    A fit's JSON ({"theta", "delay", "effects"}, what `fit --json` writes) goes through
    `sysid_jax._validate.model_from_json`; the shorter forms of `_load_params` (six numbers,
    {name: value}) give a model without delay or effects.
    """
    from .._model.model import Model

    obj = _read_params_json(spec)
    if isinstance(obj, dict) and "theta" in obj:
        from .._judge.validate import model_from_json

        try:
            return model_from_json(obj)
        except (ValueError, TypeError, KeyError) as e:
            raise CliError(f"--params {spec}: {_one_line(e)}") from e
    return Model(_params_of_json(obj))


def _params_of_json(obj):
    """`FurutaParams` from six numbers or {name: value} (over the QUBE-Servo 2 preset)."""
    from .._model.model import PARAM_NAMES, FurutaParams, qube_servo2

    base = qube_servo2()
    if isinstance(obj, dict):
        unknown = sorted(set(obj) - set(PARAM_NAMES))
        if unknown:
            raise CliError(f"--params: unknown parameter(s) {unknown}; known: {PARAM_NAMES}.")
        return FurutaParams(**{**base.as_dict(), **{k: float(x) for k, x in obj.items()}})
    if not (isinstance(obj, list) and len(obj) == 6 and all(isinstance(x, int | float)
                                                            for x in obj)):
        raise CliError(
            "--params: expected six numbers (theta of one rig, in the order "
            f"{', '.join(PARAM_NAMES)}), a {{\"theta\": [...]}} object or {{name: value}}."
        )
    return FurutaParams.from_vector(obj)


def _fit_record(fit, method: str, files: list[str], extra: dict | None = None) -> dict:
    """The JSON document that `fit` and `demo` write."""
    import numpy as np

    from .._model.model import PARAM_NAMES, PARAM_UNITS

    theta = np.asarray(fit.params.to_vector())
    delay, effects = _delay_and_effects(fit)
    return {
        "theta": theta.tolist(),
        "delay": delay,
        "effects": effects,
        "names": list(PARAM_NAMES),
        "units": list(PARAM_UNITS),
        "method": method,
        "files": files,
        "diagnostics": {**fit.diagnostics(), **(extra or {})},
        "convention_note": CONVENTION_NOTE,
    }


def _delay_and_effects(fit) -> tuple[float, dict[str, dict[str, float]]]:
    """The input delay [s] and `{effect: {parameter: value}}` of a fit (0 and {} for the
    energy fit, which has neither)."""
    model = getattr(fit, "model", None)
    if model is None:
        return float(getattr(fit, "delay", 0.0)), {}
    return float(model.delay), model.effect_values()


def _not_finite(fit) -> list[str]:
    """Names of the fitted quantities that are NaN or infinite (any rig of a batch)."""
    import numpy as np

    from .._model.model import PARAM_NAMES

    theta = np.asarray(fit.params.to_vector(), dtype=float).reshape(-1, len(PARAM_NAMES))
    bad = [n for n, ok in zip(PARAM_NAMES, np.isfinite(theta).all(axis=0), strict=True)
           if not ok]
    delay, effects = _delay_and_effects(fit)
    bad += [] if np.isfinite(delay) else ["input_delay"]
    bad += [f"{e}.{k}" for e, values in effects.items() for k, x in values.items()
            if not np.isfinite(x)]
    return bad


def _effects_option(args: argparse.Namespace) -> tuple[bool, tuple[str, ...]]:
    """`--estimate-delay` and `--effects` checked: (estimate the delay?, the effect names
    other than input_delay). Both need `--method shooting`."""
    given = [flag for flag, on in (("--estimate-delay", args.estimate_delay),
                                   ("--effects", args.effects is not None)) if on]
    if given and args.method != "shooting":
        raise CliError(f"{' and '.join(given)} need{'s' if len(given) == 1 else ''} "
                       f"--method shooting (the {args.method} fit has no delay or effects).")
    if args.effects is None:
        return args.estimate_delay, ()
    from .._model.effects import EFFECTS

    names = list(dict.fromkeys(n.strip() for n in args.effects.split(",") if n.strip()))
    unknown = [n for n in names if n not in EFFECTS]
    if unknown or not names:
        what = f"unknown effect(s) {', '.join(unknown)}" if unknown else "no effect named"
        raise CliError(f"--effects: {what}; the effects are {', '.join(EFFECTS)} "
                       "(comma separated).")
    # input_delay is no effect of the model (its parameter is Model.delay): the flag says it.
    return (args.estimate_delay or "input_delay" in names,
            tuple(n for n in names if n != "input_delay"))


def _run_fit(method: str, trajectories: list, args: argparse.Namespace):
    """Dispatch a fit by method name: the one place a new estimator plugs in.

    Returns an object with `.params` (`FurutaParams`, batched when `args.independent`),
    `.diagnostics() -> dict` (JSON-ready) and, where there is more than the six parameters,
    `.model` (a `Model`: delay and effects).
    """
    if method == "energy":
        from .._estimate.energy import fit_energy

        return fit_energy(trajectories, joint=not args.independent, rows=args.rows,
                          velocity=args.velocity or "auto")
    if method == "shooting":
        try:
            from .._estimate.shooting import ConvergenceError, fit_shooting
        except ImportError as e:
            if getattr(e, "name", None) not in ("sysid_jax._shooting", None):
                raise  # _shooting exists but one of its own imports failed: show that
            raise CliError("the shooting method is not available yet (sysid_jax._shooting); "
                           "use --method energy.") from e
        if args.independent:
            raise CliError("--independent is not supported with --method shooting; run one "
                           "fit per file instead.")
        try:
            # Progress on the terminal: one line per Levenberg-Marquardt step (iteration, cost,
            # trust-region step size), for the warm-up and for the main solve.
            # (Its velocities only start the segment states: "auto" means the default.)
            velocity = "savgol" if args.velocity in (None, "auto") else args.velocity
            estimate_delay, effects = _effects_option(args)
            return fit_shooting(trajectories, velocity=velocity, estimate_delay=estimate_delay,
                                effects=effects, progress=not getattr(args, "quiet", False))
        except ConvergenceError as e:
            hints = [h for h, on in (("fewer --effects", args.effects),
                                     ("no --estimate-delay", args.estimate_delay)) if on]
            hints.append("check the files' convention and units (--pendulum-zero, --arm-sign, "
                         "--pendulum-sign, --degrees, --counts-per-rev)")
            raise CliError(f"the shooting fit did not converge: {_one_line(e)}; try "
                           f"{'; '.join(hints)}.") from e
    raise CliError(f"unknown method {method!r}.")


# -------------------------------------------------------------------------------------- demo


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulate the reference rig, identify it, print and plot the result",
        description="Simulate a QUBE-Servo 2 for 10 s at 1 kHz under a saturated swinging "
        "input, quantise the angles to 2048 counts/rev, estimate velocities (Savitzky-Golay) "
        "and identify the six parameters with the energy method.",
    )
    p.add_argument("--out-dir", default="sysid_demo", type=Path,
                   help="folder for demo.png and demo_fit.json (default: ./sysid_demo)")
    p.add_argument("--seed", type=int, default=None,
                   help="zero the encoders at a random sub-count offset drawn with this seed "
                   "(default: zeroed at the hanging rest position, so the initial state is on "
                   "the quantisation grid)")
    p.add_argument("--no-plot", action="store_true", help="do not write demo.png")
    p.set_defaults(func=_cmd_demo)


def _fit_percent(y, y_hat):
    import numpy as np

    return 100.0 * (1.0 - np.linalg.norm(y - y_hat) / np.linalg.norm(y - np.mean(y)))


def _horizon(t, q, q_hat, tol: float = DIVERGE_RAD) -> float:
    """The time until `q_hat` first departs from `q` by more than `tol` [rad] (else the end)."""
    import numpy as np

    off = np.nonzero(np.max(np.abs(q - q_hat), axis=1) > tol)[0]
    return float(t[off[0]] if off.size else t[-1])


def _cmd_demo(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    from .._estimate.energy import fit_energy
    from .._model.model import PARAM_NAMES, qube_servo2
    from .._model.trajectory import Trajectory
    from .._signals.quantise import quantise
    from .._simulate.simulate import simulate
    from . import _excitation

    true = qube_servo2()
    t = np.arange(10_001) / 1000.0
    v = _excitation.swing(t)
    start = time.perf_counter()
    q_true = np.asarray(simulate(true, t, v, q0=(0.0, math.pi)).q)
    sim_s = time.perf_counter() - start

    step = 2 * math.pi / COUNTS_QUBE
    zero = (np.zeros(2) if args.seed is None
            else np.random.default_rng(args.seed).uniform(-0.5, 0.5, 2) * step)
    q_meas = quantise(q_true, step, offset=zero)
    measured = Trajectory(t, q_meas, v, hold="zoh")

    start = time.perf_counter()
    fit = fit_energy(measured, velocity="savgol")
    theta = np.asarray(jax.block_until_ready(fit.theta))
    fit_s = time.perf_counter() - start

    q_resim = np.asarray(simulate(fit.params, t, v, q0=q_meas[0], qd0=(0.0, 0.0)).q)
    theta_true = np.asarray(true.to_vector())
    rel = theta / theta_true - 1.0
    worst = int(np.argmax(np.abs(rel)))
    diag = fit.diagnostics()
    fit_pct = [_fit_percent(q_meas[:, j], q_resim[:, j]) for j in range(2)]
    horizon = _horizon(t, q_meas, q_resim)

    print("Reference rig: QUBE-Servo 2, 10 s at 1 kHz, saturated swing input (zero-order "
          "hold),\nangles quantised to 2048 counts/rev, velocities by Savitzky-Golay "
          "(20 ms, order 3),\nenergy method with cumulative rows.\n")
    print(_table(
        ["parameter", "true", "identified", "rel. error"],
        [[n, f"{a:.6e}", f"{b:.6e}", f"{r:+.2e}"]
         for n, a, b, r in zip(PARAM_NAMES, theta_true, theta, rel, strict=True)],
    ))
    print(f"\nworst relative error: {100 * abs(rel[worst]):.4f} % ({PARAM_NAMES[worst]})")
    print(f"condition number: {diag['condition_number']:.4g}   "
          f"residual RMS: {diag['residual_rms']:.3e}   rows: {diag['n_rows']}")
    print(f"wall time: simulate {sim_s:.2f} s, fit {fit_s:.2f} s (both include compilation)")
    print(f"re-simulation with the identified parameters: within {DIVERGE_RAD} rad of the "
          f"measured angles for {horizon:.2f} s;\nfree-run fit over 10 s {fit_pct[0]:.1f} % "
          f"(arm), {fit_pct[1]:.1f} % (pendulum). Near upright the swing is chaotic, so a free "
          "run\neventually departs whatever the parameter error; the horizon is the better "
          "measure.")

    out = Path(args.out_dir)
    extra = {"wall_time_s": fit_s, "velocity": "savgol",
             "true_theta": theta_true.tolist(), "relative_error": rel.tolist(),
             "resimulation_fit_percent": fit_pct, "resimulation_horizon_s": horizon,
             "data": "simulated QUBE-Servo 2, 10 s at 1 kHz, swing input, 2048 counts/rev",
             "encoder_zero_offset_rad": zero.tolist()}
    written = [_write_json_atomic(out / "demo_fit.json",
                                  _fit_record(fit, "energy", [], extra))]
    if not args.no_plot:
        from .._report.demo_figure import demo_figure

        written.append(demo_figure(out / "demo.png", t, q_meas, q_resim, PARAM_NAMES, rel,
                                   fit_pct, horizon, DIVERGE_RAD))
    for path in written:
        _wrote(path)
    return 0


# ---------------------------------------------------------------------------------- simulate


def _add_simulate(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate the rig and write a trajectory file",
        description="Simulate the rig (pendulum starting hanging at rest, zero-order-hold "
        "input) and write the trajectory with sysid_jax's file writer.",
    )
    p.add_argument("--out", required=True, type=Path, help="file to write")
    p.add_argument("--seconds", type=float, default=10.0, help="duration [s] (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--excitation", choices=("swing", "multisine", "chirp", "step"),
                   default="swing", help="input signal (default swing)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="input amplitude [V] (default: the excitation's own)")
    p.add_argument("--counts-per-rev", type=int, default=None, metavar="N",
                   help="quantise the angles like an N counts/rev encoder (default: exact)")
    p.add_argument("--no-velocities", action="store_true",
                   help="write angles only (default: also the exact simulated velocities)")
    p.add_argument("--pendulum-zero", choices=("up", "down"), default="up",
                   help="angle convention of the file: pendulum angle 0 upright or hanging "
                   "(default up)")
    p.add_argument("--params", default=None, metavar="JSON",
                   help="parameters: a JSON file (e.g. from `fit --json`) or inline JSON "
                   "(six numbers, or {name: value} overriding the QUBE-Servo 2 preset)")
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from .._data.files import write_trajectory
    from .._model.trajectory import Convention, Trajectory
    from .._signals.quantise import quantise
    from .._simulate.simulate import simulate
    from . import _excitation

    if not (args.seconds > 0 and args.rate > 0):
        raise CliError(f"--seconds and --rate must be positive, got {args.seconds} and "
                       f"{args.rate}.")
    n = int(round(args.seconds * args.rate))
    if n < 2:
        raise CliError(f"--seconds {args.seconds} at --rate {args.rate} Hz gives {n + 1} "
                       "samples; need at least 3.")
    if args.counts_per_rev is not None and args.counts_per_rev <= 0:
        raise CliError(f"--counts-per-rev must be positive, got {args.counts_per_rev}.")
    params = _load_params(args.params)
    t = np.arange(n + 1) / args.rate
    opts = {} if args.amplitude is None else {"amplitude": args.amplitude}
    v = _excitation.make(args.excitation, t, **opts)
    conv = Convention(pendulum_zero=args.pendulum_zero)
    traj = simulate(params, t, v, q0=(0.0, math.pi), convention=conv)
    q, qd = np.asarray(traj.q), None if args.no_velocities else np.asarray(traj.qd)
    if args.counts_per_rev is not None:
        # the encoder counts in the file's own convention
        q = quantise(q, counts_per_rev=args.counts_per_rev)
    traj = Trajectory(traj.t, q, traj.v, qd, hold="zoh", convention=conv)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_trajectory(args.out, traj)
    _WRITTEN.append(str(args.out))
    what = "angles" + ("" if args.no_velocities else " and exact velocities")
    quant = ("" if args.counts_per_rev is None
             else f", quantised to {args.counts_per_rev} counts/rev")
    print(f"wrote {args.out}: {n + 1} samples over {t[-1]:.6g} s at {args.rate:g} Hz, "
          f"{args.excitation} input, {what}{quant}, pendulum zero {args.pendulum_zero}")
    return 0


# --------------------------------------------------------------------------------------- fit


def _columns(text: str) -> dict[str, str]:
    out = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise argparse.ArgumentTypeError(
                f"expected ROLE=COLUMN pairs separated by commas (e.g. "
                f"q1=theta_arm,q2=theta_pend,v=u_effort), got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _add_fit(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="identify the parameters from trajectory files",
        description="Identify the six parameters from one or more experiments of one rig "
        "(one joint fit by default). Velocities in the files are used unless --velocity is "
        "given; files without velocities get Savitzky-Golay estimates.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="trajectory files")
    p.add_argument("--method", choices=("energy", "shooting"), default="energy",
                   help="estimator (default energy)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="write the result as JSON (only if the fit succeeds)")
    p.add_argument("--pendulum-zero", choices=("up", "down"), default=None,
                   help="pendulum angle 0 upright or hanging in the files (default: the "
                   "reader's)")
    p.add_argument("--arm-sign", type=int, choices=(1, -1), default=None,
                   help="+1 or -1: sign of the arm angle relative to positive voltage "
                   "(default: the file's, else +1)")
    p.add_argument("--pendulum-sign", type=int, choices=(1, -1), default=None,
                   help="+1 or -1: direction of the pendulum angle (default: the file's, else "
                   "+1)")
    p.add_argument("--hold", choices=("zoh", "continuous"), default=None,
                   help="how the input was held between samples (default: the file's, else zoh)")
    p.add_argument("--columns", type=_columns, default=None, metavar="ROLE=COL,...",
                   help="column names, e.g. q1=theta_arm,q2=theta_pend,v=u_effort")
    p.add_argument("--degrees", action="store_true", help="angles in the files are degrees")
    p.add_argument("--counts-per-rev", type=int, default=None, metavar="N",
                   help="angles in the files are encoder counts, N per revolution")
    p.add_argument("--rows", choices=("cumulative", "windowed"), default="cumulative",
                   help="energy-balance rows from t0 or over sliding windows (default "
                   "cumulative)")
    p.add_argument("--velocity", choices=("auto", *VELOCITY_METHODS), default=None,
                   help="estimate velocities with this method, ignoring any in the files; "
                   "files without velocities get 'auto' (energy: chosen by held-out "
                   "prediction, see the printed choice; shooting: savgol)")
    p.add_argument("--independent", action="store_true",
                   help="fit each file on its own instead of one joint fit")
    p.add_argument("--estimate-delay", action="store_true",
                   help="shooting: estimate the input delay too")
    p.add_argument("--effects", default=None, metavar="NAME[,NAME...]",
                   help="shooting: extend the model with these effects and fit their "
                   f"parameters too ({', '.join(EFFECT_NAMES)}; input_delay is "
                   "--estimate-delay); `sysid-jax diagnose` tells which the data need")
    p.add_argument("--bootstrap", type=int, default=None, metavar="N",
                   help="energy fit of one file: an honest std (and the velocity filter's "
                   "bias) from N re-simulated, re-quantised replicates (sysid_jax."
                   "energy_bootstrap; 60 gives a stable std, ~1 s per replicate per 10 s of data)")
    p.set_defaults(func=_cmd_fit)


def _read_all(args: argparse.Namespace) -> list:
    from .._data.files import read_trajectory

    out = []
    for path in args.files:
        try:
            out.append(read_trajectory(
                path, columns=args.columns, degrees=args.degrees,
                counts_per_rev=args.counts_per_rev, pendulum_zero=args.pendulum_zero,
                arm_sign=args.arm_sign, pendulum_sign=args.pendulum_sign, hold=args.hold,
                use_velocities=args.velocity is None,
            ))
        except (ValueError, OSError, KeyError) as e:
            msg = _one_line(e)
            raise CliError(msg if str(path) in msg else f"{path}: {msg}") from e
    return out


@contextlib.contextmanager
def _fit_failures(args: argparse.Namespace, trajectories: list):
    """Turn the ways a fit fails into one-line `CliError`s that say what to try. (The
    shooting fit's `ConvergenceError` is turned in `_run_fit`, which imports it.)"""
    from .._estimate.lstsq import IdentifiabilityError

    try:
        yield
    except IdentifiabilityError as e:
        names = ", ".join(str(p) for p in args.files)
        raise CliError(f"fit of {names} failed: {_one_line(e)}") from e
    except Exception as e:
        if isinstance(e, CliError) or not _out_of_memory(e):
            raise
        samples = sum(int(tr.t.shape[-1]) for tr in trajectories)
        cause = _one_line(e)
        cause = cause if len(cause) <= 100 else cause[:97] + "..."
        other = "; or the energy fit (--method energy)" if args.method == "shooting" else ""
        raise CliError(
            f"the {args.method} fit ran out of memory on {len(trajectories)} file(s), "
            f"{samples} samples ({cause}): fit fewer files at once or shorter records "
            f"(e.g. one file per fit){other}.") from e


def _extra_rows(delay: float, effects: dict, diag: dict) -> list[list[str]]:
    """Table rows for the input delay [ms] and the effect parameters of a shooting fit (their
    units depend on the effect: see `sysid_jax._effects`)."""
    std = diag.get("std") if isinstance(diag.get("std"), dict) else {}
    fmt = lambda s, scale=1.0: "-" if s is None else f"{scale * s:.1e}"  # noqa: E731
    held = "estimated" in diag and "input_delay" not in diag["estimated"]
    rows = [["input_delay", f"{1e3 * delay:.6e}",
             "fixed" if held else fmt(std.get("input_delay"), 1e3), "ms"]]
    for name, values in effects.items():
        for param, x in values.items():
            rows.append([f"{name}.{param}", f"{x:.6e}",
                         fmt(std.get(f"{name}.{param}", std.get(param))), ""])
    return rows


def _cmd_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from .._model.model import PARAM_NAMES, PARAM_UNITS

    if args.bootstrap is not None:
        if args.method != "energy" or len(args.files) != 1 or args.independent:
            raise CliError("--bootstrap works with the energy fit of one file (the shooting "
                           "fit reports its own std); drop it or fit one file.")
        if args.bootstrap < 2:
            raise CliError(f"--bootstrap needs at least 2 replicates, got {args.bootstrap}.")
    _effects_option(args)  # the flags are checked before any file is read
    trajectories = _read_all(args)
    names = [str(p) for p in args.files]
    start = time.perf_counter()
    with _warnings_held(not args.debug), _fit_failures(args, trajectories):
        fit = _run_fit(args.method, trajectories, args)
        theta = np.asarray(fit.params.to_vector())  # blocks until the fit is done
        bad = _not_finite(fit)
        if bad:
            raise CliError(
                f"the {args.method} fit gave NaN or infinite values for {', '.join(bad)}: "
                "the files probably do not match the model's convention or units; check "
                "--pendulum-zero, --arm-sign, --pendulum-sign, --degrees and --counts-per-rev "
                "(and that the input column is the voltage).")
        diag = fit.diagnostics()
        if args.bootstrap is not None:
            from .._judge.bootstrap import energy_bootstrap

            if not fit.velocity_kwargs:
                raise CliError(f"--bootstrap models velocities estimated from the angles, but "
                               f"{names[0]} has velocities; add --velocity auto to estimate "
                               "them instead.")
            print(f"bootstrap: {args.bootstrap} replicates ...", file=sys.stderr, flush=True)
            # The fit's own velocity choice, so that the replicates repeat this analysis.
            boot = energy_bootstrap(trajectories[0], n=args.bootstrap, rows=args.rows,
                                    **fit.velocity_kwargs)
            diag["bootstrap"] = {"replicates": args.bootstrap, "std": boot.std.tolist(),
                                 "bias": boot.bias.tolist(),
                                 "theta_bias_corrected": boot.theta.tolist()}
    wall = time.perf_counter() - start
    delay, effects = _delay_and_effects(fit)

    if theta.ndim == 1:
        if "bootstrap" in diag:
            std, label = diag["bootstrap"]["std"], "std (bootstrap)"
        elif "std_ols" in diag:
            # The least-squares formula ignores the correlation of cumulative rows and the
            # velocity filter's bias: --bootstrap measures both.
            std, label = diag["std_ols"], "std (OLS)"
        else:
            std, label = diag.get("std"), "std"
        if isinstance(std, dict):
            std = [std.get(n) for n in PARAM_NAMES]
        std = std or [None] * 6
        rows = [[n, f"{x:.6e}", "-" if s is None else f"{s:.1e}", u]
                for n, x, s, u in zip(PARAM_NAMES, theta, std, PARAM_UNITS, strict=True)]
        if args.method == "shooting":
            rows += _extra_rows(delay, effects, diag)
        print(_table(["parameter", "value", label, "unit"], rows))
    else:
        heads = [Path(n).name for n in names]
        rows = [[n, *(f"{x:.6e}" for x in theta[:, i]), PARAM_UNITS[i]]
                for i, n in enumerate(PARAM_NAMES)]
        print(_table(["parameter", *heads, "unit"], rows))
    summary = [f"{args.method} fit of {len(names)} file(s) "
               f"({'independent' if theta.ndim > 1 else 'joint'})"]
    for key, label, fmt in (("condition_number", "condition number", ".4g"),
                            ("residual_rms", "residual RMS", ".3e")):
        if key in diag:
            summary.append(f"{label} " + ", ".join(
                format(x, fmt) for x in np.atleast_1d(np.asarray(diag[key], dtype=float))))
    if diag.get("velocity", "given") != "given":
        summary.append(f"velocities {diag['velocity']}")
    if args.method == "shooting":
        summary.append(f"input delay {1e3 * delay:.3g} ms")
        summary.append("effects " + (", ".join(effects) or "none"))
    summary.append(f"wall time {wall:.2f} s")
    print("\n" + "; ".join(summary))
    if args.json is not None:
        extra = {"wall_time_s": wall}
        if "bootstrap" in diag:
            extra["bootstrap"] = diag["bootstrap"]
        if diag.get("velocity") == "given":
            extra["velocity"] = "from file"
        elif "velocity" not in diag:
            extra["velocity"] = "from file" if args.velocity is None and all(
                tr.qd is not None for tr in trajectories) else (args.velocity or "savgol")
        record = _fit_record(fit, args.method, names, extra)
        _wrote(_write_json_atomic(args.json, record))
    return 0


# ---------------------------------------------------------------------------- ports / record


def _add_ports(subparsers) -> None:
    p = subparsers.add_parser("ports", help="list serial ports",
                              description="List the serial ports pyserial sees.")
    p.set_defaults(func=_cmd_ports)


def _cmd_ports(args: argparse.Namespace) -> int:
    from .._rig.record import list_ports

    ports = list_ports()
    for device, description in ports:
        print(f"{device}\t{description}")
    if not ports:
        print("no serial ports found", file=sys.stderr)
    return 0


def _add_record(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="run an excitation on a rig over a serial port and record it",
        description="Drive the motor with an excitation (host-side voltage limit) and write "
        "every frame received to a CSV file as it arrives; the motor is commanded to 0 V on "
        "every exit. Protocol: docs/protocol.md.")
    p.add_argument("--port", help="serial port (see `sysid-jax ports`)")
    p.add_argument("--seconds", type=float, required=True, help="duration [s, device clock]")
    p.add_argument("--excitation", default="swing",
                   choices=("swing", "multisine", "chirp", "step"), help="input signal")
    p.add_argument("--out", required=True, help="CSV file to write")
    p.add_argument("--limit", type=float, default=5.0, help="host-side voltage limit [V]")
    p.add_argument("--simulated", action="store_true",
                   help="record from the simulated rig on a pseudo-terminal (no hardware)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="with --simulated: simulated seconds per wall second")
    p.add_argument("--fault", action="append", default=[], metavar="KIND=VALUE",
                   help="with --simulated: corrupt=FRACTION, drop=START:SECONDS, "
                   "disconnect=TIME (repeatable)")
    p.set_defaults(func=_cmd_record)


def _cmd_record(args: argparse.Namespace) -> int:
    from .._rig.record import RecordError, record

    faults = {}
    for f in args.fault:
        kind, _, value = f.partition("=")
        try:
            if kind == "corrupt":
                faults["corrupt"] = float(value)
            elif kind == "drop":
                a, _, b = value.partition(":")
                faults["drop"] = (float(a), float(b))
            elif kind == "disconnect":
                faults["disconnect"] = float(value)
            else:
                raise ValueError
        except ValueError:
            raise CliError(f"`--fault {f}` not understood: use corrupt=0.01, drop=3:0.1 or "
                           "disconnect=7.") from None
    if faults and not args.simulated:
        raise CliError("`--fault` needs `--simulated`.")
    if (args.port is None) == (not args.simulated):
        raise CliError("give `--port PORT` or `--simulated` (exactly one).")

    def progress(rep):
        print(f"\r{rep.seconds:7.2f} / {args.seconds:g} s  {rep.frames} samples  "
              f"{rep.dropped} dropped  {rep.corrupted} corrupted", end="", file=sys.stderr,
              flush=True)

    device = None
    if args.simulated:
        from .._rig.simdevice import SimDevice

        device = SimDevice(speed=args.speed, **faults).start()
    port = device.port if device is not None else args.port
    try:
        rep = record(port, args.seconds, args.out, excitation=args.excitation,
                     limit=args.limit, progress=progress)
        print(f"\n{rep.summary()}")
        return 0
    except RecordError as e:
        print(f"\n{PROG}: error: {_one_line(e)}; the samples received so far are in "
              f"{args.out}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\ninterrupted: motor commanded to 0 V; the samples received so far are in "
              f"{args.out}", file=sys.stderr)
        return 130
    finally:
        if device is not None:
            device.close()


# ---------------------------------------------------------------------------------- validate


def _add_reading_options(p, velocity: bool) -> None:
    """The file-reading flags of `fit`, for the commands that read trajectories after it."""
    for flag, kw in (("--pendulum-zero", {"choices": ("up", "down")}),
                     ("--arm-sign", {"type": int, "choices": (1, -1)}),
                     ("--pendulum-sign", {"type": int, "choices": (1, -1)}),
                     ("--hold", {"choices": ("zoh", "continuous")}),
                     ("--columns", {"type": _columns, "metavar": "ROLE=COL,..."}),
                     ("--counts-per-rev", {"type": int, "metavar": "N"})):
        p.add_argument(flag, default=None, help="as for `fit`", **kw)
    p.add_argument("--degrees", action="store_true", help="as for `fit`")
    if velocity:
        p.add_argument("--velocity", default=None, choices=VELOCITY_METHODS,
                       help="as for `fit`")
    else:  # angles only: the file's velocities are never read
        p.add_argument("--velocity", default=None, help=argparse.SUPPRESS)


def _add_validate(subparsers) -> None:
    p = subparsers.add_parser(
        "validate",
        help="compare an identified model with a measurement (fit %%, residual tests, figure)",
        description="Simulate the model given by --params on the measurement DATA: fit %% as "
        "MATLAB's compare defines it for the free run and the k-step-ahead prediction "
        "(--horizon, default 0.2 s), and the residual tests of MATLAB's resid (autocorrelation "
        "and input cross-correlation, lags +-25, 99 %% band).",
    )
    p.add_argument("data", type=Path, metavar="DATA", help="trajectory file (not fitted on)")
    p.add_argument("--params", required=True, metavar="FIT.json",
                   help="the JSON that `fit --json` wrote (theta, delay and effects: the whole "
                   "model), or inline JSON as for `simulate --params`")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                   help="write the validation figure")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="write the validation summary as JSON")
    p.add_argument("--horizon", type=float, default=0.2, help="prediction horizon [s]")
    p.add_argument("--residuals", choices=("prediction", "simulation"), default="prediction",
                   help="residuals the tests use (default: the k-step prediction errors)")
    _add_reading_options(p, velocity=True)
    p.set_defaults(func=_cmd_validate)


def _cmd_validate(args: argparse.Namespace) -> int:
    from .._judge.validate import validate

    model = _load_model(args.params)
    delay = float(model.delay)
    if not args.horizon > 0:
        raise CliError(f"--horizon must be positive, got {args.horizon}.")
    args.files = [args.data]
    (traj,) = _read_all(args)
    if args.velocity is not None:
        traj = traj.with_velocities(None)
    val = validate(model, traj, horizon=args.horizon, residuals=args.residuals,
                   velocity=args.velocity or "savgol")
    summary = val.summary()
    rows = [[joint, f"{summary['fit_simulation_percent'][joint]:.1f}",
             f"{summary['fit_prediction_percent'][joint]:.1f}",
             f"{summary['max_abs_autocorrelation'][joint]:.3f}",
             f"{summary['max_abs_crosscorrelation'][joint]:.3f}",
             "yes" if summary["white"][joint] else "no",
             "yes" if summary["independent_of_input"][joint] else "no"]
            for joint in ("arm", "pendulum")]
    print(_table(["joint", "free-run fit %", f"{val.horizon:.3g} s-ahead fit %", "max |autocorr|",
                  "max |xcorr u|", "white", "independent"], rows))
    print(f"\n{summary['n_samples']} samples; residual tests on the {args.residuals} errors, "
          f"lags +-25, {100 * val.confidence:g} % band +-{val.band:.3g}; model: input delay "
          f"{1e3 * delay:.3g} ms, effects {', '.join(model.effect_values()) or 'none'}")
    if args.plot is not None:
        from .._report.validation_figure import validation_figure

        _wrote(validation_figure(val, args.plot, title=str(args.data)))
    if args.json is not None:
        record = {**summary, "data": str(args.data), "params_file": str(args.params),
                  "delay_s": delay, "effects": model.effect_values()}
        _wrote(_write_json_atomic(args.json, record))
    return 0


def _add_diagnose(subparsers) -> None:
    p = subparsers.add_parser(
        "diagnose",
        help="find which unmodelled effect separates the model from the data",
        description="Fit the nominal model on part of the data, then try each candidate effect "
        "(Coulomb friction, input delay, deadzone, input offset, arm spring, pendulum inertia) "
        "and keep those that shrink the held-out k-step prediction error beyond chance. "
        "Several files = several experiments of one rig (every third is held out); one file "
        "is split in time.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILE", help="trajectory files")
    p.add_argument("--json", type=Path, required=True, metavar="OUT", help="the report")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png", help="the figure")
    p.add_argument("--candidates", default=None, metavar="NAME,...",
                   help="effects to try (default: all built-in ones)")
    p.add_argument("--horizon", type=float, default=0.2, help="prediction horizon [s]")
    p.add_argument("--holdout", type=float, default=1 / 3,
                   help="fraction held out in time for a single experiment")
    p.add_argument("--params", default=None, metavar="FIT.json",
                   help="start the fits from this model (the JSON of `fit --json`, or inline "
                   "JSON as for `simulate --params`; default: the energy fit of the data)")
    _add_reading_options(p, velocity=False)
    p.set_defaults(func=_cmd_diagnose)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from .._judge.diagnose import diagnose

    if not args.horizon > 0:
        raise CliError(f"--horizon must be positive, got {args.horizon}.")
    start = {} if args.params is None else {"start": _load_model(args.params)}
    trajs = _read_all(args)
    cands = None if args.candidates is None else [c.strip() for c in args.candidates.split(",")]
    diag = diagnose(trajs, candidates=cands, horizon=args.horizon, holdout=args.holdout,
                    progress=lambda line: print(line, flush=True), **start)
    rows = [[e["name"], f"{e['gap_before']['arm']:.2e} / {e['gap_before']['pendulum']:.2e}",
             f"{e['gap_after']['arm']:.2e} / {e['gap_after']['pendulum']:.2e}",
             f"{100 * e['reduction']:.0f} %", f"{e['evidence']['z']:.1f}",
             "selected" if e["selected"] else ("passes" if e["evidence"]["passes"] else "")]
            for e in diag.effects]
    print()
    print(_table(["effect", "gap before (arm / pend.)", "gap after", "reduction", "z", ""], rows))
    print(f"\nverdict: {diag.verdict or 'none'}\n{diag.conclusion}")
    if diag.where["strongest_regions"]:
        print("where (nominal model):")
        for line in diag.where["strongest_regions"][:4]:
            print(f"  - {line}")
    print(f"({diag.seconds:.0f} s)")
    record = {**diag.to_json(), "files": [str(f) for f in args.files]}
    if args.plot is not None:
        from .._report.diagnosis_figure import diagnosis_figure

        _wrote(diagnosis_figure(diag, args.plot, title=", ".join(map(str, args.files))))
    _wrote(_write_json_atomic(args.json, record))
    return 0


# -------------------------------------------------------------------------------------- main

#: One entry per subcommand, in the order `--help` lists them.
COMMANDS = [_add_demo, _add_simulate, _add_fit, _add_ports, _add_record, _add_validate,
            _add_diagnose]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sysid_jax")
    except PackageNotFoundError:  # running from a source tree
        return "0.0.0"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Identify the physics of a motor-driven Furuta pendulum from data.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback on errors")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(subparsers)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run the command line with `argv` (default `sys.argv[1:]`); returns the exit status."""
    args = build_parser().parse_args(argv)
    _WRITTEN.clear()
    try:
        with warnings.catch_warnings():
            if not args.debug:
                warnings.showwarning = _show_warning
            _enable_x64()
            return int(args.func(args) or 0)
    except (ValueError, OSError) as e:
        if args.debug:
            raise
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # out of memory outside a fit (`fit` says more, see _fit_failures)
        if args.debug or not _out_of_memory(e):
            raise
        print(f"{PROG}: error: out of memory ({type(e).__name__}): give fewer or shorter "
              "files", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        # Outputs are written at the end (JSON and trajectories atomically), so an interrupt
        # during the work leaves none.
        left = f"wrote only {', '.join(_WRITTEN)}" if _WRITTEN else "nothing written"
        print(f"{PROG}: interrupted; {left}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
