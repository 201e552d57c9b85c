"""The recorder against a fake rig written from docs/protocol.md alone (`fake_rig.py`), one
test per point of the issue "Recorder: what it reports must be true, on every exit path", and
per mismatch between the document and the firmware (the firmware's own side is tested through
its Python port, `test_firmware_port.py`).

Each run is a few seconds of device time at 2-10x the wall clock; the fake rig runs in a
process of its own (`RigProcess`, as a rig's microcontroller runs beside the host) and records
what it really did (`rig.frames`), so every count the host reports is compared with the
truth."""

from __future__ import annotations

import os
import re
import signal
import threading
import time

import numpy as np
import pytest
from scipy.signal import chirp

import sysid_jax as sj
from fake_rig import RigProcess, quantise
from helpers import pausing_progress, spinning_thread
from sysid_jax._rig.record import RecordError, RecordInterrupted, record
from sysid_jax.cli import main

pytestmark = pytest.mark.statistical  # real-time runs on a pseudo-terminal


def alternating(t):
    """+-2 V alternating every tick: every late tick shows (the previous value differs)."""
    return 2.0 * (-1.0) ** np.round(np.asarray(t) * 1000)


def rows(path):
    return [ln for ln in path.read_text().splitlines() if ln and ln[0] not in "#t"]


def applied(rig):
    return [f for f in rig.frames if not f["lost"]]


# ------------------------------------------------------------------------- 1. the chirp


def test_1_a_chirp_is_recorded_as_one_sweep(tmp_path):
    out = tmp_path / "chirp.csv"
    with RigProcess(speed=5.0, pwm_top=0) as rig:
        rep = record(rig.port, 4.0, out, excitation="chirp")
    assert rep.completed and rep.late == 0
    tr = sj.read_trajectory(out)
    t = np.asarray(tr.t)
    want = 2.0 * chirp(t, 0.2, 4.0, 5.0)
    np.testing.assert_allclose(np.asarray(tr.v), want, atol=5e-4 + 1e-9)


@pytest.mark.slow  # a stress check under load (see test_hardware.py's twin)
def test_1_a_busy_host_process_makes_no_tick_late(tmp_path):
    # A spinning Python thread in the host's process competes for the host's interpreter lock
    # only: with the rig as a thread of the host, this run had 35 late ticks (174 over 4 s).
    with spinning_thread(), RigProcess(speed=5.0, pwm_top=0) as rig:
        rep = record(rig.port, 2.0, tmp_path / "busy.csv", excitation="chirp")
    assert rep.completed and rep.late == 0 and rig.late_ticks == []
    assert len(rig.frames) >= rep.frames == 2001


@pytest.mark.parametrize("who", ["device", "machine"])
def test_1_a_paused_rig_process_makes_no_tick_late(tmp_path, who):
    # The operating system pauses processes on a loaded machine; a microcontroller never
    # pauses. Over a pause of the fake rig's process (0.2 s, four times the schedule's 50 ms
    # of wall time at 5x), alone or with the host's, its clocks stand still, so no tick is late;
    # when its ticks all fell due after the pause instead, they were.
    with RigProcess(speed=5.0, pwm_top=0) as rig:
        rep = record(rig.port, 3.0, tmp_path / "paused.csv", excitation="chirp",
                     progress=pausing_progress(rig._proc.pid, who))
    assert rep.completed and rep.late == 0 and rig.late_ticks == [], rep.summary()
    assert rig.watchdog_tripped_at is None and max(rig.paused) >= 0.15, rig.paused


# ------------------------------------------------- 2. lateness, with the PWM's resolution


def test_2_pwm_rounding_is_not_lateness_and_real_misses_are_counted(tmp_path):
    miss = [300, 777, 1200, 1800, 2222, 2900]
    with RigProcess(speed=3.0, miss=miss) as rig:  # 12 V / 255: 47 mV steps
        rep = record(rig.port, 3.0, tmp_path / "q.csv", excitation=alternating)
    v = np.asarray(sj.read_trajectory(tmp_path / "q.csv").v)
    assert np.all(np.abs(np.abs(v) - 1.976) < 1e-9)  # 2 V is applied as 42 steps: 1.976 V
    assert rep.late == len(miss) == len(rig.late_ticks)


