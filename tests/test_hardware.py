"""End to end over a real pseudo-terminal: simulated rig -> pyserial recorder -> file -> fit."""

import importlib
import math
import re
import subprocess
import sys
import time

import numpy as np
import pytest

import sysid_jax as sj
from helpers import QSTEP, pausing_progress, rel_err, spinning_thread
from sysid_jax._model.model import accelerations as model_accelerations
from sysid_jax._rig import protocol as P
from sysid_jax._rig.record import RecordError, record
from sysid_jax._rig.simdevice import SimDevice, accelerations, rk4_step

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="needs os.openpty")


def test_simdevice_physics_is_model_accelerations():
    p = sj.qube_servo2()
    theta = [float(x) for x in p.to_vector()]
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, qd, v = rng.uniform(-3, 3, 2), rng.uniform(-20, 20, 2), rng.uniform(-5, 5)
        ref = np.asarray(model_accelerations(p, q, qd, v))
        np.testing.assert_allclose(accelerations(theta, q[1], qd[0], qd[1], v), ref, rtol=1e-12)


def test_hardware_module_does_not_import_jax():
    code = "import sys, sysid_jax._rig.record, sysid_jax._rig.protocol; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.fixture(scope="module")
def clean_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "clean.csv"
    # 2.5x real time: 10 s in 4 s. Commands are scheduled per tick, 0.25 s ahead, so the input
    # is the excitation sampled at every tick unless the host stalls for 100 ms of wall time
    # (stalls of 25 ms at 10x happened on a loaded machine, and once at 5x four late ticks
    # came with a worst energy-fit error of 3.2e-3, over this test's 2e-3).
    with SimDevice(speed=2.5) as dev:
        report = record(dev.port, 10.0, path)
        sent = list(dev.sent)
    return path, report, sent


@pytest.mark.statistical
def test_recording_is_exact(clean_recording):
    path, report, sent = clean_recording
    assert report.completed and report.frames == 10001 and report.seconds == pytest.approx(10.0)
    assert report.dropped == report.corrupted == report.out_of_order == 0
    tr = sj.read_trajectory(path)
    assert tr.convention == sj.Convention(pendulum_zero="down") and tr.hold == "zoh"
    # Replaying the device's physics with the recorded voltage gives back every recorded count
    # exactly: the wraps (sequence, clock, arm counter), the unwrapping and the file lose and
    # shift nothing (one wrong sample would be off by many counts).
    theta = [float(x) for x in sj.qube_servo2().to_vector()]
    y, ys = (0.0, math.pi, 0.0, 0.0), []
    for u in np.asarray(tr.v):
        ys.append(y)
        y = rk4_step(theta, rk4_step(theta, y, u, 5e-4), u, 5e-4)
    ys = np.array(ys)
    replay = np.stack([np.round(ys[:, 0] / QSTEP), np.round((ys[:, 1] - math.pi) / QSTEP)], 1)
    counts = np.asarray(tr.q) / QSTEP
    np.testing.assert_allclose(counts, replay, rtol=0, atol=1e-9)
    # And that physics is the model's: diffrax agrees to 1e-5..1e-4 counts over 2 s (later,
    # swings over the top amplify the difference of the two integrators exponentially).
    exact = np.asarray(sj.simulate(sj.qube_servo2(), tr.t[:2001], tr.v[:2001]).q)
    assert np.abs(ys[:2001, :2] - exact).max() < 1e-2 * QSTEP  # seen: 1e-5..1e-4 counts
    assert len(sent) >= 10001  # every recorded frame was sent; the device may run on past 10 s
    assert np.allclose(np.diff(np.asarray(tr.t)), 1e-3, atol=1e-9)


