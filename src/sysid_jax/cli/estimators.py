"""`sysid-jax fit`'s estimators: the flags they take, the dispatch by `--method` (the one
place a new estimator plugs in) and the ways a fit fails, each turned into one line."""

from __future__ import annotations

import argparse
import contextlib

from .common import CliError, load_model, one_line, out_of_memory, positive
from .flags import in_flags, plausibility_in_flags


def effects_option(args: argparse.Namespace) -> tuple[bool, tuple[str, ...]]:
    """`--estimate-delay` and `--effects` checked: (estimate the delay?, the effect names
    other than input_delay). Both need `--method shooting`."""
    given = [flag for flag, on in (("--estimate-delay", args.estimate_delay),
                                   ("--effects", args.effects is not None)) if on]
    if given and args.method != "shooting":
        raise CliError(f"{' and '.join(given)} need{'s' if len(given) == 1 else ''} "
                       f"--method shooting (the {args.method} fit has no delay or effects).")
    if args.effects is None:
        return args.estimate_delay, ()
    from .._model.names import EFFECT_NAMES

    names = list(dict.fromkeys(n.strip() for n in args.effects.split(",") if n.strip()))
    unknown = [n for n in names if n not in EFFECT_NAMES]
    if unknown or not names:
        what = f"unknown effect(s) {', '.join(unknown)}" if unknown else "no effect named"
        raise CliError(f"--effects: {what}; the effects are {', '.join(EFFECT_NAMES)} "
                       "(comma separated).")
    # input_delay is no effect of the model (its parameter is Model.delay): the flag says it.
    return (args.estimate_delay or "input_delay" in names,
            tuple(n for n in names if n != "input_delay"))


_SHOOTING_FLAGS = ("start", "fix", "max_steps", "segment", "prior")


def shooting_options(args: argparse.Namespace) -> dict:
    """The shooting fit's `start` and `fixed`, and fields of its `MultipleShooting`, from its
    flags (checked before any file is read); an error for a shooting flag given with another
    method."""
    given = [f"--{k.replace('_', '-')}" for k in _SHOOTING_FLAGS
             if getattr(args, k, None) is not None]
    if given and args.method != "shooting":
        raise CliError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} --method "
                       f"shooting (the {args.method} fit has no such setting).")
    out = {}
    if args.start is not None:
        out["start"] = model_spec("--start", args.start)
    if args.prior is not None:
        positive("--prior-spread", args.prior_spread)
        out["prior"] = model_spec("--prior", args.prior)
        out["prior_spread"] = args.prior_spread
    if args.fix is not None:
        names = [n.strip() for n in args.fix.split(",") if n.strip()]
        if not names:
            raise CliError("--fix: give the names of the quantities to hold, comma separated "
                           "(e.g. --fix pendulum_damping).")
        out["fixed"] = tuple(names)
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise CliError(f"--max-steps must be at least 1, got {args.max_steps}.")
        out["max_steps"] = args.max_steps
    if args.segment is not None:
        if args.segment != "auto":
            try:
                seconds = float(args.segment)
            except ValueError:
                raise CliError(f"--segment: expected a length in seconds or auto, got "
                               f"{args.segment!r}.") from None
            positive("--segment", seconds)
            out["segment"] = seconds
    return out


def model_spec(flag: str, spec: str):
    """A `Model` from `preset` (Quanser's QUBE-Servo 2) or a fit's JSON / inline JSON."""
    if spec == "preset":
        from .._model.model import Model, qube_servo2

        return Model(qube_servo2())
    try:
        return load_model(spec)
    except CliError as e:
        raise CliError(str(e).replace("--params", flag, 1)) from e


def _energy_velocity(trajectories: list, args: argparse.Namespace):
    """`velocity=` of the energy fit: the named estimator, or, for `--velocity auto` and for
    files without velocities when none is named, `choose_velocity`'s choice (seconds of work,
    so only when some velocities are to be estimated)."""
    if args.velocity not in (None, "auto"):
        return args.velocity
    if all(tr.qd is not None for tr in trajectories):
        return "savgol"  # unused: the files' own velocities are fitted
    from .._judge.velocity_choice import choose_velocity

    # Scored with the fit's own settings, as the fit it serves.
    return choose_velocity(trajectories, fit_options={"rows": args.rows},
                           progress=getattr(args, "show_progress", False))


