"""The reference firmware, ported line by line to Python (`tests/firmware_port.py`), behaves as
docs/protocol.md says, and the document, the sketch and the host agree on every number."""

from __future__ import annotations

import inspect
import re
import struct
from pathlib import Path

import pytest

import firmware_port as F

ROOT = Path(__file__).resolve().parents[1]
SKETCH = (ROOT / "examples" / "firmware" / "furuta_sysid.ino").read_text()
DOC = (ROOT / "docs" / "protocol.md").read_text()


def frame(kind: int, payload: bytes = b"") -> bytes:
    """A frame as docs/protocol.md "Framing" defines it (CRC written here from the doc's
    parameters, table-free)."""
    body = bytes([kind, len(payload)]) + payload
    return b"\xa5\x5a" + body + struct.pack("<H", F.crc16(body))


def schedule(mv: int, seq: int) -> bytes:
    return frame(F.T_SCHEDULE, struct.pack("<hH", mv, seq))


def set_voltage(mv: int) -> bytes:
    return frame(F.T_SET, struct.pack("<h", mv))


def resolution(mv: int) -> int:
    """docs/protocol.md "The output's resolution", for the sketch's limit, supply and top."""
    m = max(-F.LIMIT_MV, min(F.LIMIT_MV, mv))
    duty = abs(m) * F.PWM_TOP // F.SUPPLY_MV
    a = duty * F.SUPPLY_MV // F.PWM_TOP
    return -a if m < 0 else a


def started() -> F.Firmware:
    fw = F.Firmware()
    fw.poll_serial(frame(F.T_START))
    return fw


def run(fw: F.Firmware, ticks: int) -> list[tuple[int, int, int]]:
    out = []
    for _ in range(ticks):
        fw.micros += 1000
        out.append(fw.loop_tick())
    return out


# ------------------------------------------------------------------ the port is the sketch's


@pytest.mark.parametrize("name", ["RATE_HZ", "COUNTS1", "COUNTS2", "LIMIT_MV", "SUPPLY_MV",
                                  "PWM_TOP", "WATCHDOG_US"])
def test_the_port_has_the_sketchs_constants(name):
    m = re.search(rf"\b{name}\s*=\s*(\d+)", SKETCH)
    assert m, f"{name} not in the sketch"
    assert int(m.group(1)) == getattr(F, name)


@pytest.mark.parametrize("c_name", ["crc16", "expectedLength", "clearSchedule", "handle", "drop",
                                    "parse", "pollSerial", "applyVoltage", "sendFrame", "loop"])
def test_every_ported_function_is_in_the_sketch(c_name):
    assert re.search(rf"\b\w+\s+{c_name}\s*\(", SKETCH), c_name


def test_the_doc_and_the_sketch_state_the_same_numbers():
    assert f"{F.WATCHDOG_US // 1000} ms" in DOC
    assert "256-slot ring" in DOC and "int16_t qmv[256]" in SKETCH
    assert f"supply {F.SUPPLY_MV} and top {F.PWM_TOP}" in " ".join(DOC.split())
    assert "version (2)" in DOC and "uint8_t info[13] = {2," in SKETCH
    assert "INFO, 13 bytes" in DOC


def test_the_doc_states_one_lead_and_it_is_the_hosts():
    from sysid_jax._rig.record import MAX_LEAD, record

    lead = inspect.signature(record).parameters["lead"].default
    assert f"record(lead={lead})" in DOC
    assert "about 50" not in DOC
    assert f"{MAX_LEAD} ticks beyond the last tick it received" in " ".join(DOC.split())


# ------------------------------------------------------------------- parsing (doc: "Parsing")


def test_a_frame_starting_inside_a_bad_one_is_found():
    # A SET header whose payload and CRC bytes are the start of a START frame: the SET's CRC
    # fails, and the parser must find the START one byte after the SET's sync.
    fw = F.Firmware()
    start = frame(F.T_START)
    fw.poll_serial(b"\xa5\x5a" + bytes([F.T_SET, 2]) + start)
    assert fw.streaming


def test_a_bad_length_costs_only_its_own_bytes():
    fw = F.Firmware()
    fw.poll_serial(b"\xa5\x5a" + bytes([F.T_SCHEDULE, 7]) + frame(F.T_START))
    assert fw.streaming


def test_garbage_and_split_frames_never_break_the_parser():
    fw = F.Firmware()
    data = b"\x00\xa5\xa5\x5a\xff" + frame(F.T_START) + b"\xa5" + schedule(1500, 0)
    for b in data:  # one byte at a time, as the UART delivers them
        fw.poll_serial(bytes([b]))
    assert fw.streaming and fw.qseq[0] == 0 and fw.qmv[0] == 1500