@pytest.mark.statistical
def test_energy_fit_recovers_parameters(clean_recording):
    path, _, _ = clean_recording
    tr = sj.read_trajectory(path)
    true = sj.qube_servo2().to_vector()
    fit = sj.fit_energy(tr, velocity=sj.choose_velocity(tr))  # as `sysid-jax fit` does
    err = np.abs(rel_err(fit.theta, true))
    std = np.sqrt(np.diagonal(np.asarray(fit.solution.covariance))) / np.asarray(true)
    late = clean_recording[1].late
    # The foundation tolerance at 2048 counts/rev, 1 kHz, for the five parameters that are not
    # noise-limited. The pendulum damping is (tests/test_energy.py's quantised-accuracy test:
    # its spread over encoder offsets is the fit's own std, ~0.09 %, so 0.2 % is ~2.2 sigma; a
    # recording here once gave 0.207 %): it is held to 4 of its standard deviations.
    assert err[:5].max() <= 2e-3, (err, late, fit.velocity)
    assert err[5] <= 4 * std[5], (err[5], std[5], late, fit.velocity)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("sysid_jax._estimate.shooting") is None,
                    reason="no shooting fit")
def test_shooting_fit_recovers_parameters(clean_recording):
    from sysid_jax._estimate.shooting import fit_shooting

    path, _, _ = clean_recording
    tr = sj.read_trajectory(path)
    fit = fit_shooting(tr)
    err = np.abs(rel_err(fit.params.to_vector(), sj.qube_servo2().to_vector())).max()
    assert err <= 2e-3, err


@pytest.mark.statistical
def test_faults_keep_valid_frames_report_and_exit_on_disconnect(tmp_path):
    path = tmp_path / "faults.csv"
    with SimDevice(speed=10.0, corrupt=0.01, drop=(3.0, 0.1), disconnect=7.0, seed=1) as dev:
        with pytest.raises(RecordError, match="lost the serial link") as info:
            record(dev.port, 10.0, path)
        sent = list(dev.sent)
    assert re.search(r"t = 6\.99\d s", str(info.value))
    tr = sj.read_trajectory(path)  # the file on disk loads
    t = np.asarray(tr.t)
    # Every intact frame sent before the disconnect is on disk, none other: rebuild the
    # expected samples from what the device wrote.
    u = P.Unwrapper()
    expect = [s for s in (u.push(f) for f in sent) if s is not None]
    assert len(expect) == len(t) and len(t) > 6500
    np.testing.assert_allclose(t, [s[0] for s in expect], atol=1e-6)
    q = np.asarray(tr.q)
    np.testing.assert_array_equal(np.round(q / QSTEP).astype(int),
                                  [[s[1], s[2]] for s in expect])
    # The drop burst (100 frames) and the ~1 % corrupted frames are skipped and reported.
    gaps = np.diff(t)
    assert gaps.max() == pytest.approx(0.101, abs=1e-6)
    n_corrupt = 7000 - 100 - len(t)  # frames sent in [0, 7) minus those kept and dropped
    assert 40 < n_corrupt < 110
    assert info.value.__cause__ is not None


@pytest.mark.statistical
def test_fault_report_counts(tmp_path):
    path = tmp_path / "f.csv"
    with SimDevice(speed=10.0, corrupt=0.01, drop=(1.0, 0.05), seed=2) as dev:
        rep = record(dev.port, 3.0, path)
    assert rep.completed
    assert rep.dropped >= 50 and 10 < rep.corrupted < 60
    assert rep.dropped == 3001 - rep.frames  # every missing sample is accounted for
    assert "dropped" in rep.summary() and "late ticks" in rep.summary()
    # Each run of lost frames is marked in the file before the row after it.
    marks = [ln for ln in path.read_text().splitlines() if ln.startswith("# sysid_jax gap:")]
    assert len(marks) == rep.gaps >= 2
    assert sum(int(m.rsplit("lost=", 1)[1]) for m in marks) == rep.dropped


@pytest.mark.statistical
def test_ctrl_c_leaves_file_and_zeroes_motor(tmp_path):
    path = tmp_path / "int.csv"
    calls = []

    def progress(rep):
        calls.append(rep.frames)
        if rep.seconds > 1.0:
            raise KeyboardInterrupt

    with SimDevice(speed=5.0) as dev:
        with pytest.raises(KeyboardInterrupt):
            record(dev.port, 10.0, path, progress=progress)
        # The last commands arrive: 0 V and STOP (the device thread may be slow to read them
        # on a loaded machine, so wait for them rather than for a fixed time).
        deadline = time.perf_counter() + 5.0
        while (dev.command != 0.0 or dev.streaming) and time.perf_counter() < deadline:
            time.sleep(0.05)
        assert dev.command == 0.0 and not dev.streaming
    tr = sj.read_trajectory(path)
    assert tr.n_samples >= calls[-1] > 900


