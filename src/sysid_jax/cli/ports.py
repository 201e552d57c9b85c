"""`sysid-jax ports`: list the serial ports."""

from __future__ import annotations

import argparse
import sys


def add(subparsers) -> None:
    p = subparsers.add_parser("ports", help="list serial ports",
                              description="List the serial ports pyserial sees.")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .._rig.record import list_ports

    ports = list_ports()
    for device, description in ports:
        print(f"{device}\t{description}")
    if not ports:
        print("no serial ports found", file=sys.stderr)
    return 0
