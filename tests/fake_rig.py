"""A fake Furuta rig on a pseudo-terminal, for testing the host side of the serial protocol.

Written from `docs/protocol.md` (protocol version 2) alone -- not from the host's code
(`src/sysid_jax/_rig`), the simulated rig or the reference firmware -- so that the host is tested
against an independent reading of the document rather than against its own assumptions. It does
not import `sysid_jax`, and needs only the standard library.

`FakeRig` opens a pty pair; the host opens `rig.port` with pyserial as it would a USB serial
port, and a daemon thread plays the device on the master side: framing, CRC-16/CCITT-FALSE, the
resynchronising parser, GET_INFO/INFO, START, STOP, SET_VOLTAGE, the 256-slot SCHEDULE ring, the
device's limit and output resolution, the latching watchdog, and TELEMETRY in real time (scaled
by `speed`) from a small deterministic motor-and-pendulum model. Everything the device did is
recorded (`frames`, `commands`, `late_ticks`, ...) so a test can compare the host's file and
report with the truth.

Faults (constructor arguments; ticks count from 0 at the first tick after START, "device time"
is tick / rate seconds since START):

- `no_info`: GET_INFO is never answered (a wrong baud rate or the wrong firmware);
- `miss`: ticks at which the tick's scheduled command counts as arrived too late: the device
  holds the previous tick's command instead of applying the slot;
- `repeat_seq_at`: from this tick on the sequence counter lags by one: that tick's frame repeats
  the previous frame's seq, every later tick carries seq = tick - 1 (and the schedule is looked
  up with that seq);
- `restart_at`: device time at which the device reboots (brown-out): t_us restarts from 1000,
  seq from 0, the encoder counters from 0, the schedule and command are cleared, and it keeps
  streaming;
- `stall`: (start [s device time], duration [s wall]): USB delivery stalls: the device keeps
  ticking, applying commands and running its watchdog, and the host's commands still get in,
  but its frames are held back and delivered all at once when the stall ends;
- `lose`: (start [s], duration [s]) of device time whose frames are never sent (a gap);
- `disconnect`: device time at which the rig closes its side of the pty (an unplugged cable).

Module-level helpers (`crc16`, `encode_frame`, `FrameDecoder`, the `cmd_*` command builders,
`decode_telemetry`, `decode_info`, `quantise`) are for tests that talk to the rig directly.
"""

from __future__ import annotations

import math
import os
import select
import struct
import threading
import time
import tty
from collections import deque
from collections.abc import Iterable, Mapping
from typing import NamedTuple

# --- protocol constants (docs/protocol.md) -------------------------------------------------------

SYNC = b"\xa5\x5a"  #: the sync word, in wire order
PROTOCOL_VERSION = 2

TELEMETRY = 0x54  #: 'T', device to host
INFO = 0x49  #: 'I', device to host
GET_INFO = 0x3F  #: '?', host to device
START = 0x47  #: 'G'
STOP = 0x53  #: 'S'
SET_VOLTAGE = 0x56  #: 'V'
SCHEDULE = 0x51  #: 'Q'

#: Fixed payload length of each type the device sends.
DEVICE_LENGTHS: dict[int, int] = {TELEMETRY: 13, INFO: 13}
#: Fixed payload length of each type the host sends (what the device's parser knows).
HOST_LENGTHS: dict[int, int] = {GET_INFO: 0, START: 0, STOP: 0, SET_VOLTAGE: 2, SCHEDULE: 4}
#: Every type of the protocol.
LENGTHS: dict[int, int] = {**DEVICE_LENGTHS, **HOST_LENGTHS}

FLAG_CLIPPED = 1  #: flags bit 0: the device clipped the command to its limit
FLAG_WATCHDOG = 2  #: flags bit 1: the watchdog forced 0 V

_TELEMETRY = struct.Struct("<HIHHhB")
_INFO = struct.Struct("<BHHHHHH")