def test_record_validation(tmp_path):
    with pytest.raises(RecordError, match="cannot open serial port"):
        record(tmp_path / "no-such-port", 1.0, tmp_path / "x.csv")
    with pytest.raises(ValueError, match="`limit`"):
        record("unused", 1.0, tmp_path / "x.csv", limit=0)
    with pytest.raises(ValueError, match="excitation must be one of"):
        record("unused", 1.0, tmp_path / "x.csv", excitation="banana")


@pytest.mark.statistical
def test_host_limit_clips_commands(tmp_path):
    path = tmp_path / "lim.csv"
    with SimDevice(speed=10.0) as dev:
        rep = record(dev.port, 2.0, path, limit=1.5)
    v = np.asarray(sj.read_trajectory(path).v)
    assert np.abs(v).max() <= 1.5 and rep.clipped > 0
    assert math.isclose(np.abs(v).max(), 1.5)


@pytest.mark.statistical
def test_cli_record_simulated_and_disconnect(tmp_path, capsys):
    from sysid_jax.cli import main

    out = tmp_path / "cli.csv"
    assert main(["record", "--simulated", "--speed", "10", "--seconds", "1", "--out",
                 str(out)]) == 0
    assert sj.read_trajectory(out).n_samples == 1001
    cut = tmp_path / "cut.csv"  # a recording is never written over
    assert main(["record", "--simulated", "--speed", "10", "--seconds", "5", "--out", str(cut),
                 "--fault", "disconnect=1.5"]) == 1
    err = capsys.readouterr().err
    assert "lost the serial link" in err and "samples received so far" in err
    assert sj.read_trajectory(cut).n_samples == 1500
    none = tmp_path / "none.csv"
    assert main(["record", "--seconds", "1", "--out", str(none)]) == 2  # neither port nor sim
    assert not none.exists()
    assert main(["ports"]) == 0


def test_a_slow_disk_or_a_collection_does_not_stall_the_stream(tmp_path, monkeypatch):
    # The periodic fsync runs beside the stream loop, and the cyclic GC waits for the stream's
    # end: a busy disk (here an fsync of 0.6 s, over the simulated rig's 0.25 s watchdog)
    # trips the watchdog otherwise (a clean-clone CI run tripped it once, from this or from the
    # rig then sharing the host's interpreter lock). The final fsync still happens, in order.
    import gc
    import os
    import time

    real_fsync, syncs, collecting = os.fsync, [], []

    def slow_fsync(fd):
        time.sleep(0.6)
        syncs.append(time.monotonic())
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", slow_fsync)
    path = tmp_path / "slow.csv"
    with SimDevice(speed=1.0) as dev:
        rep = record(dev.port, 2.5, path, progress=lambda r: collecting.append(gc.isenabled()))
    assert rep.completed and rep.watchdog == 0
    assert len(syncs) >= 2  # at least one in the stream, and the last one at close
    # every report during the stream saw the collector off; the last one, after it, on
    assert len(collecting) > 3 and not any(collecting[:-1]) and collecting[-1]
    assert gc.isenabled()
    assert sj.read_trajectory(path).n_samples == rep.frames


# A stress check under load, outside the default run: the spinner slows the host's own loop
# too, and with the other test worker busy on the second core it made 22 late ticks once in a
# clean-clone run (the fake rig's twin of this test); alone it gives 0 on this machine.
@pytest.mark.slow
def test_a_busy_host_process_makes_no_tick_late(tmp_path):
    # The simulated rig runs in a process of its own, as a rig's microcontroller does: a
    # CPU-bound Python thread in the host's process (here one spinning loop) competes for the
    # host's interpreter lock only. With the device as a thread of the host, this recording
    # had 62 late ticks, and a clean-clone CI run had 318 of 10 001 with no spinner.
    with spinning_thread(), SimDevice(speed=5.0) as dev:
        rep = record(dev.port, 3.0, tmp_path / "busy.csv")
    assert rep.completed and rep.frames == 3001
    assert rep.late == rep.watchdog == rep.dropped == 0, rep.summary()
    # The device's process ended when closed, and what it did stays readable.
    assert dev._proc.returncode == 0 and len(dev.applied) >= 3001
    assert [f.seq for f in dev.sent[:3]] == [0, 1, 2]


