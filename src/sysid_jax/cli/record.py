"""`sysid-jax record`: drive a rig over a serial port and record what it sends.

Exit codes: 0 done; 1 the rig or the link failed (no INFO reply, the port, a stall longer than
`--stall-timeout`, a device restart, a tripped watchdog), every sample received kept; 2 a usage
error; 130 interrupted (Ctrl-C), samples kept. Every path ends with the final report."""

from __future__ import annotations

import argparse
import sys
import time

from .common import PROG, CliError, one_line


def add(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="run an excitation on a rig over a serial port and record it",
        epilog="exit status: 0 done; 1 the rig or the link failed (every sample received is "
        "kept); 2 a usage error; 130 interrupted (Ctrl-C), samples kept. The same with "
        "--debug.",
        description="Drive the motor with an excitation (host-side voltage limit) and write "
        "every frame received to a CSV file as it arrives; the motor is commanded to 0 V on "
        "every exit. Protocol: docs/protocol.md.")
    p.add_argument("--port", help="serial port (see `sysid-jax ports`)")
    p.add_argument("--seconds", type=float, default=None,
                   help="duration [s, device clock] (default: the excitation file's)")
    p.add_argument("--excitation", default=None,
                   choices=("swing", "multisine", "chirp", "step", "prbs"),
                   help="input signal (default swing)")
    p.add_argument("--excitation-file", default=None, metavar="CSV",
                   help="play this input instead (columns t,v, e.g. from `sysid-jax design`), "
                   "held at its sample times; 0 V after its end")
    p.add_argument("-o", "--out", default=time.strftime("recording-%Y%m%d-%H%M%S.csv"),
                   help="CSV file to write, never over an existing one (default "
                   "recording-DATE-TIME.csv)")
    p.add_argument("--limit", type=float, default=5.0, help="host-side voltage limit [V]")
    p.add_argument("--stall-timeout", type=float, default=5.0, metavar="SECONDS",
                   help="give up after this many seconds without a valid frame (default 5)")
    p.add_argument("--simulated", action="store_true",
                   help="record from the simulated rig on a pseudo-terminal (no hardware)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="with --simulated: simulated seconds per wall second")
    p.add_argument("--fault", action="append", default=[], metavar="KIND=VALUE",
                   help="with --simulated: corrupt=FRACTION, drop=START:SECONDS, "
                   "disconnect=TIME (repeatable)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
    excitation = args.excitation or "swing"
    if args.excitation_file is not None:
        if args.excitation is not None:
            raise CliError("give --excitation-file or --excitation, not both.")
        from .._data.excitation import held, read_excitation

        try:
            t_file, v_file = read_excitation(args.excitation_file)
        except ValueError as e:
            raise CliError(str(e)) from None
        peak = float(max(abs(x) for x in v_file))
        if peak > args.limit:
            raise CliError(f"{args.excitation_file} reaches {peak:.3g} V, beyond "
                           f"--limit {args.limit:g}; raise --limit or design within it.")
        excitation = held(t_file - t_file[0], v_file)
        if args.seconds is None:
            args.seconds = float(t_file[-1] - t_file[0])
    if args.seconds is None:
        raise CliError("give --seconds (or --excitation-file, whose duration is the default).")
    if not args.seconds > 0:
        raise CliError(f"--seconds must be positive, got {args.seconds:g}.")
    if (args.port is None) == (not args.simulated):
        raise CliError("give `--port PORT` or `--simulated` (exactly one).")

    def progress(rep):
        print(f"\r{rep.seconds:7.2f} / {args.seconds:g} s  {rep.frames} samples  "
              f"{rep.dropped} dropped  {rep.corrupted} corrupted", end="", file=sys.stderr,
              flush=True)

    if not args.stall_timeout > 0:
        raise CliError(f"`--stall-timeout {args.stall_timeout:g}`: give a positive number of "
                       "seconds.")
    device = None
    if args.simulated:
        from .._rig.simdevice import SimDevice

        device = SimDevice(speed=args.speed, keep=False, **faults).start()
    port = device.port if device is not None else args.port
    try:
        rep = record(port, args.seconds, args.out, excitation=excitation,
                     limit=args.limit, progress=progress, stall_timeout=args.stall_timeout)
        print(file=sys.stderr)
        print(rep.summary())
        return 0
    except RecordError as e:
        message = one_line(e).replace("`stall_timeout`", "`--stall-timeout`")
        print(f"\n{PROG}: error: {message}", file=sys.stderr)
        _final(e.report)
        return 1
    except KeyboardInterrupt as e:
        print("\ninterrupted: motor commanded to 0 V", file=sys.stderr)
        _final(getattr(e, "report", None))
        return 130
    finally:
        if device is not None:
            device.close()


def _final(rep) -> None:
    """The report of a recording that ended early, and where its samples are."""
    if rep is None:
        print("no file was written", file=sys.stderr)
        return
    print(rep.summary(), file=sys.stderr)
    if rep.file_written:
        print(f"the {rep.frames} samples received so far are in {rep.path}", file=sys.stderr)
    else:
        print("no file was written", file=sys.stderr)
