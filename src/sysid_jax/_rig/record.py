"""Run an experiment on a rig over a serial port and record it (pyserial; no JAX).

`record` sends the excitation as voltage commands scheduled `lead` ticks ahead and appends every
valid sample, as it arrives, to a CSV file that `sysid_jax.read_trajectory` loads (`t,q1,q2,v`,
pendulum hanging = 0, zero-order hold). Whatever ends the run, the last commands sent are
SET_VOLTAGE 0 and STOP, and `RecordError` and `RecordInterrupted` carry the complete report.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import no_type_check

import numpy as np

from .._data.excitation import make
from . import protocol as P
from .state import Drive, Link, Plan, Stream, Writer


class RecordError(OSError):
    """The recording stopped early (lost link, no device, a device restart, a tripped
    watchdog). `report` is the `RecordReport` up to then (None when it failed before the
    port opened); the file holds every sample received when `report.file_written`."""

    def __init__(self, message: str, report: RecordReport | None = None):
        super().__init__(message)
        self.report = report


class RecordInterrupted(KeyboardInterrupt):
    """Ctrl-C during a recording: the motor was commanded to 0 V, the file closed; `report`
    is the `RecordReport` up to then."""

    def __init__(self, report: RecordReport):
        super().__init__("interrupted")
        self.report = report


@dataclass
@no_type_check  # the real-time path: no per-call checks
class RecordReport:
    """What a recording kept and what it skipped.

    `frames`: samples written; `seconds`: device time of the last one; `dropped`: frames the
    device sent but that never arrived intact (sequence gaps, corrupted ones included);
    `corrupted`: frames with a bad CRC, length or type; `out_of_order`: stale or duplicate
    frames skipped; `skipped_bytes`: bytes discarded between frames; `gaps`: runs of lost
    frames (each marked in the file); `clipped`: commands the host limit clipped;
    `device_limited`, `watchdog`: frames flagged by the device; `late`: ticks that applied an
    older value because their scheduled command came too late; `longest_pause`: the longest
    wall time [s] between two passes of the host's stream loop (a host that pauses for longer
    than the schedule's lead makes ticks late); `completed`: the requested
    duration was recorded; `file_written`: the file exists (with its header and every row
    kept).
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
    longest_pause: float = 0.0
    gaps: int = 0
    completed: bool = False
    file_written: bool = False

    def summary(self) -> str:
        where = f"in {self.path}" if self.file_written else "(no file written)"
        return (f"{self.frames} samples over {self.seconds:.3f} s {where}; skipped: "
                f"{self.dropped} dropped in {self.gaps} gaps, {self.corrupted} corrupted, "
                f"{self.out_of_order} out of order frames, {self.skipped_bytes} stray bytes; "
                f"{self.clipped} commands clipped by the host limit, {self.device_limited} "
                f"frames limited by the device, {self.watchdog} watchdog frames, {self.late} "
                "late ticks" + (f" (the host's loop paused for up to "
                                f"{1e3 * self.longest_pause:.0f} ms)" if self.late else ""))


def list_ports() -> list[tuple[str, str]]:
    """(device, description) of every serial port pyserial sees."""
    from serial.tools import list_ports as lp

    return [(p.device, p.description) for p in sorted(lp.comports(), key=lambda p: p.device)]


