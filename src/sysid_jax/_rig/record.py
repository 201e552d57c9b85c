"""Run an experiment on a rig over a serial port and record it (pyserial; no JAX).

`record` asks the device for its configuration, starts the stream, sends the excitation as
voltage commands scheduled `lead` ticks ahead (each for the tick with a given sequence number,
so the applied input is the excitation sampled at every tick whatever the host's and the USB
link's latency; clipped to a host-side limit), and appends every valid sample to a CSV file
that `sysid_jax.read_trajectory` loads (`t,q1,q2,v`, pendulum hanging = 0, zero-order hold).
The file is written incrementally (flushed every `flush_every` seconds, `os.fsync` every
`fsync_every`), so Ctrl-C or a lost link leaves every sample received so far on disk. Whatever
ends the run -- the requested duration, an error, Ctrl-C -- the last commands sent are
SET_VOLTAGE 0 and STOP, while the port is still open (and the firmware's watchdog zeroes the
output if even those cannot arrive).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, no_type_check

import numpy as np

from .._data.excitation import make
from .._data.formats import csv_header
from . import protocol as P

HEADER = csv_header({"pendulum_zero": "down", "hold": "zoh", "arm_sign": "1",
                     "pendulum_sign": "1"}, velocities=False)


class RecordError(OSError):
    """The recording stopped early (lost link, no device); the file holds what was received."""


@dataclass
@no_type_check  # the real-time path: no per-call checks
class RecordReport:
    """What a recording kept and what it skipped.

    `frames`: samples written; `seconds`: device time of the last one; `dropped`: frames the
    device sent but that never arrived intact (sequence gaps, corrupted ones included);
    `corrupted`: frames with a bad CRC, length or type; `out_of_order`: stale or duplicate
    frames skipped; `skipped_bytes`: bytes discarded between frames; `clipped`: commands the
    host limit clipped; `device_limited`, `watchdog`: frames flagged by the device; `late`:
    ticks that applied an older value because their scheduled command came too late.
    """

    path: Path
    frames: int = 0
    seconds: float = 0.0
    dropped: int = 0
    corrupted: int = 0
    out_of_order: int = 0
    skipped_bytes: int = 0
    clipped: int = 0
    device_limited: int = 0
    watchdog: int = 0
    late: int = 0
    completed: bool = False

    def summary(self) -> str:
        return (f"{self.frames} samples over {self.seconds:.3f} s in {self.path}; skipped: "
                f"{self.dropped} dropped, {self.corrupted} corrupted, {self.out_of_order} out of "
                f"order frames, {self.skipped_bytes} stray bytes; {self.clipped} commands clipped "
                f"to the limit, {self.watchdog} watchdog frames, {self.late} late commands")


def list_ports() -> list[tuple[str, str]]:
    """(device, description) of every serial port pyserial sees."""
    from serial.tools import list_ports as lp

    return [(p.device, p.description) for p in sorted(lp.comports(), key=lambda p: p.device)]


def _open(port, baud: int):
    if not isinstance(port, str | os.PathLike):
        return port  # an already open serial-like object (tests, custom transports)
    import serial

    try:
        return serial.Serial(os.fspath(port), baud, timeout=0.02, write_timeout=1.0)
    except serial.SerialException as e:
        raise RecordError(f"cannot open serial port {port}: {e}; list ports with "
                          "`sysid-jax ports`.") from e


def _info(ser, parser: P.FrameParser, timeout: float) -> P.Info:
    ser.reset_input_buffer()
    ser.write(P.encode(P.STOP) + P.set_voltage(0.0) + P.encode(P.GET_INFO))
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for f in parser.feed(ser.read(256)):
            if isinstance(f, P.Info):
                return f
    raise RecordError(f"no INFO reply from {getattr(ser, 'port', ser)} within {timeout} s: is "
                      f"the sysid_jax firmware running, at {P.BAUD} baud?")


def record(
    port,
    seconds: float,
    out: str | os.PathLike,
    *,
    excitation: str | Callable[[np.ndarray], np.ndarray] = "swing",
    excitation_options: dict | None = None,
    limit: float = 5.0,
    lead: int = 250,
    baud: int = P.BAUD,
    flush_every: float = 0.1,
    fsync_every: float = 1.0,
    progress: Callable[[RecordReport], None] | None = None,
    info_timeout: float = 2.0,
    stall_timeout: float = 2.0,
) -> RecordReport:
    """Drive the rig with an excitation for `seconds` (device time) and record it to `out`.

    **Arguments:**

    - `port`: serial port path (or an open pyserial-like object).
    - `seconds`: duration [s] in the device's own clock.
    - `out`: CSV file to write (overwritten).
    - `excitation`: a name from `sysid_jax._excitation.KINDS` or a function of time [s] -> V.
    - `limit`: host-side voltage limit [V]; every command is clipped to +-limit.
    - `lead`: how many ticks ahead commands are scheduled (250 = 0.25 s at 1 kHz, within the
      device's 256-slot ring; the host must
      never fall further behind than this, else the device holds the last value).
    - `flush_every`, `fsync_every`: how often [s, wall clock] rows reach the OS and the disk.
    - `progress`: called with the running `RecordReport` about ten times a second.
    - `stall_timeout`: wall seconds without a valid frame after which the link counts as lost.

    **Returns:** the `RecordReport` (`completed` True).

    **Raises:** `RecordError` when the link is lost or the device does not answer (the file
    then holds every sample received before); `KeyboardInterrupt` passes through, after the
    motor was commanded to zero and the file closed.
    """
    drive = _drive(seconds, limit, lead, excitation, excitation_options)
    path = Path(out)
    report = RecordReport(path)
    ser = _open(port, baud)
    parser = P.FrameParser(accept=frozenset({P.TELEMETRY, P.INFO}))
    unwrap = P.Unwrapper()
    writer = None
    try:
        link = _handshake(ser, port, parser, info_timeout, limit)
        writer = _Writer.create(path, flush_every, fsync_every)
        ser.write(P.set_voltage(0.0) + P.encode(P.START))
        _stream(link, drive, parser, unwrap, writer, report, seconds, stall_timeout, progress)
        report.completed = True
        return report
    finally:
        # Motor to zero first, on every exit path; never let a failure here hide the cause.
        _zero_motor(ser)
        if writer is not None:
            writer.close()
        if isinstance(port, str | os.PathLike):
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass
        _count(report, unwrap, parser)


@dataclass(frozen=True)
class _Drive:
    """The input side: the excitation [V] as a function of time [s], the host-side limit
    [V] and how many ticks ahead commands are scheduled."""

    excitation: Callable[[np.ndarray], np.ndarray]
    limit: float
    lead: int


@dataclass(frozen=True)
@no_type_check  # the real-time path: no per-call checks
class _Link:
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
class _Stream:
    """The stream loop's state (mutable: the loop advances it).

    **Fields:**

    - `first_seq`: sequence number of the first sample (None before it).
    - `planned`: ticks 0 .. planned - 1 have been scheduled.
    - `scheduled`: tick -> commanded mV, until its frame arrives.
    - `t_dev`: device time of the latest sample [s].
    - `last_frame`, `last_progress`: wall-clock times of the last valid frame and progress call.
    """

    first_seq: int | None = None
    planned: int = 0
    scheduled: dict[int, int] = field(default_factory=dict)
    t_dev: float = 0.0
    last_frame: float = 0.0
    last_progress: float = 0.0


@dataclass
@no_type_check  # the real-time path: no per-call checks
class _Writer:
    """The CSV file, written incrementally: rows reach the OS every `flush_every` and the disk
    every `fsync_every` seconds (wall clock)."""

    fh: TextIO
    flush_every: float
    fsync_every: float
    rows: list[str] = field(default_factory=list)
    last_flush: float = 0.0
    last_sync: float = 0.0

    @classmethod
    def create(cls, path: Path, flush_every: float, fsync_every: float) -> _Writer:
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
            if now - self.last_sync >= self.fsync_every:
                os.fsync(self.fh.fileno())
                self.last_sync = now

    def close(self) -> None:
        """Write the pending rows, sync to disk and close."""
        if self.rows:
            self.fh.write("".join(self.rows))
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()


def _drive(seconds, limit, lead, excitation, excitation_options) -> _Drive:
    """The checked arguments; a bad excitation name fails here, before anything moves."""
    if not seconds > 0:
        raise ValueError(f"`seconds` must be positive, got {seconds}.")
    if not limit > 0:
        raise ValueError(f"`limit` must be a positive voltage, got {limit}.")
    opts = dict(excitation_options or {})
    drive = (lambda t: make(excitation, t, **opts)) if isinstance(excitation, str) else excitation
    drive(np.zeros(1))
    return _Drive(drive, limit, lead)


def _handshake(ser, port, parser: P.FrameParser, timeout: float, limit: float) -> _Link:
    info = _info(ser, parser, timeout)
    if limit * 1000 > info.limit_mv:
        warnings.warn(f"`limit`={limit} V is above the device's own limit "
                      f"{info.limit_mv / 1000} V, which applies as well.",
                      stacklevel=3)  # record's caller
    return _Link(ser, getattr(ser, "port", port), info, 2 * math.pi / info.counts1,
                 2 * math.pi / info.counts2, 1.0 / info.rate_hz)


@no_type_check  # the real-time path: no per-call checks
def _stream(link: _Link, drive: _Drive, parser: P.FrameParser, unwrap: P.Unwrapper,
            writer: _Writer, report: RecordReport, seconds: float, stall_timeout: float,
            progress: Callable[[RecordReport], None] | None) -> None:
    """Read samples and schedule commands until device time `seconds`."""
    now = time.monotonic()
    st = _Stream(last_frame=now, last_progress=now)
    writer.last_flush = writer.last_sync = now
    while st.t_dev < seconds:
        try:
            data = link.ser.read(max(1, link.ser.in_waiting))
        except OSError as e:  # pyserial's SerialException is an OSError
            raise RecordError(f"lost the serial link to {link.name} at "
                              f"t = {st.t_dev:.3f} s ({e})") from e
        got = _take(parser.feed(data), link, unwrap, writer, report, st, seconds)
        now = time.monotonic()
        if got:
            st.last_frame = now
            _schedule(link, drive, st, report)
        elif now - st.last_frame > stall_timeout:
            raise RecordError(f"no valid frame from {link.name} for "
                              f"{stall_timeout} s at t = {st.t_dev:.3f} s: link lost?")
        _count(report, unwrap, parser)
        writer.tick(now)
        if progress is not None and now - st.last_progress >= 0.1:
            progress(report)
            st.last_progress = now


@no_type_check  # the real-time path: no per-call checks
def _take(frames: list, link: _Link, unwrap: P.Unwrapper, writer: _Writer,
          report: RecordReport, st: _Stream, seconds: float) -> bool:
    """Queue the rows of the valid telemetry in `frames`; whether any was taken."""
    got = False
    for f in frames:
        if not isinstance(f, P.Telemetry):
            continue
        s = unwrap.push(f)
        if s is None:
            continue
        t, c1, c2, v = s
        if st.first_seq is None:
            st.first_seq = f.seq
        if t > seconds:
            st.t_dev = t
            break
        writer.rows.append(f"{t:.6f},{c1 * link.s1!r},{c2 * link.s2!r},{v:.3f}\n")
        report.frames += 1
        report.seconds = t
        report.device_limited += bool(f.flags & P.FLAG_LIMITED)
        report.watchdog += bool(f.flags & P.FLAG_WATCHDOG)
        want = (st.scheduled.pop(int(round(t / link.dt)), None) if st.first_seq is not None
                else None)
        report.late += want is not None and not f.flags and want != f.mv
        st.t_dev, got = t, True
    return got


@no_type_check  # the real-time path: no per-call checks
def _schedule(link: _Link, drive: _Drive, st: _Stream, report: RecordReport) -> None:
    """Send the commands for the ticks up to `lead` ahead of the latest sample."""
    tick = int(round(st.t_dev / link.dt))
    ticks = np.arange(max(st.planned, tick + 1), tick + 1 + drive.lead)
    if ticks.size:
        u = np.asarray(drive.excitation(ticks * link.dt), dtype=float).reshape(-1)
        report.clipped += int(np.sum(np.abs(u) > drive.limit))
        u = np.clip(u, -drive.limit, drive.limit)
        link.ser.write(b"".join(P.schedule(x, st.first_seq + int(k))
                                for x, k in zip(u, ticks, strict=True)))
        st.planned = int(ticks[-1]) + 1
        st.scheduled.update(zip(ticks.tolist(), (P._mv(x) for x in u), strict=False))


@no_type_check  # the real-time path: no per-call checks
def _count(report: RecordReport, unwrap: P.Unwrapper, parser: P.FrameParser) -> None:
    """The report's link counters, from the unwrapper and the parser."""
    report.dropped, report.out_of_order = unwrap.dropped, unwrap.out_of_order
    report.corrupted, report.skipped_bytes = parser.corrupted, parser.skipped


def _zero_motor(ser) -> None:
    try:
        ser.write(P.set_voltage(0.0) + P.encode(P.STOP))
        ser.flush()
    except Exception:  # noqa: BLE001 -- the link may be gone; the watchdog then zeroes
        pass
