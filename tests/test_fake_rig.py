"""The fake rig itself (tests/fake_rig.py), checked with its own encoder and decoder.

The fake rig stands in for the hardware in the recorder's tests, so it must do what
docs/protocol.md says before it can judge the host: framing and resynchronisation, INFO, the
schedule, the output's resolution, SET_VOLTAGE clearing the schedule, the latching watchdog, and
its faults. A few seconds of wall time in all.
"""

from __future__ import annotations

import binascii
import random
import time
from collections.abc import Callable

import pytest
import serial

import fake_rig as fr
from fake_rig import FakeRig


def _open(rig: FakeRig) -> serial.Serial:
    return serial.Serial(rig.port, 1_000_000, timeout=0.02)


def _read(
    ser: serial.Serial,
    dec: fr.FrameDecoder,
    until: Callable[[list[tuple[int, bytes]]], bool],
    timeout: float = 3.0,
    every: Callable[[], None] | None = None,
) -> list[tuple[int, bytes]]:
    """Frames read until `until(frames)` holds; `every()` runs between reads (to feed the dog)."""
    out: list[tuple[int, bytes]] = []
    t_end = time.monotonic() + timeout
    while not until(out):
        assert time.monotonic() < t_end, "timed out waiting for the rig"
        out += dec.feed(ser.read(4096))
        if every is not None:
            every()
    return out


def _telemetry(frames: list[tuple[int, bytes]]) -> list[fr.Telemetry]:
    return [fr.decode_telemetry(p) for t, p in frames if t == fr.TELEMETRY]


def _past(seq: int) -> Callable[[list[tuple[int, bytes]]], bool]:
    return lambda frames: any(t.seq >= seq for t in _telemetry(frames))


# --- framing -------------------------------------------------------------------------------------