def _open(port, baud: int):
    if not isinstance(port, str | os.PathLike):
        return port  # an already open serial-like object (tests, custom transports)
    import serial

    try:
        return serial.Serial(os.fspath(port), baud, timeout=_PACE, write_timeout=1.0)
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
                      f"the sysid_jax firmware (protocol version {P.PROTOCOL_VERSION}) "
                      f"running, at {P.BAUD} baud?")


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
    stall_timeout: float = 5.0,
) -> RecordReport:
    """Drive the rig with an excitation for `seconds` (device time) and record it to `out`.

    **Arguments:**

    - `port`: serial port path (or an open pyserial-like object).
    - `seconds`: duration [s] in the device's own clock.
    - `out`: CSV file to write (overwritten).
    - `excitation`: a name from `sysid_jax._data.excitation.KINDS` or a function of time [s]
      -> V, evaluated once over the whole recording at the device's rate.
    - `limit`: host-side voltage limit [V]; every command is clipped to +-limit.
    - `lead`: how many ticks ahead of the device's estimated tick commands are scheduled
      (250 = 0.25 s at 1 kHz; at most `MAX_LEAD`, the device's 256-slot ring less one).
    - `flush_every`, `fsync_every`: how often [s, wall clock] rows reach the OS and the disk.
    - `progress`: called with the running `RecordReport` about ten times a second, and once
      more with the final one on every exit path.
    - `stall_timeout`: wall seconds without a valid frame after which the link counts as lost.

    **Returns:** the `RecordReport` (`completed` True).

    **Raises:** `RecordError` (with `.report`) when the link is lost, the device does not
    answer, restarts or trips its watchdog (the file then holds every sample received);
    `RecordInterrupted` (a `KeyboardInterrupt`, with `.report`) on Ctrl-C, after the motor
    was commanded to zero and the file closed.
    """
    _check_timing(seconds, lead, stall_timeout)
    drive = _drive(seconds, limit, lead, excitation, excitation_options)
    path = Path(out)
    report = RecordReport(path)
    ser = _open(port, baud)
    parser = P.FrameParser(accept=frozenset({P.TELEMETRY, P.INFO}))
    unwrap = P.Unwrapper()
    writer = None
    ctrl_c = _CtrlC()
    try:
        ctrl_c.__enter__()
        link = _handshake(ser, port, parser, info_timeout, limit)
        writer = Writer.create(path, flush_every, fsync_every)
        report.file_written = True
        plan = drive.plan(seconds, link.dt)
        _stream(link, plan, parser, unwrap, writer, report, seconds, stall_timeout, progress,
                ctrl_c)
        report.completed = True
        return report
    except RecordError as e:
        e.report = report
        raise
    except KeyboardInterrupt:
        raise RecordInterrupted(report) from None
    finally:
        ctrl_c.__exit__()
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
        if progress is not None:
            # The final state: the rows the file now holds. A callback that raises here (a
            # second Ctrl-C) must not replace what ended the recording.
            with contextlib.suppress(Exception, KeyboardInterrupt):
                progress(report)


class _CtrlC:
    """Ctrl-C while recording, noted as well as raised. Python runs a signal's handler between
    bytecodes, and a KeyboardInterrupt raised inside a garbage-collection callback (JAX
    installs one) is printed and dropped, so the stream loop also checks `hit`. Only in the
    main thread (elsewhere signals cannot be handled) and where SIGINT is not ignored (a
    background job's is: that choice is kept); the previous handler is restored."""

    def __init__(self):
        self.hit = False
        self.installed = False
        self.previous = None

    def _handle(self, signum, frame):
        self.hit = True
        raise KeyboardInterrupt

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN):
            self.previous = signal.signal(signal.SIGINT, self._handle)
            self.installed = True
        return self

    def __exit__(self, *exc):
        if self.installed:
            # None: the previous handler was not Python's; Python's default is the nearest.
            signal.signal(signal.SIGINT, self.previous if self.previous is not None
                          else signal.default_int_handler)
            self.installed = False


#: The most ticks a command may be scheduled ahead: the device's ring has 256 slots, and a
#: slot must not be overwritten before its tick.
MAX_LEAD = 255
# The host's command timer [s]: commands are scheduled (and the watchdog fed) this often,
# whether or not frames arrive.
_PACE = 0.01
# With nothing new to schedule, a command is repeated this often [s] to feed the watchdog.
_KEEPALIVE = 0.05


