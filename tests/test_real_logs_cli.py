"""The shared real logs at the command line, read as a new user would: `--columns` only, no
convention flags. Each log returns physically valid parameters or is refused with one line;
none crashes."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sysid_jax as sj
from helpers import DATA
from sysid_jax.cli import main

COLUMNS = "q1=theta_arm,q2=theta_pend,v=u_effort"  # the README's example
LOGS = sorted(p.name for p in DATA.glob("*.csv.gz"))

pytestmark = pytest.mark.statistical  # end to end: real logs, subprocesses, signals


def _fit(capsys, tmp_path, name):
    out = tmp_path / f"{name}.json"
    capsys.readouterr()
    rc = main(["fit", str(DATA / name), "--columns", COLUMNS, "--json", str(out)])
    _, err = capsys.readouterr()
    return rc, out, err


def _check(rc, out, err):
    if rc == 0:
        record = json.loads(out.read_text())
        assert record["physical"] is True
        theta = np.array([record["params"][n] for n in sj.PARAM_NAMES])
        assert sj.check_physical(theta).physical
        return record
    assert rc == 2 and not out.exists()
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("sysid-jax: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return None


def test_the_readme_example(capsys, tmp_path):
    rc, out, err = _fit(capsys, tmp_path, "hardware_sin_response_2V_1s.csv.gz")
    assert rc == 0, err
    record = _check(rc, out, err)
    conv = record["conventions"][str(DATA / "hardware_sin_response_2V_1s.csv.gz")]
    # the loader's documented convention (shared README: zero hanging), found from the data
    assert (conv["pendulum_zero"], conv["arm_sign"], conv["pendulum_sign"]) == ("down", 1, -1)


@pytest.mark.slow
@pytest.mark.parametrize("name", LOGS)
def test_every_log_is_physical_or_refused(capsys, tmp_path, name):
    _check(*_fit(capsys, tmp_path, name))


@pytest.mark.parametrize("after", [3.0, 8.0])
def test_ctrl_c_during_a_fit_is_one_line_and_130(tmp_path, after):
    # A real SIGINT to a real process, at two moments (importing/compiling, then fitting):
    # JAX swallows a KeyboardInterrupt raised inside its callbacks, so only a handler that
    # exits at once makes Ctrl-C dependable.
    import signal
    import subprocess
    import sys
    import time

    exe = [sys.executable, "-m", "sysid_jax.cli"]
    data = tmp_path / "run.csv"
    subprocess.run([*exe, "simulate", "--out", str(data), "--seconds", "20",
                    "--counts-per-rev", "2048", "--no-velocities"], check=True,
                   capture_output=True, timeout=300)
    out = tmp_path / "fit.json"
    proc = subprocess.Popen([*exe, "fit", str(data), "--json", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(after)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["sysid-jax: interrupted; nothing written"]
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))


def _first_stderr_line(cmd: list[str]) -> tuple[float, str]:
    import subprocess
    import time

    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        return time.perf_counter() - start, line
    finally:
        proc.kill()
        proc.communicate()


@pytest.mark.parametrize("command", [
    ["fit", "FILE"], ["fit", "FILE", "--bootstrap", "3"],
    ["validate", "FILE", "--params", "[0.046, 0.027, 0.026, 0.31, 0.14, 0.006]"],
    ["diagnose", "FILE", "--json", "OUT"],
    ["simulate", "--out", "OUT", "--seconds", "2000"], ["demo"]])
def test_long_commands_show_progress_at_once(tmp_path, command):
    # The first line comes before JAX is imported. (A wall-clock bound on a shared machine is
    # fragile; 2 s is what the issue asks, and the line is printed within milliseconds.)
    import sys

    log = str(DATA / "hardware_sin_response_2V_1s.csv.gz")
    cmd = [sys.executable, "-m", "sysid_jax.cli", "--progress",
           *[log if c == "FILE" else str(tmp_path / "x.csv") if c == "OUT" else c
             for c in command]]
    if command[0] in ("fit", "validate", "diagnose"):
        cmd += ["--columns", COLUMNS]
    took, line = _first_stderr_line(cmd)
    assert line.startswith(f"sysid-jax {command[0]}: starting"), line
    assert took < 2.0, took


def test_quiet_prints_no_progress(tmp_path, capsys):
    out = tmp_path / "run.csv"
    assert main(["--quiet", "--progress", "simulate", "--out", str(out), "--seconds", "1"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["--progress", "simulate", "--out", str(out), "--seconds", "1"]) == 0
    assert capsys.readouterr().err.startswith("sysid-jax simulate: starting")


def _shooting(capsys, tmp_path, name, *extra):
    out = tmp_path / f"{name}.json"
    capsys.readouterr()
    rc = main(["fit", str(DATA / name), "--columns", COLUMNS, "--method", "shooting",
               "--json", str(out), *extra])
    _, err = capsys.readouterr()
    assert rc == 0, err
    record = json.loads(out.read_text())
    assert record["converged"] and record["physical"], record["details"]["message"]
    return record, err


@pytest.mark.slow
def test_step_logs_agree_once_the_first_command_is_back(capsys, tmp_path):
    # The 2 V step has its first command; on 0.25 s segments the fit runs away (gravity
    # moment to 1e-5 of its start), and the retry on 0.1 s segments converges. The 4 V step
    # lacks its first command; with --backfill-command its spin-up is back in the fit. One rig
    # (one motor), so the gain-free pendulum ratio g a4 / a2 and the arm damping a5 (per volt)
    # of the two must agree: measured 85.8 / 82.5 and 0.271 / 0.264 (4 % and 3 %); 10 % is
    # well outside what one fit's noise moves them and well inside what a wrong basin gives
    # (the runaways ended at ratios off by factors of 1e3 and more).
    two, err = _shooting(capsys, tmp_path, "hardware_step_response_2V.csv.gz")
    assert "segments of 0.1 s were used" in err
    four, err = _shooting(capsys, tmp_path, "hardware_step_response_4V.csv.gz",
                          "--backfill-command")
    assert "lacks the command" not in err
    ratio = [9.81 * r["params"]["gravity_moment"] / r["params"]["pendulum_inertia"]
             for r in (two, four)]
    damping = [r["params"]["arm_damping"] for r in (two, four)]
    assert abs(ratio[0] / ratio[1] - 1) < 0.1, ratio
    assert abs(damping[0] / damping[1] - 1) < 0.1, damping


@pytest.mark.slow  # a shooting fit of a whole real log on the command line, minutes
def test_the_shooting_table_has_one_labelled_std_and_no_warning_from_its_start(capsys,
                                                                              tmp_path):
    # A newcomer's trust, acceptance 3: the 2 V sine log, the shooting fit at the command
    # line. Its start (the energy fit) finds pendulum_damping poorly determined; that is the
    # start's business, and the table beside it must not be contradicted.
    log = DATA / "hardware_sin_response_2V_1s.csv.gz"
    out = tmp_path / "fit.json"
    rc = main(["fit", str(log), "--columns", COLUMNS, "--method", "shooting", "-o", str(out)])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    assert "warning" not in err, err
    header = stdout.splitlines()[0].split()
    assert header.count("std") == 1 and ("(HAC)" in header or "(white" in header), header
    record = json.loads(out.read_text())
    kind = record["details"]["std_kind"]
    shown = record["details"]["std_hac" if kind == "hac" else "std_iid"]
    assert record["std"] == shown  # the JSON's std is the table's
    # ... and identifiability on that log says what noise it assumes.
    capsys.readouterr()
    assert main(["identifiability", str(log), "--columns", COLUMNS]) == 0
    text = capsys.readouterr().out
    assert "noise assumed: the rounding of 2048 counts/rev (not known" in text
    assert "--counts-per-rev N" in text and "lower bounds" in text
