"""Wire protocol: framing, CRC, resynchronisation and unwrapping (acceptance 3)."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sysid_jax._rig import protocol as P

telemetry = st.builds(
    P.Telemetry,
    seq=st.integers(0, 0xFFFF), t_us=st.integers(0, 0xFFFFFFFF), enc1=st.integers(0, 0xFFFF),
    enc2=st.integers(0, 0xFFFF), mv=st.integers(-32768, 32767), flags=st.integers(0, 255),
)
SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _parse_in_chunks(data: bytes, cuts: list[int]) -> tuple[list, P.FrameParser]:
    parser = P.FrameParser()
    out, last = [], 0
    for c in sorted(set(min(c, len(data)) for c in cuts)) + [len(data)]:
        out += parser.feed(data[last:c])
        last = c
    return out, parser


def test_crc_reference_value():
    assert P.crc16(b"123456789") == 0x29B1  # the CRC-16/CCITT-FALSE check value


def test_roundtrip_and_byte_by_byte():
    frames = [P.Telemetry(i, 1000 * i, i, 2 * i, -i, 0) for i in range(50)]
    data = b"".join(f.encode() for f in frames)
    assert _parse_in_chunks(data, list(range(len(data))))[0] == frames
    info = P.Info(2, 1000, 2048, 2048, 10000, 12000, 255)
    assert P.FrameParser().feed(info.encode()) == [info]
    mv = (-1234).to_bytes(2, "little", signed=True)
    assert P.FrameParser().feed(P.set_voltage(-1.234)) == [(P.SET_VOLTAGE, mv)]


@SETTINGS
@given(st.binary(max_size=4000), st.lists(st.integers(0, 4000), max_size=8))
def test_random_bytes_yield_nothing_and_never_raise(data, cuts):
    out, parser = _parse_in_chunks(data, cuts)
    # A false frame needs the 16-bit sync, a known type with its exact length and the CRC.
    assert out == []
    assert parser.skipped <= len(data)


@SETTINGS
@given(
    st.lists(telemetry, min_size=1, max_size=40),
    st.lists(st.tuples(st.integers(0, 10_000), st.sampled_from(["flip", "drop", "insert", "dup"]),
                       st.binary(min_size=1, max_size=25)), max_size=12),
    st.lists(st.integers(0, 1000), max_size=6),
)
def test_mutated_streams_yield_only_sent_frames(frames, mutations, cuts):
    data = bytearray(b"".join(f.encode() for f in frames))
    for pos, op, junk in mutations:
        pos = pos % (len(data) + 1)
        if op == "flip" and pos < len(data):
            data[pos] ^= junk[0] or 1
        elif op == "drop":
            del data[pos : pos + len(junk)]
        elif op == "insert":
            data[pos:pos] = junk
        elif op == "dup":
            data[pos:pos] = data[pos : pos + len(junk)]
    out, _ = _parse_in_chunks(bytes(data), cuts)
    sent = set(frames)
    assert all(f in sent for f in out)
    if not mutations:
        assert out == frames


def test_unwrapper_handles_counter_and_clock_wrap_and_gaps():
    u = P.Unwrapper()
    seqs = [0xFFFE, 0xFFFF, 0, 3, 3, 2, 4]  # wrap, a gap of 2, a duplicate, a stale frame
    times = [0xFFFFFC18 + 1000 * k for k in (0, 1, 2, 5, 5, 4, 6)]  # clock wraps after 2nd
    enc = [0xFFF0, 0x0010, 0x0100, 0xFFFF, 0xFFFF, 0, 0xFF00]
    out = [u.push(P.Telemetry(s, t & 0xFFFFFFFF, e, (-e) & 0xFFFF, 5, 0))
           for s, t, e in zip(seqs, times, enc, strict=True)]
    kept = [o for o in out if o is not None]
    assert [round(o[0], 6) for o in kept] == [0.0, 0.001, 0.002, 0.005, 0.006]
    assert [o[1] for o in kept] == [0, 32, 272, 15, -240]
    assert [o[2] for o in kept] == [0, -32, -272, -15, 240]
    assert u.dropped == 2 and u.out_of_order == 2


def test_unwrapper_refuses_a_restarted_device():
    u = P.Unwrapper()
    u.push(P.Telemetry(10, 5_000_000, 0, 0, 0))
    with pytest.raises(P.ProtocolError, match="device restarted"):
        u.push(P.Telemetry(11, 5_000_000, 0, 0, 0))


def test_unwrapper_refuses_a_sequence_number_that_starts_again():
    # A reboot resets seq to 0; its clock may look like a jump forwards (from above 2^31 us to
    # a small value), so the sequence number is what shows it. A few frames back is stale.
    u = P.Unwrapper()
    u.push(P.Telemetry(5000, 0x90000000, 0, 0, 0))
    assert u.push(P.Telemetry(5000 - P.STALE, 0x90000000 + 1000, 0, 0, 0)) is None
    with pytest.raises(P.ProtocolError, match="fell back from 5000 to 0"):
        u.push(P.Telemetry(0, 1000, 0, 0, 0))


def test_encode_checks_payload_length():
    with pytest.raises(ValueError, match="needs a payload of 2 bytes"):
        P.encode(P.SET_VOLTAGE, b"\x00")
