"""A line-by-line Python port of the reference firmware's command parser, schedule, watchdog
and output stage (`examples/firmware/furuta_sysid.ino`), for `tests/test_firmware_port.py`,
which checks it against the rules of docs/protocol.md.

Each function has the name of the sketch's, and each statement follows the sketch's in order
(C integer arithmetic written out: `//` towards zero for the non-negative operands it has,
16-bit wrap by `& 0xFFFF`). `test_firmware_port.py` also checks that the constants here are the
sketch's, so a change of the sketch without this port fails a test. Hardware (pins, interrupts,
the serial port) is replaced by `Firmware.incoming` (bytes the host sent), `Firmware.sent`
(frames the device wrote) and `Firmware.micros`.
"""

from __future__ import annotations

# The sketch's constants (checked against the .ino by a test).
RATE_HZ = 1000
COUNTS1 = COUNTS2 = 2048
LIMIT_MV = 10000
SUPPLY_MV = 12000
PWM_TOP = 255
WATCHDOG_US = 250000

T_TELEMETRY, T_INFO, T_SET, T_SCHEDULE = 0x54, 0x49, 0x56, 0x51
T_START, T_STOP, T_GET_INFO = 0x47, 0x53, 0x3F


def crc16(p: bytes) -> int:
    """`crc16`: CRC-16/CCITT-FALSE, bit by bit as the sketch computes it."""
    c = 0xFFFF
    for b in p:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
            c &= 0xFFFF
    return c


def expected_length(kind: int) -> int:
    """`expectedLength`."""
    return {T_SET: 2, T_SCHEDULE: 4, T_START: 0, T_STOP: 0, T_GET_INFO: 0}.get(kind, 0xFF)


class Firmware:
    """The sketch's globals and functions. Feed bytes with `poll_serial`, run ticks with
    `loop_tick` (the body of `loop()` after its deadline check)."""

    def __init__(self) -> None:
        self.rx = bytearray()  # uint8_t rx[10]; uint8_t rxn
        self.streaming = False
        self.tripped = False
        self.cmd_mv = 0
        self.last_cmd_us = 0
        self.seq = 0
        self.qmv = [0] * 256
        self.qseq = [0] * 256
        self.micros = 0
        self.incoming = bytearray()
        self.sent: list[tuple[int, bytes]] = []  # (type, payload) of every frame sent
        self.pwm = (0, 0)  # (direction pin, duty) last written
        self.clear_schedule()  # setup()

    # ---- command parser
    def clear_schedule(self) -> None:
        """`clearSchedule`."""
        for i in range(256):
            self.qseq[i] = (i + 1) & 0xFFFF

    def handle(self, kind: int, p: bytes) -> None:
        """`handle`."""
        self.last_cmd_us = self.micros
        if kind == T_SET:
            self.cmd_mv = int.from_bytes(p[0:2], "little", signed=True)
            self.clear_schedule()
        elif kind == T_SCHEDULE:
            s = p[2] | (p[3] << 8)
            self.qmv[s & 0xFF] = int.from_bytes(p[0:2], "little", signed=True)
            self.qseq[s & 0xFF] = s
        elif kind == T_START:
            self.seq = 0
            self.cmd_mv = 0
            self.tripped = False
            self.clear_schedule()
            self.streaming = True
        elif kind == T_STOP:
            self.streaming = False
            self.cmd_mv = 0
            self.tripped = False
            self.clear_schedule()
        elif kind == T_GET_INFO:
            info = bytes([2, RATE_HZ & 0xFF, RATE_HZ >> 8, COUNTS1 & 0xFF, COUNTS1 >> 8,
                          COUNTS2 & 0xFF, COUNTS2 >> 8, LIMIT_MV & 0xFF, LIMIT_MV >> 8,
                          SUPPLY_MV & 0xFF, SUPPLY_MV >> 8, PWM_TOP & 0xFF, PWM_TOP >> 8])
            self.send_frame(T_INFO, info)

    def drop(self, k: int) -> None:
        """`drop`."""
        del self.rx[:k]

    def parse(self) -> None:
        """`parse`."""
        rx = self.rx
        while True:
            if len(rx) < 1:
                return
            if rx[0] != 0xA5:
                self.drop(1)
                continue
            if len(rx) < 2:
                return
            if rx[1] != 0x5A:
                self.drop(1)
                continue
            if len(rx) < 4:
                return
            n = expected_length(rx[2])
            if n == 0xFF or n != rx[3]:
                self.drop(1)
                continue
            if len(rx) < 6 + n:
                return
            c = rx[4 + n] | (rx[5 + n] << 8)
            if c != crc16(bytes(rx[2:4 + n])):
                self.drop(1)
                continue
            self.handle(rx[2], bytes(rx[4:4 + n]))
            self.drop(6 + n)

    def poll_serial(self, data: bytes = b"") -> None:
        """`pollSerial`, with `data` appended to what is available."""
        self.incoming += data
        while self.incoming:
            self.rx.append(self.incoming.pop(0))
            assert len(self.rx) <= 10, "rx[10] overflowed"
            self.parse()

    # ---- output and loop
    def send_frame(self, kind: int, payload: bytes) -> None:
        """`sendFrame` (the CRC is the sketch's; the test decodes the frames)."""
        self.sent.append((kind, payload))

    def apply_voltage(self, mv: int, flags: list[int]) -> int:
        """`applyVoltage`; `flags` is a one-element list (the sketch's `uint8_t *`)."""
        if mv > LIMIT_MV:
            mv = LIMIT_MV
            flags[0] |= 1
        if mv < -LIMIT_MV:
            mv = -LIMIT_MV
            flags[0] |= 1
        duty = (abs(mv) * PWM_TOP // SUPPLY_MV) & 0xFF
        self.pwm = (int(mv < 0), duty)
        applied = duty * SUPPLY_MV // PWM_TOP
        return -applied if mv < 0 else applied

    def loop_tick(self) -> tuple[int, int, int] | None:
        """One tick of `loop()` at `micros`: (seq, applied mV, flags) of its telemetry, or
        None when not streaming."""
        now = self.micros
        flags = [0]
        if self.qseq[self.seq & 0xFF] == self.seq:
            self.cmd_mv = self.qmv[self.seq & 0xFF]
        mv = self.cmd_mv
        if self.streaming and ((now - self.last_cmd_us) & 0xFFFFFFFF) > WATCHDOG_US:
            self.tripped = True
        if self.tripped:
            mv = 0
            flags[0] |= 2
        if not self.streaming:
            mv = 0
        applied = self.apply_voltage(mv, flags)
        if not self.streaming:
            return None
        out = (self.seq, applied, flags[0])
        self.send_frame(T_TELEMETRY, self.seq.to_bytes(2, "little"))
        self.seq = (self.seq + 1) & 0xFFFF
        return out