def test_an_unknown_type_with_a_long_length_does_not_wait_for_it():
    fw = F.Firmware()
    fw.poll_serial(b"\xa5\x5a\x99\xff" + frame(F.T_START))
    assert fw.streaming


# ------------------------------------------------------------------------- the commands


def test_start_resets_the_sequence_number_and_the_schedule():
    fw = started()
    fw.poll_serial(schedule(2000, 3))
    run(fw, 2)
    fw.poll_serial(frame(F.T_START))
    ticks = run(fw, 5)
    assert [s for s, _, _ in ticks] == [0, 1, 2, 3, 4]
    assert all(mv == 0 for _, mv, _ in ticks)  # the slot for seq 3 was cleared


def test_a_scheduled_slot_applies_at_its_tick_and_holds():
    fw = started()
    fw.poll_serial(schedule(2000, 2) + schedule(-3000, 4))
    ticks = run(fw, 6)
    assert [mv for _, mv, _ in ticks] == [0, 0, resolution(2000), resolution(2000),
                                          resolution(-3000), resolution(-3000)]


def test_set_voltage_clears_the_schedule_so_a_final_set_zero_stops_the_motor():
    fw = started()
    fw.poll_serial(b"".join(schedule(3000, k) for k in range(10)))
    run(fw, 3)
    fw.poll_serial(set_voltage(0))
    ticks = run(fw, 5)
    assert all(mv == 0 for _, mv, _ in ticks), ticks


def test_not_streaming_applies_zero_volts_whatever_the_command():
    fw = F.Firmware()
    fw.poll_serial(set_voltage(4000))
    assert run(fw, 3) == [None] * 3 and fw.pwm == (0, 0)
    fw.poll_serial(frame(F.T_START))  # START sets the command to 0 V
    assert [mv for _, mv, _ in run(fw, 2)] == [0, 0]


def test_stop_zeroes_and_clears():
    fw = started()
    fw.poll_serial(set_voltage(3000))
    run(fw, 2)
    fw.poll_serial(frame(F.T_STOP))
    assert run(fw, 2) == [None, None] and fw.pwm == (0, 0)
    assert fw.cmd_mv == 0 and all(fw.qseq[i] != i for i in range(256))


@pytest.mark.parametrize("mv", [0, 1, 47, 48, 95, 1000, -1000, 4999, -7777, 10000, 12000,
                                -20000])
def test_the_applied_voltage_is_the_docs_resolution(mv):
    fw = started()
    fw.poll_serial(set_voltage(mv))
    (_, applied, flags), = run(fw, 1)
    assert applied == resolution(mv)
    assert bool(flags & 1) == (abs(mv) > F.LIMIT_MV)


def test_the_host_predicts_the_devices_resolution():
    from sysid_jax._rig.protocol import Info

    info = Info(2, F.RATE_HZ, F.COUNTS1, F.COUNTS2, F.LIMIT_MV, F.SUPPLY_MV, F.PWM_TOP)
    for mv in range(-12000, 12001, 37):
        assert info.applied(mv) == resolution(mv)


# -------------------------------------------------------------------------- the watchdog


def test_the_watchdog_trips_after_its_timeout_and_stays_latched():
    fw = started()
    fw.poll_serial(set_voltage(2000))
    ticks = run(fw, 249)  # 249 ms: within the timeout
    assert all(f == 0 for _, _, f in ticks)
    ticks = run(fw, 3)
    assert ticks[-1][1:] == (0, 2)  # tripped: 0 V, flag bit 1
    fw.poll_serial(set_voltage(2000) + schedule(2500, fw.seq + 1))  # commands resume
    ticks = run(fw, 20)
    assert all(mv == 0 and f & 2 for _, mv, f in ticks), "the watchdog must stay latched"
    fw.poll_serial(frame(F.T_START))  # cleared only by START (or STOP)
    fw.poll_serial(set_voltage(2000))
    assert run(fw, 1)[0][1:] == (resolution(2000), 0)


def test_every_valid_command_feeds_the_watchdog():
    fw = started()
    for k in range(10):  # a command every 200 ms for 2 s: never trips
        fw.poll_serial(frame(F.T_GET_INFO) if k % 2 else schedule(1000, fw.seq + 5))
        assert all(f & 2 == 0 for _, _, f in run(fw, 200))