@pytest.mark.statistical
@pytest.mark.parametrize("who", ["device", "machine"])
def test_a_paused_device_process_makes_no_tick_late(tmp_path, who):
    # A loaded or virtual machine pauses processes now and then; a microcontroller never
    # pauses. The simulated rig's clocks stand still over a pause of its process, so the
    # recording stays the one a real rig gives. Here its process is stopped for 0.2 s (four
    # times the host's schedule of 250 ticks at 5x, 50 ms): alone ("device", the host running
    # on), and with the host ("machine": the host waits in its progress call meanwhile). When
    # the device raced through the missed ticks afterwards instead, these gave 295 and 128
    # late ticks. A clean-clone CI run had 92 of 10 001 at 5x with no pause made on purpose,
    # most likely from the same cause (not reproduced here).
    with SimDevice(speed=5.0) as dev:
        rep = record(dev.port, 3.0, tmp_path / "paused.csv",
                     progress=pausing_progress(dev._proc.pid, who))
        n, seconds = dev.paused
    assert rep.completed and rep.frames == 3001, rep.summary()
    assert rep.late == rep.watchdog == rep.dropped == 0, rep.summary()
    assert n >= 1 and seconds >= 0.15, dev.paused  # the pause less the 20 ms allowed


@pytest.mark.statistical
def test_a_paused_host_makes_late_ticks_and_says_how_long_it_paused(tmp_path):
    # The other side: a host that pauses longer than its schedule's lead (250 ticks, 50 ms of
    # wall time at 5x) while the rig runs on makes ticks late, as on a real rig, and the
    # summary says how long the host's loop paused.
    with SimDevice(speed=5.0) as dev:
        rep = record(dev.port, 3.0, tmp_path / "host.csv", excitation="chirp",
                     progress=pausing_progress(dev._proc.pid, "host"))
    # 0.2 s at 5x is 1000 ticks, of which the host had scheduled at most 255 ahead of the
    # last frame it read, plus those before it catches up afterwards (it reads and sends every
    # 10 ms, 50 ticks at 5x; measured: 837-862 in three runs). A chirp changes every tick, so
    # each late tick shows.
    assert rep.completed and 1000 - 255 - 50 <= rep.late <= 1000 + 100, rep.summary()
    assert rep.longest_pause >= 0.2
    assert re.search(r"late ticks \(the host's loop paused for up to 2\d\d ms\)",
                     rep.summary()), rep.summary()


def test_the_simulated_rig_ignores_a_ctrl_c_meant_for_the_host():
    # A Ctrl-C at the terminal goes to the host's process group; the device's process is in a
    # session of its own and keeps running until the host stops it (the host then still sends
    # 0 V and STOP over a live link).
    import os
    import signal

    with SimDevice() as dev:
        assert os.getpgid(dev._proc.pid) != os.getpgid(0)
        os.kill(dev._proc.pid, signal.SIGINT)
        time.sleep(0.2)
        assert dev._proc.poll() is None and dev.command == 0.0 and not dev.streaming
    assert dev._proc.returncode == 0


def test_a_device_process_that_died_is_an_error_never_an_empty_record():
    dev = SimDevice().start()
    dev._proc.kill()
    dev._proc.wait()
    with pytest.raises(RuntimeError, match="simulated rig"):
        _ = dev.sent
    dev.close()  # never hangs, and what the device did stays an error, not an empty list
    with pytest.raises(RuntimeError, match="simulated rig"):
        _ = dev.applied


def test_a_device_that_keeps_no_record_says_so(tmp_path):
    # The command line's simulated rig keeps no record (about 420 bytes a tick): it streams as
    # any other, and asking for what it sent is an error naming the argument.
    with SimDevice(speed=5.0, keep=False) as dev:
        rep = record(dev.port, 0.5, tmp_path / "k.csv")
        with pytest.raises(RuntimeError, match="keep=True"):
            _ = dev.sent
    assert rep.completed and rep.frames == 501
    with pytest.raises(RuntimeError, match="keep=True"):
        _ = dev.applied