def test_crc_check_value_and_reference():
    assert fr.crc16(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value
    rng = random.Random(0)
    for n in (0, 1, 5, 17, 300):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert fr.crc16(data) == binascii.crc_hqx(data, 0xFFFF)


def test_frame_layout():
    frame = fr.cmd_schedule(-2, 0x1234)
    assert frame[:4] == b"\xa5\x5a\x51\x04"
    assert frame[4:8] == b"\xfe\xff\x34\x12"
    assert int.from_bytes(frame[8:], "little") == fr.crc16(frame[2:8])
    t = fr.Telemetry(65535, 0xFFFFFFFF, 1, 2, -3, 2)
    frame = fr.encode_telemetry(t)
    assert len(frame) == 19
    assert fr.FrameDecoder().feed(frame) == [(fr.TELEMETRY, frame[4:17])]
    assert fr.decode_telemetry(frame[4:17]) == t


def test_decoder_byte_by_byte_and_resync():
    frames = [fr.encode_telemetry(fr.Telemetry(i, 1000 * i, i, i, -i, 0)) for i in range(20)]
    data = bytearray(b"\x00\xa5garbage\xa5" + b"".join(frames))
    dec = fr.FrameDecoder()
    got = [f for b in data for f in dec.feed(bytes([b]))]
    assert [fr.decode_telemetry(p).seq for _, p in got] == list(range(20))
    assert dec.discarded == 10 and dec.bad_frames == 0

    # One corrupted byte costs only the frame it touches.
    start = 10 + 5 * 19
    data[start + 7] ^= 0x40
    dec = fr.FrameDecoder()
    got = dec.feed(bytes(data))
    assert [fr.decode_telemetry(p).seq for _, p in got] == [i for i in range(20) if i != 5]
    assert dec.bad_frames == 1


def test_decoder_finds_a_frame_inside_a_bad_one():
    inner = fr.encode_info(fr.Info(2, 1000, 2048, 2048, 10000, 12000, 255))
    # A header claiming a 13-byte TELEMETRY, whose 19 bytes would end inside the INFO frame that
    # starts at its 8th byte; before it, an unknown type and a known type with a wrong length.
    bad = fr.SYNC + bytes([fr.TELEMETRY, 13]) + b"\x00\x01\x02"
    wrong_length = fr.SYNC + bytes([fr.START, 3])
    unknown = fr.SYNC + bytes([0x00, 0])
    after = fr.cmd_start()
    dec = fr.FrameDecoder()
    got = dec.feed(unknown + wrong_length + bad + inner + after)
    assert got == [(fr.INFO, inner[4:17]), (fr.START, b"")]
    assert dec.bad_frames == 3
    # The device side's parser does not know the device's own types.
    assert fr.FrameDecoder(fr.HOST_LENGTHS).feed(inner + after) == [(fr.START, b"")]


def test_quantise():
    assert fr.quantise(1000, 10000, 12000, 255) == (988, False)
    assert fr.quantise(-3000, 10000, 12000, 255) == (-2964, False)
    assert fr.quantise(12000, 10000, 12000, 255) == (9976, True)
    assert fr.quantise(-20000, 10000, 12000, 0) == (-10000, True)
    assert fr.quantise(1234, 10000, 12000, 0) == (1234, False)
    assert fr.quantise(30, 10000, 12000, 255) == (0, False)  # below one step


# --- the device ----------------------------------------------------------------------------------


def test_info():
    with FakeRig(rate=500, counts=4096, limit_mv=6000, supply_mv=9000, pwm_top=0) as rig:
        with _open(rig) as ser:
            ser.write(fr.cmd_get_info())
            got = _read(ser, fr.FrameDecoder(), lambda f: bool(f), timeout=2)
    assert got[0][0] == fr.INFO and len(got[0][1]) == 13
    assert fr.decode_info(got[0][1]) == fr.Info(2, 500, 4096, 4096, 6000, 9000, 0)
    assert rig.commands == [(fr.GET_INFO, b"")] and not rig.started


def test_no_info_fault():
    with FakeRig(no_info=True) as rig, _open(rig) as ser:
        ser.write(fr.cmd_get_info())
        time.sleep(0.3)
        assert ser.read(4096) == b""
        assert rig.commands == [(fr.GET_INFO, b"")]


def test_schedule_quantised_telemetry():
    values = {seq: [1000, -3000, 12000, 30][(seq // 10) % 4] for seq in range(100, 180)}
    with FakeRig(rate=1000) as rig, _open(rig) as ser:
        ser.write(fr.cmd_start() + b"".join(fr.cmd_schedule(v, s) for s, v in values.items()))
        tel = _telemetry(_read(ser, fr.FrameDecoder(), _past(220)))
        ser.write(fr.cmd_stop())
    expect = {1000: (988, 0), -3000: (-2964, 0), 12000: (9976, 1), 30: (0, 0)}
    assert [t.seq for t in tel] == list(range(len(tel)))
    assert all((b.t_us - a.t_us) % 2**32 == 1000 for a, b in zip(tel, tel[1:]))
    assert tel[0].t_us == 0xFFFFFFFF - 2_000_000 and tel[0].enc1 == 0 and tel[0].enc2 == 0
    held = (0, 0)
    for t in tel:
        if t.seq in values:
            held = expect[values[t.seq]]
        assert (t.mv, t.flags) == held, t
    assert held == expect[values[179]]  # the last command is held after the schedule ends
    # The arm turned under the positive voltage, and the rig recorded what it sent.
    assert tel[-1].enc1 != 0
    sent = [(f["seq"], f["t_us"], f["mv"], f["flags"]) for f in rig.frames[: len(tel)]]
    assert sent == [(t.seq, t.t_us, t.mv, t.flags) for t in tel]
    assert rig.started and rig.late_ticks == [] and rig.watchdog_tripped_at is None


def test_set_voltage_clears_schedule_and_start_resets():
    with FakeRig(speed=2.0) as rig, _open(rig) as ser:
        dec = fr.FrameDecoder()
        ser.write(fr.cmd_set_voltage(4000))  # kept while stopped, but START zeroes the command
        ser.write(fr.cmd_start() + b"".join(fr.cmd_schedule(2000, s) for s in range(150, 250)))
        first = _telemetry(_read(ser, dec, _past(50)))
        ser.write(fr.cmd_set_voltage(500))
        tel = _telemetry(_read(ser, dec, _past(300)))
        # START again: seq from 0, the schedule left from before cleared.
        ser.write(fr.cmd_schedule(-1000, 20) + fr.cmd_start())
        again = _telemetry(_read(ser, dec, lambda f: any(t.seq >= 40 for t in _telemetry(f))))
        again = [t for t in again if t.seq <= 40]
        ser.write(fr.cmd_stop())
    assert all(t.mv == 0 for t in first)
    # 500 mV at steps of 12000/255 mV: duty 10, 470 mV; no 2000 mV slot ever applied.
    assert {t.mv for t in tel} <= {0, 470} and tel[-1].mv == 470
    assert all(t.mv == 470 for t in tel if t.seq >= 150)
    assert [t.seq for t in again][:1] == [0] and all(t.mv == 0 for t in again)
    assert rig.late_ticks == []


def test_watchdog_trips_and_latches_until_start():
    with FakeRig(watchdog=0.1, speed=2.0) as rig, _open(rig) as ser:
        dec = fr.FrameDecoder()
        ser.write(fr.cmd_start() + fr.cmd_set_voltage(3000))
        tel = _telemetry(_read(ser, dec, _past(600)))  # 0.3 s wall of silence
        tripped = rig.watchdog_tripped_at
        # Commands resume: the watchdog stays latched.
        last = [0.0]

        def feed() -> None:
            if time.monotonic() - last[0] > 0.01:
                ser.write(fr.cmd_set_voltage(3000))
                last[0] = time.monotonic()

        tel_after = _telemetry(_read(ser, dec, _past(1000), every=feed))
        ser.write(fr.cmd_start() + fr.cmd_set_voltage(3000))
        restarted = _telemetry(_read(ser, dec, lambda f: any(
            t.seq >= 100 and t.flags == 0 for t in _telemetry(f)), every=feed))
        ser.write(fr.cmd_stop())
    # 0.1 s wall at speed 2 is 200 ticks, give or take the thread's scheduling.
    assert tripped is not None and 190 <= tripped <= 215
    for t in tel:
        before = t.seq < tripped
        assert (t.mv, t.flags) == ((2964, 0) if before else (0, 2))  # SET_VOLTAGE: from tick 0
    assert tel_after and all((t.mv, t.flags) == (0, 2) for t in tel_after if t.seq > tripped)
    new = [t for t in restarted if t.flags == 0]
    assert new[0].seq == 0 and new[-1].mv == 2964
    assert rig.watchdog_tripped_at == tripped


def test_faults_miss_repeat_lose_restart():
    values = {s: 100 * (s % 50) for s in range(50, 700)}
    rig = FakeRig(speed=2.0, pwm_top=0, miss=(120,), repeat_seq_at=300, lose=(0.4, 0.01),
                  restart_at=0.5)
    got: list[fr.Telemetry] = []
    with rig, _open(rig) as ser:
        ser.write(fr.cmd_start())
        dec, scheduled = fr.FrameDecoder(), 50
        t_end = time.monotonic() + 5
        while len(got) < 580:
            assert time.monotonic() < t_end, "timed out waiting for the rig"
            got += _telemetry(dec.feed(ser.read(4096)))
            # Like the host: 200 ticks ahead of the last tick received, never past the ring.
            last = got[-1].seq if got else 0
            ahead = [s for s in range(scheduled, min(last + 200, 700))]
            ser.write(b"".join(fr.cmd_schedule(values[s], s) for s in ahead))
            scheduled = max(scheduled, last + 200)
        ser.write(fr.cmd_stop())
    frames = rig.frames
    by_tick = {f["tick"]: f for f in frames}
    assert by_tick[120]["mv"] == values[119] and by_tick[121]["mv"] == values[121]
    assert by_tick[300]["seq"] == 299 and by_tick[301]["seq"] == 300
    assert by_tick[300]["mv"] == values[299] and by_tick[301]["mv"] == values[300]
    assert [f["tick"] for f in frames if f["lost"]] == list(range(400, 410))
    assert rig.reboots == [500]
    assert by_tick[500]["seq"] == 0 and by_tick[500]["t_us"] == 1000 and by_tick[500]["mv"] == 0
    assert by_tick[499]["t_us"] == (0xFFFFFFFF - 2_000_000 + 499_000) & 0xFFFFFFFF
    assert rig.late_ticks == [120]
    # What the host received: every frame not lost, in order.
    sent = [f["seq"] for f in frames if not f["lost"]]
    assert [t.seq for t in got] == sent[: len(got)]


def test_late_ticks_late_stale_and_missing_slots():
    with FakeRig(speed=2.0) as rig, _open(rig) as ser:
        dec = fr.FrameDecoder()
        # Seq 260 never scheduled (a hole), and seq 250's slot overwritten by 506 (stale).
        batch = b"".join(fr.cmd_schedule(1000, s) for s in range(200, 300) if s != 260)
        ser.write(fr.cmd_start() + batch + fr.cmd_schedule(-1000, 506))
        _read(ser, dec, _past(100))
        # Too late for the ticks already past.
        ser.write(b"".join(fr.cmd_schedule(2000, s) for s in range(60, 200)))
        _read(ser, dec, _past(320))
        ser.write(fr.cmd_stop())
    f = rig.frames
    first = min(s for s in range(60, 200) if f[s]["slot"])  # the first one in time
    assert 100 <= first < 200 and f[first]["mv"] == 1976 and f[first - 1]["mv"] == 0
    assert rig.late_ticks == [*range(60, first), 250, 260]
    assert f[250]["mv"] == f[260]["mv"] == 988 and not f[250]["slot"] and not f[260]["slot"]


def test_stall_delivers_late_and_disconnect():
    rig = FakeRig(speed=1.0, watchdog=0.25, stall=(0.1, 0.4), disconnect=0.8)
    with rig, _open(rig) as ser:
        ser.write(fr.cmd_start())
        dec = fr.FrameDecoder()
        arrivals: list[tuple[float, int]] = []
        last = [0.0]
        with pytest.raises(serial.SerialException):
            t_end = time.monotonic() + 3
            while time.monotonic() < t_end:
                for t in _telemetry(dec.feed(ser.read(4096))):
                    arrivals.append((time.monotonic(), t.seq))
                if time.monotonic() - last[0] > 0.01:  # the host feeds the watchdog
                    ser.write(fr.cmd_set_voltage(1000))
                    last[0] = time.monotonic()
    assert rig.disconnected and rig.watchdog_tripped_at is None
    seqs = [s for _, s in arrivals]
    assert seqs == list(range(len(seqs))) and 700 <= len(seqs) <= 800
    # Nothing came for the 0.4 s of the stall, then its ~400 frames at once.
    gaps = [(b[0] - a[0], b[1]) for a, b in zip(arrivals, arrivals[1:])]
    longest, seq_after = max(gaps)
    assert 0.3 < longest < 0.6 and 95 <= seq_after <= 110
    burst = [s for t, s in arrivals if t - arrivals[seq_after][0] < 0.02]
    assert len(burst) > 300
