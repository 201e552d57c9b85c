"""`python -m sysid_jax.cli.simrig [--speed S] [--corrupt C]`: a simulated rig
(`sysid_jax.rig.SimDevice`) on a pseudo-terminal, for trying a recorder or a terminal program
without hardware. It prints the port to open and runs until Ctrl-C.

Standard library only at module level, as the rest of the command line.
"""

from __future__ import annotations

import argparse
import time


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sysid_jax.cli.simrig",
        description="A simulated rig on a pseudo-terminal: prints the port, runs until Ctrl-C.")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="simulated seconds per wall-clock second (default 1, real time)")
    ap.add_argument("--corrupt", type=float, default=0.0,
                    help="fraction of telemetry frames with one byte altered (default 0)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Parse `argv`, start the simulated rig, print its port and run until Ctrl-C."""
    args = build_parser().parse_args(argv)
    from .._rig.simdevice import SimDevice

    with SimDevice(speed=args.speed, corrupt=args.corrupt, keep=False) as dev:
        print(dev.port, flush=True)
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            return 0


if __name__ == "__main__":
    raise SystemExit(main())
