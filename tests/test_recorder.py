"""The recorder's host side on the simulated rig and on files: a chirp recorded whole and fitted
(issue "Recorder", acceptance 2), the excitation planned over the record, and gap lines read
back by `read_trajectory`. The fault cases against an independent fake rig are in
`test_recorder_fake_rig.py`."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import chirp

import sysid_jax as sj
from sysid_jax._data import excitation
from sysid_jax._rig.record import _drive

HEADER = "# sysid_jax: pendulum_zero=down hold=zoh arm_sign=1 pendulum_sign=1\nt,q1,q2,v\n"


def test_the_plan_is_the_excitation_over_the_whole_record():
    drive = _drive(10.0, 1.5, 250, "chirp", None)
    plan = drive.plan(10.0, 0.001)
    t = np.arange(10001) / 1000
    want = np.clip(excitation.chirp(t), -1.5, 1.5)
    assert len(plan.mv) == 10001
    np.testing.assert_array_equal(plan.mv, np.round(want * 1000).astype(int))
    assert plan.clipped == int(np.sum(np.abs(excitation.chirp(t)) > 1.5)) > 0
    assert plan.at(10001) == 0 and plan.at(50000) == 0  # after the record: 0 V


@pytest.mark.parametrize("kind", excitation.KINDS)
def test_every_excitation_is_checked_before_anything_moves(kind):
    # A chirp over a window of one sample divided by zero before (issue point 1).
    assert len(_drive(0.004, 5.0, 250, kind, None).plan(0.004, 0.001).mv) == 5


def test_a_bad_excitation_function_is_refused_with_what_it_returned():
    with pytest.raises(ValueError, match="one finite voltage per time"):
        _drive(1.0, 5.0, 250, lambda t: np.zeros(3), None)


@pytest.mark.statistical
def test_cli_records_one_continuous_chirp_and_the_energy_fit_recovers_the_parameters(
        tmp_path, capsys):
    # Issue "Recorder", acceptance 2: `record --excitation chirp --simulated --seconds 10`
    # (here at 2x the wall clock: the device's time stamps are simulation time, so the file is
    # the one a real-time run writes). At 2x the host may pause for 125 ms before a tick is
    # late; at 5x, 50 ms, and two clean-clone CI runs had 318 and 92 late ticks (most likely
    # pauses of the simulated rig's process, whose clocks now stand still over them:
    # test_hardware.py; not reproduced here).
    from sysid_jax.cli import main

    out = tmp_path / "run.csv"
    assert main(["record", "--excitation", "chirp", "--simulated", "--speed", "2",
                 "--seconds", "10", "--out", str(out)]) == 0
    summary = capsys.readouterr().out
    assert "0 late ticks" in summary and "0 dropped" in summary
    tr = sj.read_trajectory(out)
    t, v = np.asarray(tr.t), np.asarray(tr.v)
    assert tr.n_samples == 10001 and t[-1] == pytest.approx(10.0)
    # One continuous sweep from 0.2 to 5 Hz over the whole 10 s, sample for sample (the device
    # applies whole mV: rounding is 0.5 mV).
    want = np.clip(2.0 * chirp(t, 0.2, 10.0, 5.0), -5.0, 5.0)
    np.testing.assert_allclose(v, want, atol=5e-4 + 1e-9)
    fit = sj.fit_energy(tr)
    truth = np.asarray(sj.qube_servo2().to_vector())
    err = np.abs(np.asarray(fit.theta) - truth) / truth
    assert err.max() <= 5e-3, err


def _write(path, rows, gaps=()):
    lines = [HEADER]
    for i, (t, q1, q2, v) in enumerate(rows):
        for after, nxt, lost in gaps:
            if i and abs(t - nxt) < 1e-12:
                lines.append(f"# sysid_jax gap: after_t={after:.6f} next_t={nxt:.6f} "
                             f"lost={lost}\n")
        lines.append(f"{t:.6f},{float(q1)!r},{float(q2)!r},{v:.3f}\n")
    path.write_text("".join(lines))


def _rows(t):
    return [(x, 0.1 * np.sin(x), 0.01 * np.cos(x), 1.0) for x in t]


def test_read_trajectory_warns_with_each_gaps_time(tmp_path):
    t = np.concatenate([np.arange(0, 1.0, 0.001), np.arange(2.5, 3.0, 0.001)])
    path = tmp_path / "gap.csv"
    _write(path, _rows(t), gaps=[(0.999, 2.5, 1500)])
    with pytest.warns(UserWarning, match=r"1 gap\(s\).*0\.999-2\.500 s \(1500 lost\)"):
        tr = sj.read_trajectory(path)
    assert tr.n_samples == len(t)


def test_read_trajectory_splits_at_the_gaps(tmp_path):
    t = np.concatenate([np.arange(0, 1.0, 0.001), np.arange(1.003, 2.0, 0.001),
                        np.arange(2.5, 3.0, 0.001)])
    path = tmp_path / "gaps.csv"
    _write(path, _rows(t), gaps=[(t[999], t[1000], 2), (t[1996], t[1997], 500)])
    pieces = sj.read_trajectory(path, gaps="split")
    assert [p.n_samples for p in pieces] == [1000, 997, len(t) - 1997]
    assert float(pieces[1].t[0]) == pytest.approx(1.003)
    assert all(p.hold == "zoh" for p in pieces)
    # A file without gaps splits into itself; "ignore" is silent.
    _write(path, _rows(t[:1000]))
    (whole,) = sj.read_trajectory(path, gaps="split")
    assert whole.n_samples == 1000
    with pytest.raises(ValueError, match="`gaps` must be one of"):
        sj.read_trajectory(path, gaps="drop")