def _check_timing(seconds, lead, stall_timeout) -> None:
    if not seconds > 0:
        raise ValueError(f"`seconds` must be positive, got {seconds}.")
    if not (isinstance(lead, int) and 1 <= lead <= MAX_LEAD):
        raise ValueError(f"`lead` must be a whole number of ticks in 1..{MAX_LEAD} (the "
                         f"device's schedule ring), got {lead!r}.")
    if not stall_timeout > 0:
        raise ValueError(f"`stall_timeout` must be positive seconds, got {stall_timeout}.")


def _drive(seconds, limit, lead, excitation, excitation_options) -> Drive:
    """The checked arguments; a bad excitation fails here, before anything moves (it is
    tried over the whole record at 1 kHz)."""
    if not limit > 0:
        raise ValueError(f"`limit` must be a positive voltage, got {limit}.")
    opts = dict(excitation_options or {})
    drive = (lambda t: make(excitation, t, **opts)) if isinstance(excitation, str) else excitation
    t = np.arange(int(math.floor(seconds * 1000)) + 2) / 1000.0
    u = np.asarray(drive(t), dtype=float).reshape(-1)
    if u.shape != t.shape or not np.all(np.isfinite(u)):
        raise ValueError(f"the excitation must give one finite voltage per time, got shape "
                         f"{u.shape} for {t.shape[0]} times.")
    return Drive(drive, limit, lead)


def _handshake(ser, port, parser: P.FrameParser, timeout: float, limit: float) -> Link:
    info = _info(ser, parser, timeout)
    if info.version != P.PROTOCOL_VERSION:
        raise RecordError(f"the device on {getattr(ser, 'port', port)} speaks protocol version "
                          f"{info.version}, this host version {P.PROTOCOL_VERSION}: flash "
                          "examples/firmware/furuta_sysid.ino (docs/protocol.md).")
    if not info.rate_hz > 0 or not info.counts1 > 0 or not info.counts2 > 0:
        raise RecordError(f"the device's INFO reply is not usable: {info}.")
    if limit * 1000 > info.limit_mv:
        warnings.warn(f"`limit`={limit} V is above the device's own limit "
                      f"{info.limit_mv / 1000} V, which applies as well.",
                      stacklevel=3)  # record's caller
    return Link(ser, getattr(ser, "port", port), info, 2 * math.pi / info.counts1,
                 2 * math.pi / info.counts2, 1.0 / info.rate_hz)


@no_type_check  # the real-time path: no per-call checks
def _stream(link: Link, plan: Plan, parser: P.FrameParser, unwrap: P.Unwrapper,
            writer: Writer, report: RecordReport, seconds: float, stall_timeout: float,
            progress: Callable[[RecordReport], None] | None, ctrl_c: _CtrlC) -> None:
    """Start the stream and read samples until device time `seconds`, scheduling commands
    by the host's timer (until `ctrl_c.hit`)."""
    report.clipped = plan.clipped
    now = time.monotonic()
    st = Stream(tick_wall=now, last_frame=now, last_sent=now, last_progress=now)
    writer.last_flush = writer.last_sync = now
    # START (seq 0, schedule cleared) with the first commands behind it: tick 0 on. Python's
    # cyclic garbage collector waits until the stream ends: a full collection in a process
    # that holds JAX's caches can pause every thread longer than the device's watchdog (the
    # loop's own objects are freed by reference counting).
    collecting = gc.isenabled()
    gc.disable()
    try:
        link.ser.write(P.set_voltage(0.0) + P.encode(P.START)
                       + _commands(plan, st, min(plan.lead, MAX_LEAD)))
        while st.t_dev < seconds:
            if ctrl_c.hit:  # a Ctrl-C whose KeyboardInterrupt was lost (`_CtrlC`)
                raise KeyboardInterrupt
            data = link.ser.read(max(1, link.ser.in_waiting))
            last, now = now, time.monotonic()
            report.longest_pause = max(report.longest_pause, now - last)
            try:
                got = _take(parser.feed(data), link, plan, unwrap, writer, report, st, seconds,
                            now)
            except P.ProtocolError as e:
                raise RecordError(f"the device restarted at t = {st.t_dev:.3f} s ({e})") from e
            if got:
                st.last_frame = now
            elif now - st.last_frame > stall_timeout:
                raise RecordError(f"no valid frame from {link.name} for {stall_timeout:g} s "
                                  f"at t = {st.t_dev:.3f} s: link lost? (wait longer with "
                                  "`stall_timeout`)")
            if now - st.last_sent >= _PACE:
                _schedule(link, plan, st, now)
            _count(report, unwrap, parser)
            writer.tick(now)
            if progress is not None and now - st.last_progress >= 0.1:
                progress(report)
                st.last_progress = now
    except OSError as e:  # pyserial's SerialException is an OSError
        if isinstance(e, RecordError):
            raise
        raise RecordError(f"lost the serial link to {link.name} at t = {st.t_dev:.3f} s "
                          f"({e})") from e
    finally:
        if collecting:
            gc.enable()


