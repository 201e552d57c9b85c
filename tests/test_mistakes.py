"""The mistakes people make with good recordings: each is refused with a message that names
the fix, or detected and corrected. Nothing unphysical comes back as a success.

The recording: the QUBE-Servo 2 preset, 6 s at 1 kHz under a bang-bang input, written as a
plain CSV with no convention line (what a home-built logger writes), with exact velocities
so that each case is one energy fit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax.cli import main

TRUE = np.asarray(sj.qube_servo2().to_vector())

pytestmark = pytest.mark.statistical  # end to end: one command-line fit per case


@pytest.fixture(scope="module")
def rig():
    t = np.arange(0.0, 6.0, 1e-3)
    v = 3.0 * np.sign(np.sin(2 * np.pi * 0.8 * t) + 0.3 * np.sin(2 * np.pi * 2.3 * t))
    traj = sj.simulate(sj.qube_servo2(), t, v, q0=(0.0, np.pi - 0.3))
    # In the QUBE's own convention: pendulum zero hanging, angles as its encoders count.
    q, qd = np.asarray(traj.q), np.asarray(traj.qd)
    q_data = np.column_stack([q[:, 0], -(q[:, 1] - np.pi)])
    qd_data = np.column_stack([qd[:, 0], -qd[:, 1]])
    return t, q_data, np.asarray(traj.v), qd_data


def _csv(path, t, q, v, qd):
    data = np.column_stack([t, q, v, qd])
    np.savetxt(path, data, delimiter=",", header="t,q1,q2,v,w1,w2", comments="")
    return path


def _run(capsys, *args):
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_good_file_convention_detected(rig, tmp_path, capsys):
    path = _csv(tmp_path / "good.csv", *rig)
    out = tmp_path / "fit.json"
    rc, _, err = _run(capsys, "fit", path, "--json", out)
    assert rc == 0, err
    assert "convention --pendulum-zero down --arm-sign 1 --pendulum-sign -1" in err
    record = json.loads(out.read_text())
    theta = np.array([record["params"][n] for n in sj.PARAM_NAMES])
    # exact velocities: the energy fit's own accuracy (1e-4 measured), far inside 2 %
    assert np.max(np.abs(theta / TRUE - 1)) < 1e-3
    assert record["conventions"][str(path)]["source"]["pendulum_sign"] == "detected"
    assert record["physical"] is True


def _assert_corrected(capsys, path, tmp_path, *flags):
    out = tmp_path / "fit.json"
    rc, _, err = _run(capsys, "fit", path, "--json", out, *flags)
    assert rc == 0, err
    record = json.loads(out.read_text())
    theta = np.array([record["params"][n] for n in sj.PARAM_NAMES])
    assert np.max(np.abs(theta / TRUE - 1)) < 0.02  # the acceptance bound: 2 %
    return err


def test_arm_sign_flipped_is_detected_and_corrected(rig, tmp_path, capsys):
    t, q, v, qd = rig
    flip = np.array([[-1.0, 1.0]])
    err = _assert_corrected(capsys, _csv(tmp_path / "arm.csv", t, q * flip, v, qd * flip),
                            tmp_path)
    assert "--arm-sign -1" in err


def test_pendulum_sign_flipped_is_detected_and_corrected(rig, tmp_path, capsys):
    t, q, v, qd = rig
    flip = np.array([[1.0, -1.0]])
    err = _assert_corrected(capsys, _csv(tmp_path / "pend.csv", t, q * flip, v, qd * flip),
                            tmp_path)
    assert "--pendulum-sign 1" in err


def test_wrong_pendulum_zero_given_names_the_fix(rig, tmp_path, capsys):
    path = _csv(tmp_path / "good.csv", *rig)
    out = tmp_path / "fit.json"
    rc, _, err = _run(capsys, "fit", path, "--pendulum-zero", "up", "--json", out)
    assert rc == 2 and not out.exists()
    assert "contradict --pendulum-zero up" in err and "Pass --pendulum-zero down" in err
    # Every part stated (nothing to detect): the plausibility gate refuses, naming the flag.
    rc, _, err = _run(capsys, "fit", path, "--pendulum-zero", "up", "--arm-sign", "1",
                      "--pendulum-sign", "-1", "--json", out)
    assert rc == 2 and not out.exists()
    assert "refused" in err and "gravity_moment" in err and "--pendulum-zero" in err
    assert len(err.strip().splitlines()) == 1


def test_swapped_columns_are_refused_with_the_fix(rig, tmp_path, capsys):
    t, q, v, qd = rig
    path = _csv(tmp_path / "swap.csv", t, q[:, ::-1], v, qd[:, ::-1])
    rc, _, err = _run(capsys, "fit", path)
    assert rc == 2
    assert "columns look swapped" in err and "--columns" in err


def test_times_in_milliseconds_are_questioned(rig, tmp_path, capsys):
    t, q, v, qd = rig
    path = _csv(tmp_path / "ms.csv", 1e3 * t, q, v, qd / 1e3)
    rc, _, err = _run(capsys, "fit", path)
    assert rc == 2 and "do not look like seconds" in err and "--time-unit ms" in err
    assert "time_unit" not in err  # the command line's words, not Python's
    _assert_corrected(capsys, path, tmp_path, "--time-unit", "ms")


def test_zero_input_is_refused_with_the_reason(rig, tmp_path, capsys):
    t = np.arange(0.0, 6.0, 1e-3)
    free = sj.simulate(sj.qube_servo2(), t, np.zeros_like(t), q0=(0.0, np.pi - 0.5))
    q, qd = np.asarray(free.q), np.asarray(free.qd)
    path = _csv(tmp_path / "free.csv", t, np.column_stack([q[:, 0], q[:, 1] - np.pi]),
                np.zeros_like(t), qd)
    out = tmp_path / "fit.json"
    rc, _, err = _run(capsys, "fit", path, "--json", out)
    assert rc == 2 and not out.exists()
    assert "input is zero throughout" in err and "not identifiable" in err


def test_allow_unphysical_keeps_and_labels(rig, tmp_path, capsys):
    path = _csv(tmp_path / "good.csv", *rig)
    out = tmp_path / "fit.json"
    rc, stdout, err = _run(capsys, "fit", path, "--pendulum-zero", "up", "--arm-sign", "1",
                           "--pendulum-sign", "-1", "--allow-unphysical", "--json", out)
    assert rc == 0, err
    assert "UNPHYSICAL" in stdout
    record = json.loads(out.read_text())
    assert record["physical"] is False and any("gravity_moment" in v
                                               for v in record["violations"])


def test_python_users_read_argument_names_where_the_command_line_reads_flags(rig):
    # The same structured cause: `read_trajectory`'s argument words in Python, flags above.
    from sysid_jax.cli.flags import cause_in_flags

    t, q, v, qd = rig
    traj = sj.Trajectory(t, q, v, qd)
    with pytest.raises(sj.exceptions.ConventionError) as e:
        sj.detect_convention(traj, given={"pendulum_zero": "up"})
    message = str(e.value)
    assert 'contradict `pendulum_zero="up"`' in message
    assert 'Pass `pendulum_zero="down"`' in message and "--" not in message
    flags = cause_in_flags(e.value.cause, quote="")
    assert "contradict --pendulum-zero up" in flags and "Pass --pendulum-zero down" in flags
    swapped = sj.Trajectory(t, q[:, ::-1], v, qd[:, ::-1])
    with pytest.raises(sj.exceptions.ConventionError, match="columns look swapped") as e:
        sj.detect_convention(swapped)
    assert "`columns` of `read_trajectory`" in str(e.value) and "--" not in str(e.value)
    assert """`columns={"q1": "theta_pend", "q2": "theta_arm"}`""" in str(e.value)
    assert "--columns q1=theta_pend,q2=theta_arm" in cause_in_flags(e.value.cause, quote="")