# --- CRC and framing -----------------------------------------------------------------------------


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, no final xor.

    The check value is `crc16(b"123456789") == 0x29B1`.
    """
    crc = 0xFFFF
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def encode_frame(type_: int, payload: bytes = b"") -> bytes:
    """One frame: sync, type, length, payload, then the CRC over type, length and payload.

    The CRC goes little-endian, like every integer of the protocol. The length is not checked
    against the type's, so a test can build invalid frames too.
    """
    body = bytes((type_, len(payload))) + payload
    return SYNC + body + crc16(body).to_bytes(2, "little")


class FrameDecoder:
    """Incremental frame parser that never fails on any byte content (both sides' rules).

    `feed(data)` returns the complete valid frames as `(type, payload)` and keeps an incomplete
    tail for the next call. A frame whose type is unknown (not in `lengths`), whose length is not
    the type's, or whose CRC is wrong costs only the first byte of its sync word: the search
    starts again at the next byte, so a good frame that starts inside a bad one is found.

    Counters: `bad_frames` (frames rejected after a sync word), `discarded` (bytes that ended up
    in no valid frame).
    """

    def __init__(self, lengths: Mapping[int, int] | None = None) -> None:
        self.lengths: dict[int, int] = dict(LENGTHS if lengths is None else lengths)
        self.bad_frames = 0
        self.discarded = 0
        self._buf = bytearray()

    def feed(self, data: bytes | bytearray) -> list[tuple[int, bytes]]:
        buf = self._buf
        buf += data
        out: list[tuple[int, bytes]] = []
        i = 0
        while True:
            j = buf.find(SYNC, i)
            if j < 0:
                # No sync word: keep a last byte that may be the first half of one.
                keep = len(buf) - 1 if buf and buf[-1] == SYNC[0] else len(buf)
                if keep > i:
                    self.discarded += keep - i
                    i = keep
                break
            self.discarded += j - i
            i = j
            if len(buf) - i < 4:
                break
            type_, n = buf[i + 2], buf[i + 3]
            if self.lengths.get(type_) != n:
                self._reject()
                i += 1
                continue
            if len(buf) - i < 6 + n:
                break
            crc = buf[i + 4 + n] | (buf[i + 5 + n] << 8)
            if crc16(memoryview(buf)[i + 2 : i + 4 + n]) != crc:
                self._reject()
                i += 1
                continue
            out.append((type_, bytes(buf[i + 4 : i + 4 + n])))
            i += 6 + n
        del buf[:i]
        return out

    def _reject(self) -> None:
        self.bad_frames += 1
        self.discarded += 1


# --- payloads ------------------------------------------------------------------------------------


class Telemetry(NamedTuple):
    """A TELEMETRY payload."""

    seq: int
    t_us: int
    enc1: int
    enc2: int
    mv: int
    flags: int


class Info(NamedTuple):
    """An INFO payload."""

    version: int
    rate: int
    counts1: int
    counts2: int
    limit_mv: int
    supply_mv: int
    pwm_top: int


def encode_telemetry(t: Telemetry) -> bytes:
    """The TELEMETRY frame of `t`."""
    return encode_frame(TELEMETRY, _TELEMETRY.pack(*t))


def decode_telemetry(payload: bytes) -> Telemetry:
    """Fields of a 13-byte TELEMETRY payload."""
    return Telemetry(*_TELEMETRY.unpack(payload))


def encode_info(i: Info) -> bytes:
    """The INFO frame of `i`."""
    return encode_frame(INFO, _INFO.pack(*i))


def decode_info(payload: bytes) -> Info:
    """Fields of a 13-byte INFO payload."""
    return Info(*_INFO.unpack(payload))


def cmd_get_info() -> bytes:
    """GET_INFO frame."""
    return encode_frame(GET_INFO)


def cmd_start() -> bytes:
    """START frame."""
    return encode_frame(START)


def cmd_stop() -> bytes:
    """STOP frame."""
    return encode_frame(STOP)


def cmd_set_voltage(mv: int) -> bytes:
    """SET_VOLTAGE frame: the command `mv` [mV] from the next tick on."""
    return encode_frame(SET_VOLTAGE, struct.pack("<h", mv))


def cmd_schedule(mv: int, seq: int) -> bytes:
    """SCHEDULE frame: the command `mv` [mV] from the tick that carries `seq` on."""
    return encode_frame(SCHEDULE, struct.pack("<hH", mv, seq & 0xFFFF))


def quantise(mv: int, limit_mv: int, supply_mv: int, pwm_top: int) -> tuple[int, bool]:
    """(applied mV, clipped) of a command: the device's limit, then the output's resolution.

    `duty = |m| * top // supply`, `applied = duty * supply // top`, with the sign of m; top 0
    applies every mV exactly.
    """
    clipped = abs(mv) > limit_mv
    m = max(-limit_mv, min(limit_mv, mv))
    if pwm_top:
        a = (abs(m) * pwm_top // supply_mv) * supply_mv // pwm_top
        m = a if m >= 0 else -a
    return m, clipped


# --- the rig -------------------------------------------------------------------------------------

_K = 20.0  # motor: steady arm speed per volt [rad/s/V]
_TAU = 0.1  # motor time constant [s]
_W0_SQ = (2 * math.pi * 1.2) ** 2  # pendulum: small-swing natural frequency squared [1/s^2]
_DAMP = 0.3  # pendulum damping [1/s]
_COUPLE = 0.01  # pendulum drive per arm acceleration [-]
_SUBSTEPS = 4
_PAUSE = 0.02  # [s wall] how far the device loop may fall behind the wall clock


def _tick_at(seconds: float, rate: int) -> int:
    """The first tick whose device time (tick / rate) is >= seconds."""
    return max(0, math.ceil(seconds * rate - 1e-9))


class FakeRig:
    """A device speaking protocol version 2 on a pty, with optional faults (see the module).

    Use as `with FakeRig(...) as rig:` (or `start()` / `close()`); the host opens `rig.port`.
    `rate` [Hz], `counts` (both encoders, counts/rev), `limit_mv`, `supply_mv` and `pwm_top` are
    what INFO reports and what the device does; `speed` is device seconds per wall second (the
    frames' t_us is device time); `watchdog` is in wall seconds (link stalls are wall-clock);
    `t_us0` is the device clock at the first START (by default 2 s before the u32 wrap); t_us
    advances exactly 1e6 / rate per tick, and with the wall clock (times speed) between runs.
    Every START restarts the tick count, so the faults, which count ticks and device time from
    START, fire in every run. The model: the arm a first-order motor (20 rad/s/V, 0.1 s), the
    pendulum a damped oscillator driven weakly by the arm's acceleration; it only moves while
    streaming, and STOP stops the arm and lets the pendulum settle hanging (count 0).

    Recorded (read them while running or after `close()`):

    - `frames`: one dict per TELEMETRY frame generated, lost or not: `run` (0 for the first
      START), `tick`, `seq`, `t_us`, `enc1`, `enc2`, `mv` (applied), `flags`, `lost`, and `cmd`
      (the held command before limit and resolution), `slot` (a schedule slot was applied at
      this tick), `epoch` (which schedule epoch: a new one at START, STOP, SET_VOLTAGE, reboot);
    - `commands`: `(type, payload)` of every valid frame received, in order;
    - `watchdog_tripped_at`: the tick of the latest watchdog trip, or None;
    - `late_ticks`: ticks that held an older command than their scheduled one (see there);
    - `started`: a START has been received; `streaming`: streaming now;
    - `reboots`: ticks of `restart_at` reboots; `disconnected`: the `disconnect` fault fired;
    - `paused`: wall seconds the device's clocks stood still, each time its process fell over
      20 ms behind the wall clock while streaming (see `_resume`);
    - `bad_frames`, `discarded`: the device parser's counters; `overflow_bytes`: output dropped
      because the host did not read (beyond 8 MiB pending); `error`: an exception that stopped
      the device thread (`close()` raises it again).
    """

    _MAX_PENDING = 8 << 20

    def __init__(
        self,
        *,
        rate: int = 1000,
        counts: int = 2048,
        limit_mv: int = 10000,
        supply_mv: int = 12000,
        pwm_top: int = 255,
        speed: float = 1.0,
        watchdog: float = 0.25,
        t_us0: int = 0xFFFFFFFF - 2_000_000,
        no_info: bool = False,
        miss: Iterable[int] = (),
        repeat_seq_at: int | None = None,
        restart_at: float | None = None,
        stall: tuple[float, float] | None = None,
        lose: tuple[float, float] | None = None,
        disconnect: float | None = None,
    ) -> None:
        if not (0 < rate <= 0xFFFF and 0 < counts <= 0xFFFF):
            raise ValueError("rate and counts must be in 1..65535")
        if not (0 <= limit_mv <= 0x7FFF and 0 < supply_mv <= 0xFFFF and 0 <= pwm_top <= 0xFFFF):
            raise ValueError("limit_mv in 0..32767, supply_mv in 1..65535, pwm_top in 0..65535")
        if speed <= 0 or watchdog <= 0:
            raise ValueError("speed and watchdog must be positive")
        if repeat_seq_at is not None and repeat_seq_at < 1:
            raise ValueError("repeat_seq_at must be >= 1 (tick 0 has no previous frame)")
        self.rate, self.counts = rate, counts
        self.limit_mv, self.supply_mv, self.pwm_top = limit_mv, supply_mv, pwm_top
        self.speed, self.watchdog, self.t_us0 = speed, watchdog, t_us0 & 0xFFFFFFFF
        self.no_info = no_info
        self.miss = frozenset(int(k) for k in miss)
        self.repeat_seq_at = repeat_seq_at
        self._restart_tick = None if restart_at is None else _tick_at(restart_at, rate)
        self._stall = None if stall is None else (_tick_at(stall[0], rate), float(stall[1]))
        self._lose = (
            None
            if lose is None
            else (_tick_at(lose[0], rate), _tick_at(lose[0] + lose[1], rate))
        )
        self._disconnect_tick = None if disconnect is None else _tick_at(disconnect, rate)

        # Recorded.
        self.frames: list[dict] = []
        self.commands: list[tuple[int, bytes]] = []
        self.watchdog_tripped_at: int | None = None
        self.started = False
        self.streaming = False
        self.reboots: list[int] = []
        self.disconnected = False
        self.overflow_bytes = 0
        self.paused: list[float] = []
        self.error: Exception | None = None

        # Device state.
        self._lock = threading.Lock()
        self._run = -1
        self._tick = 0
        self._next_seq = 0
        self._start_wall = 0.0
        self._clock_ref: tuple[float, int] | None = None  # (wall, device us) of the latest event
        self._clock_base = (0, 0)  # (tick, t_us at that tick)
        self._command = 0
        self._ring: list[tuple[int | None, int]] = [(None, 0)] * 256
        self._wd_last = 0.0
        self._tripped = False
        self._epoch = 0
        self._epoch_seq_frame: dict[int, int] = {}  # seq -> index in frames, this epoch
        self._scheduled: set[int] = set()  # seqs scheduled this epoch whose tick has not come
        self._late: set[int] = set()  # indices in frames (miss fault, schedule arrived late)
        self._q1 = self._w1 = self._q2 = self._w2 = 0.0
        self._off1 = self._off2 = 0.0
        self._stall_until: float | None = None
        self._pending: deque[tuple[float, int, bytes]] = deque()
        self._decoder = FrameDecoder(HOST_LENGTHS)
        self._out = bytearray()
        self._held = bytearray()
        self._disconnect_now = False

        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port: str = os.ttyname(self._slave)
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="FakeRig", daemon=True)

    # --- lifecycle ---

    def start(self) -> FakeRig:
        """Start the device thread (once)."""
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the device and close the pty; raise the device thread's error, if any."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self._close_fds()
        if self.error is not None:
            raise RuntimeError("the fake rig's device thread failed") from self.error

    def __enter__(self) -> FakeRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _close_fds(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    # --- recorded, derived ---

    @property
    def bad_frames(self) -> int:
        return self._decoder.bad_frames

    @property
    def discarded(self) -> int:
        return self._decoder.discarded

    @property
    def late_ticks(self) -> list[int]:
        """Ticks that applied an older command than their scheduled one, in frame order.

        A tick is late when, the watchdog not tripped, it held the previous command although a
        schedule was in use: the `miss` fault suppressed its slot; or a SCHEDULE for its seq
        arrived after the tick; or one arrived in time but its slot was overwritten (by seq +
        256) before the tick; or none ever came while ticks before and after it applied slots.
        All of this within one schedule epoch (`frames[i]["epoch"]`): ticks before the first or
        after the last applied slot of an epoch are not late for lack of a SCHEDULE (nothing was
        scheduled there). With several STARTs, ticks of all runs are listed (see `frames`).
        """
        with self._lock:
            late = set(self._late)
            by_epoch: dict[int, list[int]] = {}
            for i, f in enumerate(self.frames):
                if f["slot"]:
                    by_epoch.setdefault(f["epoch"], []).append(i)
            for idx in by_epoch.values():
                for i in range(idx[0] + 1, idx[-1]):
                    f = self.frames[i]
                    if not f["slot"] and not f["flags"] & FLAG_WATCHDOG:
                        late.add(i)
            return [self.frames[i]["tick"] for i in sorted(late)]

    # --- device thread ---

    def _main(self) -> None:
        try:
            while not self._stop.is_set():
                self._read(0.001)
                now = time.monotonic()
                with self._lock:
                    self._resume(now)
                    self._step(now)
                self._flush()
                if self._disconnect_now:
                    self.disconnected = True
                    self._close_fds()
                    return
        except Exception as e:  # reported by close()
            self.error = e

    def _read(self, timeout: float) -> None:
        try:
            ready, _, _ = select.select([self._master], [], [], timeout)
            if not ready:
                return
            data = os.read(self._master, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no slave side open (cannot happen while we hold ours)
            time.sleep(timeout)
            return
        arrival = time.monotonic()
        for type_, payload in self._decoder.feed(data):
            self._pending.append((arrival, type_, payload))

    def _flush(self) -> None:
        now = time.monotonic()
        with self._lock:
            if self._stall_until is not None and now >= self._stall_until:
                self._release_held()
            if not self._out:
                return
            try:
                n = os.write(self._master, self._out[:65536])
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                n = len(self._out)  # nobody can read it: as lost on the link
            del self._out[:n]

    def _emit(self, frame: bytes) -> None:
        buf = self._held if self._stall_until is not None else self._out
        if len(buf) + len(frame) > self._MAX_PENDING:
            self.overflow_bytes += len(frame)
        else:
            buf += frame

    def _release_held(self) -> None:
        self._stall_until = None
        self._out += self._held
        self._held.clear()

    def _resume(self, now: float) -> None:
        """A microcontroller never falls behind; this process does when the operating system
        pauses it. More than `_PAUSE` behind the wall clock, the device's wall-clock
        references move on by the rest, so its ticks, clock, watchdog and faults stand still
        instead of all falling due at once afterwards."""
        if not self.streaming:
            return
        gap = now - self._tick_wall(self._tick) - _PAUSE
        if gap <= 0:
            return
        self.paused.append(gap)
        self._start_wall += gap
        self._wd_last += gap
        if self._clock_ref is not None:
            self._clock_ref = (self._clock_ref[0] + gap, self._clock_ref[1])
        if self._stall_until is not None:
            self._stall_until += gap

    def _tick_wall(self, k: int) -> float:
        return self._start_wall + k / (self.rate * self.speed)

    def _step(self, now: float) -> None:
        """Process the commands that arrived and the ticks that fell due, in wall-time order."""
        while not self._disconnect_now:
            tw = self._tick_wall(self._tick) if self.streaming else math.inf
            if self._pending and self._pending[0][0] <= tw:
                self._command_in(*self._pending.popleft())
            elif tw <= now:
                self._do_tick(tw)
            else:
                break

    def _clear_schedule(self) -> None:
        self._ring = [(None, 0)] * 256
        self._epoch += 1
        self._epoch_seq_frame = {}
        self._scheduled = set()

    def _device_us(self, wall: float) -> int:
        if self._clock_ref is None:
            return self.t_us0
        w, us = self._clock_ref
        return us + round((wall - w) * self.speed * 1e6)

    def _command_in(self, arrival: float, type_: int, payload: bytes) -> None:
        self.commands.append((type_, payload))
        self._wd_last = arrival  # every valid command restarts the watchdog's timer
        if type_ == GET_INFO:
            if not self.no_info:
                c = self.counts
                info = Info(PROTOCOL_VERSION, self.rate, c, c, self.limit_mv, self.supply_mv,
                            self.pwm_top)
                self._emit(encode_info(info))
        elif type_ == START:
            us = self._device_us(arrival)
            self._clock_ref = (arrival, us)
            self._clock_base = (0, us)
            self.started = self.streaming = True
            self._run += 1
            self._tick = 0
            self._next_seq = 0
            self._start_wall = arrival
            self._command = 0
            self._tripped = False
            self._clear_schedule()
        elif type_ == STOP:
            if self.streaming:
                self._clock_ref = (arrival, self._device_us(arrival))
            self.streaming = False
            self._command = 0
            self._tripped = False
            self._clear_schedule()
            # Between runs the motor stops and the pendulum settles hanging.
            self._w1 = self._w2 = 0.0
            self._q2 = self._off2
        elif type_ == SET_VOLTAGE:
            (self._command,) = struct.unpack("<h", payload)
            self._clear_schedule()
        elif type_ == SCHEDULE:
            mv, seq = struct.unpack("<hH", payload)
            self._ring[seq & 0xFF] = (seq, mv)
            if not self._check_late_schedule(seq):
                self._scheduled.add(seq)

    def _check_late_schedule(self, seq: int) -> bool:
        """Whether seq is one this epoch already passed; if it held then, that tick was late."""
        i = self._epoch_seq_frame.get(seq)
        if i is None or not self.frames:
            return False
        if (self.frames[-1]["seq"] - seq) & 0xFFFF >= 0x8000:
            return False  # seq is ahead of the device: for a tick 65536 later
        f = self.frames[i]
        if not f["slot"] and not f["flags"] & FLAG_WATCHDOG:
            self._late.add(i)
        return True

    def _reboot(self, k: int, tw: float) -> None:
        self.reboots.append(k)
        self._next_seq = 0
        self._clock_base = (k, 1000)
        self._command = 0
        self._tripped = False
        self._wd_last = tw
        self._clear_schedule()
        self._off1, self._off2 = self._q1, self._q2

    def _do_tick(self, tw: float) -> None:
        k = self._tick
        if k == self._disconnect_tick:
            self._disconnect_now = True
            self.streaming = False
            return
        if k == self._restart_tick:
            self._reboot(k, tw)
        if self._stall is not None and k == self._stall[0]:
            self._stall_until = tw + self._stall[1]
        if self._stall_until is not None and tw >= self._stall_until:
            self._release_held()

        if k == self.repeat_seq_at and k > 0:
            self._next_seq -= 1
        seq = self._next_seq & 0xFFFF
        self._next_seq += 1

        if not self._tripped and tw - self._wd_last > self.watchdog:
            self._tripped = True
            self.watchdog_tripped_at = k
        slot_seq, slot_mv = self._ring[seq & 0xFF]
        slot = missed = False
        if slot_seq == seq:
            if k in self.miss:
                missed = True
            else:
                self._command = slot_mv
                slot = True
        if self._tripped:
            mv, flags = 0, FLAG_WATCHDOG
        else:
            mv, clipped = quantise(self._command, self.limit_mv, self.supply_mv, self.pwm_top)
            flags = FLAG_CLIPPED if clipped else 0

        scale = self.counts / (2 * math.pi)
        enc1 = round((self._q1 - self._off1) * scale) & 0xFFFF
        enc2 = round((self._q2 - self._off2) * scale) & 0xFFFF
        base_tick, base_us = self._clock_base
        t_us = (base_us + round((k - base_tick) * 1e6 / self.rate)) & 0xFFFFFFFF
        self._clock_ref = (tw, base_us + round((k - base_tick) * 1e6 / self.rate))

        lost = self._lose is not None and self._lose[0] <= k < self._lose[1]
        if not lost:
            self._emit(encode_telemetry(Telemetry(seq, t_us, enc1, enc2, mv, flags)))
        self.frames.append(
            {"run": self._run, "tick": k, "seq": seq, "t_us": t_us, "enc1": enc1, "enc2": enc2,
             "mv": mv, "flags": flags, "lost": lost, "cmd": self._command, "slot": slot,
             "epoch": self._epoch}
        )
        i = len(self.frames) - 1
        self._epoch_seq_frame[seq] = i
        stale = seq in self._scheduled and not slot  # scheduled in time, then overwritten
        self._scheduled.discard(seq)
        if (missed or stale) and not self._tripped:
            self._late.add(i)

        self._integrate(mv / 1000.0)
        self._tick = k + 1

    def _integrate(self, v: float) -> None:
        """Advance the model one tick under the held voltage (semi-implicit Euler sub-steps)."""
        h = 1.0 / (self.rate * _SUBSTEPS)
        q1, w1, q2, w2 = self._q1, self._w1, self._q2, self._w2
        for _ in range(_SUBSTEPS):
            a1 = (_K * v - w1) / _TAU
            a2 = -_W0_SQ * math.sin(q2) - _DAMP * w2 - _COUPLE * a1 * math.cos(q2)
            w1 += h * a1
            w2 += h * a2
            q1 += h * w1
            q2 += h * w2
        self._q1, self._w1, self._q2, self._w2 = q1, w1, q2, w2


# --- the rig in a process of its own --------------------------------------------------------------

_PUBLIC = ("frames", "commands", "watchdog_tripped_at", "late_ticks", "started", "streaming",
           "reboots", "disconnected", "bad_frames", "discarded", "overflow_bytes", "paused",
           "port")


class RigProcess:
    """`FakeRig(**options)` run in a child process, as a rig's microcontroller runs beside the
    host: in the host's process its thread shares the interpreter lock with the recorder's
    stream loop, and any other busy Python thread there then makes ticks late (a recording at
    5x with one spinning thread: 174 late ticks in 4 s). Same use (`with RigProcess(...) as rig:`),
    the same recorded attributes, read over a pipe while it runs and kept after `close()`."""

    def __init__(self, **options: object):
        import multiprocessing

        # spawn: a fresh interpreter (forking a process that holds JAX's threads is unsafe)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, options), name="FakeRig",
                                 daemon=True)
        self._final: dict | None = None

    def start(self) -> RigProcess:
        self._proc.start()
        status, value = self._conn.recv()
        if status == "error":
            self._proc.join(timeout=5)
            raise value
        self.port = value
        return self

    def close(self) -> None:
        if self._final is not None:
            return
        self._conn.send(("close", None))
        error, self._final = self._conn.recv()
        self._proc.join(timeout=5)
        if error is not None:
            raise RuntimeError("the fake rig's device thread failed") from error

    def __enter__(self) -> RigProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getattr__(self, name: str) -> object:
        if name not in _PUBLIC:
            raise AttributeError(name)
        if self._final is not None:
            return self._final[name]
        self._conn.send(("get", name))
        return self._conn.recv()


def _snapshot(rig: FakeRig, name: str) -> object:
    value = getattr(rig, name)
    return type(value)(value) if isinstance(value, list | dict | set) else value


def _serve(conn, options: dict) -> None:
    """The child of `RigProcess`: run the rig and answer the parent until it closes us."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the host's to handle
    try:
        rig = FakeRig(**options).start()
    except Exception as e:  # noqa: BLE001 -- bad options: the parent raises it
        conn.send(("error", e))
        return
    conn.send(("port", rig.port))
    while True:
        try:
            kind, name = conn.recv()
        except EOFError:  # the parent is gone
            kind = "close"
        if kind == "get":
            conn.send(_snapshot(rig, name))
            continue
        error = None
        try:
            rig.close()
        except RuntimeError as e:
            error = e.__cause__
        try:
            conn.send((error, {n: _snapshot(rig, n) for n in _PUBLIC}))
        except (BrokenPipeError, EOFError):
            pass
        return
