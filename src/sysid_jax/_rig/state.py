"""The recorder's state: the planned commands, the device as the handshake found it, the
stream loop's counters and the incrementally written CSV file."""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, no_type_check

import numpy as np

from .._data.formats import csv_header
from . import protocol as P

HEADER = csv_header({"pendulum_zero": "down", "hold": "zoh", "arm_sign": "1",
                     "pendulum_sign": "1"}, velocities=False)


@dataclass(frozen=True)
class Drive:
    """The input side: the excitation [V] as a function of time [s], the host-side limit
    [V] and how many ticks ahead commands are scheduled."""

    excitation: Callable[[np.ndarray], np.ndarray]
    limit: float
    lead: int

    def plan(self, seconds: float, dt: float) -> Plan:
        """The commands of every tick of the recording, at the device's tick `dt`: the
        excitation evaluated once over the whole record (a chirp sweeps once), clipped."""
        n = int(math.floor(seconds / dt + 1e-9)) + 1
        u = np.asarray(self.excitation(np.arange(n) * dt), dtype=float).reshape(-1)
        clipped = int(np.sum(np.abs(u) > self.limit))
        mv = [P.millivolts(x) for x in np.clip(u, -self.limit, self.limit)]
        return Plan(mv, clipped, self.lead)


@dataclass(frozen=True)
@no_type_check  # the real-time path: no per-call checks
class Plan:
    """The commanded mV of each tick (0 V after the last), how many the host limit clipped,
    and the lead [ticks]."""

    mv: list[int]
    clipped: int
    lead: int

    def at(self, tick: int) -> int:
        return self.mv[tick] if tick < len(self.mv) else 0


@dataclass(frozen=True)
@no_type_check  # the real-time path: no per-call checks
class Link:
    """The device as the handshake found it.

    **Fields:**

    - `ser`: the open serial-like port; `name`: its name, for messages.
    - `info`: the device's INFO reply.
    - `s1`, `s2`: angle per encoder count of the arm and the pendulum [rad].
    - `dt`: the device's tick [s].
    """

    ser: object
    name: object
    info: P.Info
    s1: float
    s2: float
    dt: float


@dataclass
@no_type_check  # the real-time path: no per-call checks
class Stream:
    """The stream loop's state (mutable: the loop advances it).

    **Fields:**

    - `planned`: ticks 0 .. planned - 1 have been scheduled.
    - `tick`, `tick_wall`: the latest tick received and the wall-clock time it arrived (at
      the start, tick 0 and the time of START): the host's estimate of the device's tick is
      `tick + (now - tick_wall) / dt`.
    - `t_dev`: device time of the latest sample [s]; `t_row`: of the latest row written.
    - `last_frame`, `last_sent`, `last_progress`: wall-clock times of the last valid frame,
      command and progress call.
    """

    planned: int = 0
    tick: int = 0
    tick_wall: float = 0.0
    t_dev: float = 0.0
    t_row: float | None = None
    last_frame: float = 0.0
    last_sent: float = 0.0
    last_progress: float = 0.0


@dataclass
@no_type_check  # the real-time path: no per-call checks
class Writer:
    """The CSV file, written incrementally: rows reach the OS every `flush_every` and the disk
    every `fsync_every` seconds (wall clock). The periodic fsync runs in a thread of its own
    (one at a time): on a busy disk it can take longer than the device's watchdog (0.25 s on
    the simulated rig), and the stream loop must keep sending commands meanwhile."""

    fh: TextIO
    flush_every: float
    fsync_every: float
    rows: list[str] = field(default_factory=list)
    last_flush: float = 0.0
    last_sync: float = 0.0
    syncing: threading.Thread | None = None

    @classmethod
    def create(cls, path: Path, flush_every: float, fsync_every: float) -> Writer:
        fh = open(path, "w", encoding="ascii", newline="\n")
        fh.write(HEADER)
        fh.flush()
        return cls(fh, flush_every, fsync_every)

    def tick(self, now: float) -> None:
        """Write the pending rows if it is time to."""
        if now - self.last_flush >= self.flush_every and self.rows:
            self.fh.write("".join(self.rows))
            self.rows.clear()
            self.fh.flush()
            self.last_flush = now
            if now - self.last_sync >= self.fsync_every and not (
                    self.syncing is not None and self.syncing.is_alive()):
                self.syncing = threading.Thread(target=os.fsync, args=(self.fh.fileno(),),
                                                name="sysid_jax fsync", daemon=True)
                self.syncing.start()
                self.last_sync = now

    def close(self) -> None:
        """Write the pending rows, sync to disk and close."""
        if self.rows:
            self.fh.write("".join(self.rows))
        self.fh.flush()
        if self.syncing is not None:
            self.syncing.join()
        os.fsync(self.fh.fileno())
        self.fh.close()