@no_type_check  # the real-time path: no per-call checks
def _take(frames: list, link: Link, plan: Plan, unwrap: P.Unwrapper, writer: Writer,
          report: RecordReport, st: Stream, seconds: float, now: float) -> bool:
    """Queue the rows of the valid telemetry in `frames`; whether any was taken."""
    got = False
    for f in frames:
        if not isinstance(f, P.Telemetry):
            continue
        s = unwrap.push(f)
        if s is None:
            continue
        t, c1, c2, v = s
        st.t_dev, st.tick, st.tick_wall, got = t, unwrap.tick, now, True
        if t > seconds:
            break
        if unwrap.lost and st.t_row is not None:
            writer.rows.append(f"# sysid_jax gap: after_t={st.t_row:.6f} next_t={t:.6f} "
                               f"lost={unwrap.lost}\n")
            report.gaps += 1
        writer.rows.append(f"{t:.6f},{c1 * link.s1!r},{c2 * link.s2!r},{v:.3f}\n")
        st.t_row = t
        report.frames += 1
        report.seconds = t
        report.device_limited += bool(f.flags & P.FLAG_LIMITED)
        if f.flags & P.FLAG_WATCHDOG:
            report.watchdog += 1
            raise RecordError(
                f"the device's watchdog tripped at t = {t:.3f} s: no command reached it for "
                "its timeout, and it holds 0 V until the next START. Is the host or the USB "
                "link stalling?")
        report.late += f.mv != link.info.applied(plan.at(unwrap.tick))
    return got


@no_type_check  # the real-time path: no per-call checks
def _commands(plan: Plan, st: Stream, upto: int) -> bytes:
    """The SCHEDULE frames of ticks `st.planned` .. `upto` - 1 (seq = tick mod 2^16, START
    having set seq 0); advances `st.planned`."""
    out = b"".join(P.schedule(plan.at(k) / 1000, k) for k in range(st.planned, upto))
    st.planned = max(st.planned, upto)
    return out


@no_type_check  # the real-time path: no per-call checks
def _schedule(link: Link, plan: Plan, st: Stream, now: float) -> None:
    """Schedule up to `lead` ticks ahead of the device's estimated tick, never more than
    `MAX_LEAD` beyond the last tick received; with nothing new, repeat the last command now
    and then (the watchdog)."""
    estimate = st.tick + int((now - st.tick_wall) / link.dt)
    upto = min(estimate + plan.lead, st.tick + MAX_LEAD) + 1
    data = _commands(plan, st, upto)
    if not data and now - st.last_sent >= _KEEPALIVE and st.planned:
        data = P.schedule(plan.at(st.planned - 1) / 1000, st.planned - 1)
    if data:
        link.ser.write(data)
        st.last_sent = now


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
