"""The serial wire protocol (see docs/protocol.md): frames, a resynchronising parser, unwrapping.

Pure Python and NumPy (no JAX), shared by the hardware reader, the simulated device and tests.
Frames are `0xA5 0x5A | type | length | payload | CRC-16/CCITT-FALSE`, integers little-endian.
`FrameParser.feed` never raises on any byte content (bad bytes are skipped and counted);
`ProtocolError` is raised only by `Unwrapper`, for a stream it cannot continue.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import no_type_check

SYNC = b"\xa5\x5a"
PROTOCOL_VERSION = 2
BAUD = 1_000_000

TELEMETRY = 0x54  # 'T'
INFO = 0x49  # 'I'
SET_VOLTAGE = 0x56  # 'V'
SCHEDULE = 0x51  # 'Q': a voltage for the tick with a given sequence number
START = 0x47  # 'G'
STOP = 0x53  # 'S'
GET_INFO = 0x3F  # '?'

_TELEMETRY = struct.Struct("<HIHHhB")
_INFO = struct.Struct("<BHHHHHH")
LENGTHS = {TELEMETRY: _TELEMETRY.size, INFO: _INFO.size, SET_VOLTAGE: 2, SCHEDULE: 4, START: 0,
           STOP: 0, GET_INFO: 0}
MAX_FRAME = 6 + max(LENGTHS.values())

#: A frame whose sequence number is at most this far behind the last kept one is stale (a
#: duplicate, or overtaken in a buffer) and skipped; further back, the device restarted.
STALE = 256

FLAG_LIMITED = 1  # the device clipped the command to its own limit
FLAG_WATCHDOG = 2  # no command for the watchdog period: the output was forced to zero


class ProtocolError(ValueError):
    """The telemetry stream cannot be continued (the device restarted or time ran backwards)."""


def _crc_table() -> tuple[int, ...]:
    table = []
    for b in range(256):
        c = b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


_CRC = _crc_table()


@no_type_check  # the real-time path: no per-call checks
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF): detects every burst of up to 16 bits."""
    c = 0xFFFF
    for b in data:
        c = ((c << 8) & 0xFFFF) ^ _CRC[((c >> 8) ^ b) & 0xFF]
    return c


@no_type_check  # the real-time path: no per-call checks
def encode(kind: int, payload: bytes = b"") -> bytes:
    """One frame of type `kind` around `payload`."""
    if LENGTHS.get(kind) != len(payload):
        raise ValueError(f"frame type {kind:#x} needs a payload of {LENGTHS.get(kind)} bytes, "
                         f"got {len(payload)}.")
    body = bytes([kind, len(payload)]) + payload
    return SYNC + body + struct.pack("<H", crc16(body))


@dataclass(frozen=True)
@no_type_check  # the real-time path: no per-call checks
class Telemetry:
    """One telemetry sample as sent: raw, wrapping counters."""

    seq: int  # u16, +1 per loop tick (wraps)
    t_us: int  # u32 device clock [us] (wraps every 71.6 min)
    enc1: int  # u16 arm encoder count (wraps)
    enc2: int  # u16 pendulum encoder count (wraps)
    mv: int  # i16 voltage actually applied [mV]
    flags: int = 0

    def encode(self) -> bytes:
        return encode(TELEMETRY, _TELEMETRY.pack(self.seq, self.t_us, self.enc1, self.enc2,
                                                 self.mv, self.flags))


@dataclass(frozen=True)
@no_type_check  # the real-time path: no per-call checks
class Info:
    """The device's INFO reply: protocol version, loop rate [Hz], counts per revolution of
    the arm and pendulum encoders, its voltage limit [mV], and its output's resolution
    (`supply_mv` / `pwm_top` per duty step; `pwm_top` 0: every mV exactly)."""

    version: int
    rate_hz: int
    counts1: int
    counts2: int
    limit_mv: int
    supply_mv: int = 0
    pwm_top: int = 0

    def encode(self) -> bytes:
        return encode(INFO, _INFO.pack(self.version, self.rate_hz, self.counts1, self.counts2,
                                       self.limit_mv, self.supply_mv, self.pwm_top))

    def applied(self, mv: int) -> int:
        """The mV the device applies for a command of `mv`: its limit, then its output's
        resolution (integer divisions towards zero, as docs/protocol.md states)."""
        m = max(-self.limit_mv, min(self.limit_mv, int(mv)))
        if not self.pwm_top or not self.supply_mv:
            return m
        duty = abs(m) * self.pwm_top // self.supply_mv
        a = duty * self.supply_mv // self.pwm_top
        return -a if m < 0 else a


@no_type_check  # the real-time path: no per-call checks
def millivolts(volts: float) -> int:
    return int(round(max(-32.767, min(32.767, float(volts))) * 1000))


