"""The command line as other tools' users expect it (git, pip, ruff): outputs that never
destroy an input and are checked before any work, global flags on either side of the
command, the command's own usage on its errors, a suggestion for a mistyped flag, one output
flag, clean help texts, and one exit status with or without `--debug`.

The contract tests run `python -m sysid_jax.cli` in a subprocess, as a user's shell would.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sysid_jax._data.files import write_trajectory
from sysid_jax._model.trajectory import Trajectory
from sysid_jax.cli import build_parser, main

EXE = [sys.executable, "-m", "sysid_jax.cli"]


@pytest.fixture
def run_csv(tmp_path) -> Path:
    """4 s of a swinging rig at 500 Hz with velocities: enough for an energy fit."""
    import sysid_jax as sj
    from sysid_jax._data import excitation

    t = np.arange(2000) * 2e-3
    traj = sj.simulate(sj.qube_servo2(), t, excitation.swing(t))
    return write_trajectory(tmp_path / "run.csv", Trajectory(
        t, np.asarray(traj.q), np.asarray(traj.v), np.asarray(traj.qd), hold="zoh"))


def _cli(*argv, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*EXE, *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


# ------------------------------------------------------------------------------ outputs


def test_an_output_that_names_an_input_keeps_the_input(run_csv):
    before = run_csv.read_bytes()
    for flag in ("--json", "--out", "-o"):
        proc = _cli("fit", run_csv, flag, run_csv)
        assert proc.returncode == 2, proc.stderr
        line, = proc.stderr.strip().splitlines()
        assert str(run_csv) in line and "an input of this command" in line
    assert run_csv.read_bytes() == before


def test_a_bad_output_path_fails_at_once_naming_it(run_csv, tmp_path):
    # Before JAX is imported (so in well under the 5 s the issue allows: no fit, no compile):
    # a folder that does not exist, and a "folder" that is a file.
    for out, says in ((tmp_path / "missing" / "o.json", "does not exist; create it, or add "
                       "--mkdir"), (run_csv / "o.json", "is not a folder")):
        code = ("import sys; from sysid_jax.cli import main; "
                f"rc = main(['diagnose', {str(run_csv)!r}, '--json', {str(out)!r}]); "
                "print(rc, 'jax' in sys.modules)")
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=120)
        took = time.perf_counter() - start
        assert proc.stdout.split() == ["2", "False"], proc.stderr
        line, = proc.stderr.strip().splitlines()
        assert line.startswith(f"sysid-jax: error: --out {out}:") and says in line, line
        assert took < 5.0, took
    assert not (tmp_path / "missing").exists()


def test_mkdir_creates_the_output_folder(run_csv, tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "fit.json"
    assert main(["fit", str(run_csv), "--json", str(out), "--mkdir"]) == 0
    assert out.is_file()
    # Written again: the command says that it replaced the file.
    assert main(["fit", str(run_csv), "--json", str(out), "--quiet"]) == 0
    assert f"wrote {out} (replacing the file that was there)" in capsys.readouterr().out


def test_two_outputs_may_not_share_a_name(run_csv, tmp_path, capsys):
    same = tmp_path / "x.out"
    assert main(["validate", str(run_csv), "--params", "[0.046, 0.027, 0.026, 0.31, 0.14, "
                 "0.006]", "--json", str(same), "--plot", str(same)]) == 2
    assert "names the same file" in capsys.readouterr().err


def test_a_recording_is_never_written_over(tmp_path, capsys):
    old = tmp_path / "rec.csv"
    old.write_text("precious\n")
    assert main(["record", "--simulated", "--seconds", "0.1", "--out", str(old)]) == 2
    assert "a recording is never written over" in capsys.readouterr().err
    assert old.read_text() == "precious\n"


# ---------------------------------------------------------------------- flags and help


@pytest.mark.statistical  # end to end: several commands
def test_global_flags_go_after_the_command_too(run_csv, tmp_path):
    out = tmp_path / "fit.json"
    proc = _cli("fit", run_csv, "--quiet", "--progress", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and "starting" not in proc.stderr


def test_a_near_miss_is_named_with_the_commands_usage(run_csv):
    proc = _cli("fit", run_csv, "--jsn", "o.json")
    assert proc.returncode == 2
    assert proc.stderr.startswith("usage: sysid-jax fit ")
    assert proc.stderr.strip().splitlines()[-1] == (
        "sysid-jax fit: error: unrecognized arguments: --jsn o.json (did you mean --json?)")


def test_help_texts_are_clean_and_list_the_global_flags():
    parser = build_parser()
    for name in [None, *parser.subcommands]:
        proc = _cli(*([] if name is None else [name]), "--help", timeout=60)
        assert proc.returncode == 0, proc.stderr
        text = proc.stdout
        assert "%%" not in text and "%(" not in text, name
        assert "exit status:" in text, name
        if name is not None:
            assert "global options" in text and "--quiet" in text and "--mkdir" in text, name
    # One default for the velocity in fit's help, said once.
    fit_help = _cli("fit", "--help").stdout
    assert "Savitzky-Golay" not in fit_help and "default for files without velocities: auto" \
        in " ".join(fit_help.split())


@pytest.mark.parametrize("command", ["fit", "validate", "diagnose", "identifiability"])
def test_one_output_flag_with_the_old_name_kept(command):
    parser = build_parser()
    extra = ["--params", "[1, 1, 1, 1, 1, 1]"] if command == "validate" else []
    for flag in ("-o", "--out", "--json"):
        args = parser.parse_args([command, "run.csv", *extra, flag, "x.json"])
        assert str(args.json) == "x.json"