def run_fit(method: str, trajectories: list, args: argparse.Namespace):
    """The fit `--method` names (a `sysid_jax` `Fit`: `EnergyFit` or `ShootingFit`)."""
    if method == "energy":
        from .._estimate.energy import fit_energy

        return fit_energy(trajectories, joint=not args.independent, rows=args.rows,
                          velocity=_energy_velocity(trajectories, args),
                          allow_unphysical=getattr(args, "allow_unphysical", False))
    if method == "shooting":
        from .._estimate.shooting import ConvergenceError, MultipleShooting, fit_shooting

        if args.independent:
            raise CliError("--independent is not supported with --method shooting; run one "
                           "fit per file instead.")
        options = shooting_options(args)
        start, fixed = options.pop("start", None), options.pop("fixed", ())
        try:
            # Its velocities only start the segment states: "auto" means the default.
            velocity = "savgol" if args.velocity in (None, "auto") else args.velocity
            estimate_delay, effects = effects_option(args)
            solver = MultipleShooting(
                velocity=velocity, estimate_delay=estimate_delay,
                allow_unphysical=getattr(args, "allow_unphysical", False), **options)
            # Progress on the terminal: one line per Levenberg-Marquardt step (iteration, cost,
            # trust-region step size), for the warm-up and for the main solve.
            return fit_shooting(trajectories, start=start, solver=solver, effects=effects,
                                fixed=fixed, progress=getattr(args, "show_progress", False))
        except ConvergenceError as e:
            raise CliError(not_converged(e, args)) from e
    raise CliError(f"unknown method {method!r}.")


def not_converged(error, args: argparse.Namespace) -> str:
    """The shooting fit's failure in one line, with what to try in this command's flags."""
    fit = getattr(error, "fit", None)
    why = " ".join(fit.message.split()) if fit is not None else one_line(error)
    given = lambda flag: getattr(args, flag, None) not in (None, "auto")  # noqa: E731
    hints = [h for h, flag in (("--start preset or --start FIT.json", "start"),
                               ("a shorter --segment (0.05)", "segment"),
                               ("--prior preset", "prior")) if not given(flag)]
    if given("start"):
        hints.insert(0, f"another --start than {args.start}")
    if given("segment"):
        hints.append(f"a shorter --segment than {args.segment}")
    hints.insert(2, f"more --max-steps than {args.max_steps or 100}")
    hints += [h for h, on in (("fewer --effects", args.effects),
                              ("no --estimate-delay", args.estimate_delay)) if on]
    if not args.effects:
        hints.append("the --effects `diagnose` finds")
    return (f"the shooting fit did not converge: {why.rstrip('.')}. Try "
            + ", ".join(hints) + "; check the files' convention (--pendulum-zero, --arm-sign, "
            "--pendulum-sign) and units (--degrees, --counts-per-rev).")


def not_finite(fit) -> list[str]:
    """Names of the fitted quantities that are NaN or infinite (any rig of a batch)."""
    import numpy as np

    from .._model.model import PARAM_NAMES

    theta = np.asarray(fit.params.to_vector(), dtype=float).reshape(-1, len(PARAM_NAMES))
    bad = [n for n, ok in zip(PARAM_NAMES, np.isfinite(theta).all(axis=0), strict=True)
           if not ok]
    delay, effects = fit.delay_and_effects()
    bad += [] if np.isfinite(delay) else ["input_delay"]
    bad += [f"{e}.{k}" for e, values in effects.items() for k, x in values.items()
            if not np.isfinite(x)]
    return bad


@contextlib.contextmanager
def fit_failures(args: argparse.Namespace, trajectories: list):
    """Turn the ways a fit fails into one-line `CliError`s that say what to try. (The
    shooting fit's `ConvergenceError` is turned in `run_fit`, which imports it.)"""
    from .._estimate.lstsq import IdentifiabilityError
    from .._estimate.result import UnphysicalFitError

    names = (", ".join(str(p) for p in args.files) if len(args.files) <= 3
             else f"{len(args.files)} files ({args.files[0]}, ...)")
    try:
        yield
    except IdentifiabilityError as e:
        raise CliError(f"fit of {names} failed: {in_flags(one_line(e))}") from e
    except UnphysicalFitError as e:
        report = e.plausibility
        raise CliError(
            f"refused: the {args.method} fit of {names} is not physical: "
            + plausibility_in_flags(report) + " Nothing was written; --allow-unphysical keeps "
            "such a result, labelled.") from e
    except Exception as e:
        if isinstance(e, CliError) or not out_of_memory(e):
            raise
        samples = sum(int(tr.t.shape[-1]) for tr in trajectories)
        cause = one_line(e)
        cause = cause if len(cause) <= 100 else cause[:97] + "..."
        other = "; or the energy fit (--method energy)" if args.method == "shooting" else ""
        raise CliError(
            f"the {args.method} fit ran out of memory on {len(trajectories)} file(s), "
            f"{samples} samples ({cause}): fit fewer files at once or shorter records "
            f"(e.g. one file per fit){other}.") from e
