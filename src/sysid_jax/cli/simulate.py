"""`sysid-jax simulate`: simulate the rig and write a trajectory file."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from .common import CliError, load_params, replacing, written


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="simulate the rig and write a trajectory file",
        description="Simulate the rig (pendulum starting hanging at rest, zero-order-hold "
        "input) and write the trajectory with sysid_jax's file writer.",
    )
    p.add_argument("-o", "--out", type=Path, default=Path("simulated.csv"),
                   help="file to write (default simulated.csv)")
    p.add_argument("--seconds", type=float, default=10.0, help="duration [s] (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (default 1000)")
    p.add_argument("--excitation", choices=("swing", "multisine", "chirp", "step", "prbs"),
                   default=None, help="input signal (default swing)")
    p.add_argument("--excitation-file", type=Path, default=None, metavar="CSV",
                   help="play this input instead (columns t,v, e.g. from `sysid-jax design`): "
                   "its samples and times, held; --seconds and --rate are then the file's")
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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from .._data import excitation
    from .._data.files import write_trajectory
    from .._model.trajectory import Convention, Trajectory
    from .._simulate.simulate import simulate

    if args.excitation_file is not None:
        if args.excitation is not None or args.amplitude is not None:
            raise CliError("give --excitation-file or --excitation/--amplitude, not both.")
        from .._data.excitation import read_excitation

        try:
            t_file, v_file = read_excitation(args.excitation_file)
        except ValueError as e:
            raise CliError(str(e)) from None
        args.seconds = float(t_file[-1] - t_file[0])
        args.rate = (t_file.size - 1) / args.seconds
    args.excitation = args.excitation or "swing"
    if not (args.seconds > 0 and args.rate > 0):
        raise CliError(f"--seconds and --rate must be positive, got {args.seconds} and "
                       f"{args.rate}.")
    n = int(round(args.seconds * args.rate))
    if n < 2:
        raise CliError(f"--seconds {args.seconds} at --rate {args.rate} Hz gives {n + 1} "
                       "samples; need at least 3.")
    if args.counts_per_rev is not None and args.counts_per_rev <= 0:
        raise CliError(f"--counts-per-rev must be positive, got {args.counts_per_rev}.")
    params = load_params(args.params)
    if args.excitation_file is not None:
        t, v = t_file, v_file
        n = t.size - 1
    else:
        t = np.arange(n + 1) / args.rate
        opts = {} if args.amplitude is None else {"amplitude": args.amplitude}
        v = excitation.make(args.excitation, t, **opts)
    conv = Convention(pendulum_zero=args.pendulum_zero)
    traj = simulate(params, t, v, q0=(0.0, math.pi), convention=conv,
                    progress=getattr(args, "show_progress", False))
    q, qd = np.asarray(traj.q), None if args.no_velocities else np.asarray(traj.qd)
    if args.counts_per_rev is not None:
        from .._signals.quantise import quantise

        q = quantise(q, counts_per_rev=args.counts_per_rev)  # in the file's own convention
    traj = Trajectory(traj.t, q, traj.v, qd, hold="zoh", convention=conv)
    written(write_trajectory(args.out, traj))
    what = "angles" + ("" if args.no_velocities else " and exact velocities")
    source = (args.excitation if args.excitation_file is None
              else f"the input of {args.excitation_file}")
    quant = ("" if args.counts_per_rev is None
             else f", quantised to {args.counts_per_rev} counts/rev")
    print(f"wrote {args.out}{replacing(args.out)}: {n + 1} samples over {t[-1]:.6g} s at "
          f"{args.rate:g} Hz, "
          f"{source} input, {what}{quant}, pendulum zero {args.pendulum_zero}")
    return 0