@no_type_check  # the real-time path: no per-call checks
def set_voltage(volts: float) -> bytes:
    """A SET_VOLTAGE command (rounded to mV, clipped to the i16 range)."""
    return encode(SET_VOLTAGE, struct.pack("<h", millivolts(volts)))


@no_type_check  # the real-time path: no per-call checks
def schedule(volts: float, seq: int) -> bytes:
    """A SCHEDULE command: `volts` for the tick whose telemetry will carry `seq`."""
    return encode(SCHEDULE, struct.pack("<hH", millivolts(volts), seq & 0xFFFF))


@dataclass
@no_type_check  # the real-time path: no per-call checks
class FrameParser:
    """Incremental frame parser: `feed(bytes)` returns the frames completed by those bytes.

    Resynchronises on the sync word after any bad frame, so one corrupted byte costs at most the
    frames it touches. Counters: `corrupted` (sync found but bad length/type/CRC), `skipped`
    (bytes discarded while searching for sync).
    """

    accept: frozenset = frozenset(LENGTHS)
    corrupted: int = 0
    skipped: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes) -> list[Telemetry | Info | tuple[int, bytes]]:
        self._buf += bytes(data)
        out = []
        buf = self._buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self.skipped += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                self.skipped += i
                del buf[:i]
            if len(buf) < 4:
                break
            kind, n = buf[2], buf[3]
            if kind not in self.accept or LENGTHS[kind] != n:
                self.corrupted += 1
                self.skipped += 1
                del buf[:1]  # search for the next sync after this one
                continue
            if len(buf) < 6 + n:
                break
            body = bytes(buf[2 : 4 + n])
            if struct.unpack_from("<H", buf, 4 + n)[0] != crc16(body):
                self.corrupted += 1
                self.skipped += 1
                del buf[:1]
                continue
            del buf[: 6 + n]
            payload = body[2:]
            if kind == TELEMETRY:
                out.append(Telemetry(*_TELEMETRY.unpack(payload)))
            elif kind == INFO:
                out.append(Info(*_INFO.unpack(payload)))
            else:
                out.append((kind, payload))
        return out


@dataclass
@no_type_check  # the real-time path: no per-call checks
class Unwrapper:
    """Turns wrapping telemetry counters into continuous time [s], counts and volts.

    Sequence gaps are counted as `dropped` (the samples are lost, never interpolated); a frame
    whose sequence number is not ahead of the last one but at most `STALE` behind (a duplicate
    or stale frame) is skipped and counted as `out_of_order`; one further behind, or a clock
    that stands still or goes back, means the device restarted (`ProtocolError`). The encoder
    delta between two kept frames must be below half the counter range (32768 counts: 16
    revolutions at 2048 counts/rev) and the clock delta below half of 2^32 us, which a gap of
    under 35 min guarantees for any real rig.
    """

    dropped: int = 0
    out_of_order: int = 0
    lost: int = 0  # frames lost just before the last one pushed (0: none)
    tick: int = 0  # the last kept frame's sequence number counted from the first (unwrapped)
    _last: Telemetry | None = None
    _t: int = 0
    _e1: int = 0
    _e2: int = 0

    def push(self, f: Telemetry) -> tuple[float, int, int, float] | None:
        """(t [s] from the first frame, arm counts, pendulum counts, applied V) or None; then
        `tick` is the frame's tick (its seq counted from the first frame's) and `lost` the
        frames lost just before it."""
        if self._last is None:
            self._last = f
            self.tick = self.lost = 0
            return 0.0, 0, 0, f.mv / 1000
        ds = (f.seq - self._last.seq) & 0xFFFF
        if ds == 0 or ds >= 0x8000:
            if (self._last.seq - f.seq) & 0xFFFF > STALE:
                # Not a duplicate or a frame overtaken in a buffer: the count started again.
                raise ProtocolError(
                    f"the sequence number fell back from {self._last.seq} to {f.seq}: the "
                    "device restarted; start a new recording.")
            self.out_of_order += 1
            return None
        dt = (f.t_us - self._last.t_us) & 0xFFFFFFFF
        if dt == 0 or dt >= 0x80000000:
            raise ProtocolError(
                f"the device clock went backwards or stood still (seq {self._last.seq} -> "
                f"{f.seq}, t_us {self._last.t_us} -> {f.t_us}): the device restarted; start "
                "a new recording."
            )
        self.dropped += ds - 1
        self.lost = ds - 1
        self.tick += ds
        wrap = lambda a, b: ((a - b + 0x8000) & 0xFFFF) - 0x8000  # noqa: E731
        self._t += dt
        self._e1 += wrap(f.enc1, self._last.enc1)
        self._e2 += wrap(f.enc2, self._last.enc2)
        self._last = f
        return self._t * 1e-6, self._e1, self._e2, f.mv / 1000