# --------------------------------------------------- 3. ticks from the sequence numbers


def test_3_a_repeated_sequence_number_is_one_skipped_frame_not_a_late_run(tmp_path):
    with RigProcess(speed=3.0, repeat_seq_at=1000, miss=[500, 2000]) as rig:
        rep = record(rig.port, 3.0, tmp_path / "r.csv", excitation=alternating)
    assert rep.out_of_order == 1
    assert rep.late == 2


# ---------------------------------------------------------------- 4. a device restart


def test_4_a_device_restart_exits_1_and_says_the_samples_are_kept(tmp_path, capsys):
    out = tmp_path / "restart.csv"
    with RigProcess(speed=5.0, restart_at=2.5) as rig:
        code = main(["record", "--port", rig.port, "--seconds", "5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "restarted" in err
    n = len(rows(out))
    assert 2400 <= n <= 2501 and f"the {n} samples received so far are in {out}" in err


# ------------------------------------------- 5. a final report on every exit path, exact


def _last_progress(err: str) -> int:
    return int(re.findall(r"(\d+) samples  ", err)[-1])


@pytest.fixture
def ctrl_c():
    """SIGINT as a terminal delivers it: Python's handler (a background job, a CI runner's
    say, starts with SIGINT ignored, and the recorder keeps that choice)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def _record_interrupted(rig, out, after: float = 1.2) -> int:
    """`sysid-jax record` of 20 s on `rig`, with a Ctrl-C `after` seconds in; its status."""
    timer = threading.Timer(after, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        return main(["record", "--port", rig.port, "--seconds", "20", "--out", str(out)])
    finally:
        timer.cancel()


def test_5_an_interrupt_prints_the_final_report_and_the_last_line_is_the_file(tmp_path,
                                                                                capsys, ctrl_c):
    out = tmp_path / "int.csv"
    with RigProcess(speed=2.0) as rig:
        code = _record_interrupted(rig, out)
        deadline = time.monotonic() + 3
        while rig.streaming and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not rig.streaming  # STOP arrived
    err = capsys.readouterr().err
    n = len(rows(out))
    assert code == 130 and n > 500
    assert _last_progress(err) == n
    assert f"{n} samples over" in err and "late ticks" in err
    assert f"the {n} samples received so far are in {out}" in err


def test_5_an_interrupt_whose_exception_is_lost_still_stops(tmp_path, capsys, monkeypatch,
                                                            ctrl_c):
    # A KeyboardInterrupt raised inside a garbage-collection callback (JAX installs one) is
    # printed and dropped by Python. Here the handler only notes the Ctrl-C, as if its
    # exception were dropped: the stream loop must still stop, and the exit be the
    # interrupt's.
    from sysid_jax._rig import record as rec

    monkeypatch.setattr(rec._CtrlC, "_handle", lambda self, signum, frame: setattr(  # noqa: SLF001
        self, "hit", True))
    out = tmp_path / "lost.csv"
    with RigProcess(speed=2.0) as rig:
        code = _record_interrupted(rig, out)
    err = capsys.readouterr().err
    n = len(rows(out))
    assert code == 130 and 500 < n < 5000
    assert f"the {n} samples received so far are in {out}" in err
    # ... and the handler before the recording is back afterwards.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_5_a_background_job_keeps_sigint_ignored(tmp_path):
    # Started with SIGINT ignored (`nohup ... &`), the recorder does not take it over.
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with RigProcess(speed=10.0) as rig:
            timer = threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT))
            timer.start()
            try:
                rep = record(rig.port, 1.0, tmp_path / "bg.csv")
            finally:
                timer.cancel()
        assert rep.completed and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)


def test_5_an_error_prints_the_final_report(tmp_path, capsys):
    out = tmp_path / "dis.csv"
    with RigProcess(speed=5.0, disconnect=1.5) as rig:
        code = main(["record", "--port", rig.port, "--seconds", "5", "--out", str(out)])
    err = capsys.readouterr().err
    n = len(rows(out))
    assert code == 1 and 1000 < n <= 1501
    assert _last_progress(err) == n and f"{n} samples over" in err and "dropped" in err


def test_5_the_library_raises_with_the_report(tmp_path):
    def stop(rep):
        if rep.seconds > 0.5:
            raise KeyboardInterrupt

    with RigProcess(speed=3.0) as rig, pytest.raises(RecordInterrupted) as info:
        record(rig.port, 10.0, tmp_path / "i.csv", progress=stop)
    assert info.value.report.frames == len(rows(tmp_path / "i.csv"))
    with RigProcess(speed=3.0, disconnect=1.0) as rig, pytest.raises(RecordError) as info:
        record(rig.port, 10.0, tmp_path / "e.csv")
    assert info.value.report.frames == len(rows(tmp_path / "e.csv"))


# ------------------------------------------------ 6. no claim of a file that does not exist


def test_6_no_info_reply_writes_no_file_and_says_so(tmp_path, capsys):
    out = tmp_path / "none.csv"
    with RigProcess(no_info=True) as rig:
        assert main(["record", "--port", rig.port, "--seconds", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "no INFO reply" in err and "no file was written" in err
    assert "samples received so far" not in err and not out.exists()


def test_6_a_bad_port_writes_no_file_and_says_so(tmp_path, capsys):
    out = tmp_path / "none.csv"
    assert main(["record", "--port", str(tmp_path / "ttyNONE"), "--seconds", "1", "--out",
                 str(out)]) == 1
    err = capsys.readouterr().err
    assert "cannot open serial port" in err and "no file was written" in err
    assert not out.exists()


# ------------------------------------------------------ 7. the device's limit is reported


def test_7_frames_limited_by_the_device_are_in_the_summary(tmp_path, capsys):
    out = tmp_path / "lim.csv"
    with RigProcess(speed=5.0, limit_mv=1000, pwm_top=0) as rig:
        assert main(["record", "--port", rig.port, "--seconds", "2", "--out", str(out)]) == 0
    flagged = sum(1 for f in applied(rig) if f["flags"] & 1 and f["tick"] <= 2000)
    assert flagged > 100
    assert f"{flagged} frames limited by the device" in capsys.readouterr().out


# --------------------------------------- 8. a delivery stall does not trip the watchdog


def test_8_a_usb_stall_of_300_ms_does_not_trip_the_watchdog(tmp_path):
    with RigProcess(speed=1.0, stall=(0.8, 0.3)) as rig:
        rep = record(rig.port, 1.6, tmp_path / "s.csv")
    assert rep.completed and rep.watchdog == 0 and rig.watchdog_tripped_at is None
    # The schedule reaches at most 255 ticks past the last frame received, so the last ~45 ms
    # of a 300 ms stall hold the last command: late, and reported as such (the fake rig counts
    # every tick without its command; the host those whose applied value differs).
    assert 0 < rep.late <= len(rig.late_ticks) <= 300 - 255 + 30


# --------------------------------------------------------------- 9. --stall-timeout


def test_9_stall_timeout_is_a_flag(tmp_path, capsys):
    out = tmp_path / "st.csv"
    with RigProcess(speed=2.0, stall=(0.5, 2.0)) as rig:
        code = main(["record", "--port", rig.port, "--seconds", "1.5", "--out", str(out),
                     "--stall-timeout", "1"])
    err = capsys.readouterr().err
    assert code == 1 and "for 1 s" in err and "--stall-timeout" in err
    again = tmp_path / "st_again.csv"  # a recording is never written over
    with RigProcess(speed=2.0, stall=(0.5, 2.0)) as rig:
        code = main(["record", "--port", rig.port, "--seconds", "1.5", "--out", str(again),
                     "--stall-timeout", "4"])
    assert code == 0 and len(rows(again)) == 1501


# ---------------------------------------------------------------------- 10. gaps


def test_10_a_gap_is_marked_and_read_trajectory_warns_or_splits(tmp_path):
    out = tmp_path / "gap.csv"
    with RigProcess(speed=5.0, lose=(1.0, 1.5)) as rig:
        rep = record(rig.port, 4.0, out)
    lost = sum(1 for f in rig.frames if f["lost"] and f["tick"] <= 4000)
    assert rep.gaps == 1 and rep.dropped == lost
    marks = [ln for ln in out.read_text().splitlines() if ln.startswith("# sysid_jax gap:")]
    assert len(marks) == 1 and f"lost={lost}" in marks[0]
    with pytest.warns(UserWarning, match=r"0\.999-2\.500 s"):
        sj.read_trajectory(out)
    first, second = sj.read_trajectory(out, gaps="split")
    assert float(first.t[-1]) == pytest.approx(0.999) and float(second.t[0]) == pytest.approx(2.5)


# ------------------------------------------------------- the document against the firmware


def test_start_resets_seq_so_the_first_tick_is_scheduled(tmp_path):
    # START sets seq 0 and clears the schedule (doc); the host schedules tick 0 on before the
    # first frame arrives, so even the first row carries the excitation.
    out = tmp_path / "st.csv"
    with RigProcess(speed=3.0, pwm_top=0) as rig:
        rig_run = record(rig.port, 1.0, out, excitation=alternating)
    assert rig_run.late == 0
    assert [f["seq"] for f in applied(rig)[:3]] == [0, 1, 2]
    v = np.asarray(sj.read_trajectory(out).v)
    np.testing.assert_allclose(v, alternating(np.arange(1001) / 1000))


def test_the_last_words_zero_a_streaming_motor(tmp_path):
    # SET_VOLTAGE clears the schedule (doc): the final SET 0 alone zeroes the motor, though
    # commands were scheduled 250 ticks ahead; STOP then ends the stream.
    with RigProcess(speed=2.0) as rig:
        record(rig.port, 1.0, tmp_path / "z.csv", excitation=lambda t: np.full_like(t, 3.0))
        deadline = time.monotonic() + 3
        while rig.streaming and time.monotonic() < deadline:
            time.sleep(0.02)
    kinds = [k for k, _ in rig.commands]
    assert kinds[-2:] == [0x56, 0x53]  # SET_VOLTAGE 0, STOP
    assert rig.commands[-2][1] == b"\x00\x00"


def test_a_stalled_host_trips_the_latched_watchdog_and_the_recording_stops(tmp_path, capsys):
    def stall(rep):  # the host itself stalls for 0.5 s once (GC, a frozen terminal)
        if rep.seconds > 0.5 and not stall.done:
            stall.done = True
            time.sleep(0.5)

    stall.done = False
    out = tmp_path / "wd.csv"
    with RigProcess(speed=1.0) as rig, pytest.raises(RecordError, match="watchdog tripped"):
        record(rig.port, 3.0, out, progress=stall)
    tripped = rig.watchdog_tripped_at
    assert tripped is not None
    # Latched: every frame after the trip is 0 V and flagged, though commands resumed.
    after = [f for f in rig.frames if f["tick"] >= tripped and f["run"] == 0]
    assert after and all(f["mv"] == 0 and f["flags"] & 2 for f in after)
    assert rows(out)  # the samples before are kept


def test_the_doc_quantisation_is_what_the_host_expects():
    from sysid_jax._rig.protocol import Info

    info = Info(2, 1000, 2048, 2048, 10000, 12000, 255)
    for mv in range(-11000, 11001, 13):
        assert info.applied(mv) == quantise(mv, 10000, 12000, 255)[0]
