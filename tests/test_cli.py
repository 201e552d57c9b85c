"""The command line: help, the demo end to end, simulate -> fit round trips and error handling.

Commands run in-process through `main([...])` (one JAX start-up for the whole file); only
`--help` and the demo (the README's main command) run as real subprocesses.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax.cli import main

SRC = Path(__file__).resolve().parents[1] / "src" / "sysid_jax"
SECONDS = "3"  # every simulation here has the same length, so the solver compiles once


def _script() -> list[str]:
    exe = Path(sys.executable).with_name("sysid-jax")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "sysid_jax.cli"]


def _simulate(path: Path, *extra: str) -> Path:
    assert main(["simulate", "--out", str(path), "--seconds", SECONDS, *extra]) == 0
    return path


def _fit(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(["fit", *args])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------- help


def test_help_lists_every_command():
    res = subprocess.run([*_script(), "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    for command in ("demo", "simulate", "fit"):
        assert command in res.stdout


@pytest.mark.parametrize("command", ["demo", "simulate", "fit"])
def test_subcommand_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert f"sysid-jax {command}" in capsys.readouterr().out


def test_cli_module_imports_only_the_standard_library():
    # Building the parser and printing help must not import jax or numpy.
    code = (
        "import sys\n"
        "from sysid_jax import cli\n"
        "cli.build_parser().format_help()\n"
        "heavy = sorted({'jax', 'numpy', 'matplotlib', 'scipy'} & set(sys.modules))\n"
        "print(heavy)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_every_cli_module_is_short():
    # One module per command, each parsing, calling the library and printing: none grows
    # past 250 lines (the domain work belongs in the library).
    modules = sorted((SRC / "cli").glob("*.py"))
    assert {"__init__.py", "common.py", "demo.py", "fit.py"} <= {p.name for p in modules}
    long = {p.name: n for p in modules if (n := len(p.read_text().splitlines())) > 250}
    assert not long, long


def _theta(record: dict) -> np.ndarray:
    """The six parameters of a fit's JSON (a row per file for independent fits)."""
    return np.array([record["params"][n] for n in sj.PARAM_NAMES]).T


# --------------------------------------------------------------------------------------- demo


@pytest.mark.statistical
def test_demo_end_to_end(tmp_path):
    res = subprocess.run([*_script(), "demo"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "MPLBACKEND": "Agg"})
    assert res.returncode == 0, res.stderr
    match = re.search(r"worst relative error: ([0-9.eE+-]+) %", res.stdout)
    assert match, res.stdout
    # REFERENCE.md: savgol + the energy fit on this quantised data gives about 5e-4 (0.05 %);
    # 0.2 % leaves room for solver and BLAS differences, far below a real regression (> 1 %).
    assert float(match[1]) < 0.2
    out = tmp_path / "sysid_demo"
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads((out / "demo_fit.json").read_text())
    assert record["method"] == "energy" and record["names"] == list(sj.PARAM_NAMES)
    assert np.max(np.abs(record["relative_error"])) < 2e-3
    assert f"wrote {Path('sysid_demo') / 'demo.png'}" in res.stdout


# --------------------------------------------------------------------------- simulate -> fit


@pytest.mark.statistical
def test_simulate_fit_round_trip_exact_velocities(tmp_path, capsys):
    # A hanging-zero file with exact velocities and a non-default gravity moment (via --params).
    path = _simulate(tmp_path / "sim.csv", "--pendulum-zero", "down",
                     "--params", '{"gravity_moment": 0.35}')
    assert "pendulum_zero=down" in path.read_text().splitlines()[0]
    out = tmp_path / "fit.json"
    rc, stdout, _ = _fit(capsys, str(path), "--json", str(out))
    assert rc == 0
    assert "gravity_moment" in stdout and f"wrote {out}" in stdout
    record = json.loads(out.read_text())
    assert record["names"] == list(sj.PARAM_NAMES) and record["files"] == [str(path)]
    assert record["velocity"] == "from file" and record["converged"] is True
    assert record["delay"] == 0.0 and record["effects"] == {}  # the energy fit has neither
    assert set(record["std"]) == set(sj.PARAM_NAMES) and record["details"]["std"] == "ols"
    # The file reads back as the model it holds.
    assert np.array_equal(np.asarray(sj.read_fit(out).params.to_vector()), _theta(record))
    true = np.array(sj.qube_servo2().to_vector())
    true[3] = 0.35
    # Exact velocities (solver rtol 1e-10, 17-digit CSV) and the exact interval rule: the fit
    # is limited by the solver, so 1e-5 is a loose bound (measured 5e-8).
    assert np.max(np.abs(_theta(record) / true - 1)) < 1e-5


@pytest.mark.statistical
def test_fit_two_files_jointly_and_independently(tmp_path, capsys):
    a = _simulate(tmp_path / "swing.npz")
    b = _simulate(tmp_path / "multisine.npz", "--excitation", "multisine", "--amplitude", "3")
    true = np.asarray(sj.qube_servo2().to_vector())
    joint = tmp_path / "joint.json"
    rc, stdout, _ = _fit(capsys, str(a), str(b), "--json", str(joint))
    assert rc == 0 and "(joint)" in stdout
    record = json.loads(joint.read_text())
    assert record["files"] == [str(a), str(b)]
    # stride "auto": a row every 10 ms, i.e. every 10th sample at 1 kHz
    assert record["details"]["stride"] == 10
    assert record["details"]["n_rows"] == 2 * (int(SECONDS) * 1000 // 10 + 1)
    # Exact velocities as in the round trip above (measured 3e-8).
    assert np.max(np.abs(_theta(record) / true - 1)) < 1e-5
    indep = tmp_path / "indep.json"
    rc, stdout, _ = _fit(capsys, str(a), str(b), "--independent", "--json", str(indep))
    assert rc == 0 and "swing.npz" in stdout and "multisine.npz" in stdout
    theta = _theta(json.loads(indep.read_text()))
    assert theta.shape == (2, 6)
    assert np.max(np.abs(theta / true - 1)) < 1e-5


@pytest.mark.statistical
def test_fit_quantised_file_with_estimated_velocities(tmp_path, capsys):
    path = _simulate(tmp_path / "enc.csv.gz", "--counts-per-rev", "2048", "--no-velocities")
    out = tmp_path / "fit.json"
    rc, _, _ = _fit(capsys, str(path), "--velocity", "savgol", "--rows", "windowed",
                    "--json", str(out))
    assert rc == 0
    record = json.loads(out.read_text())
    assert record["velocity"] == record["details"]["velocity"]
    assert record["velocity"] == {"method": "savgol", "options": {"window": 0.02},
                                  "reason": None}  # an object, not a Python repr
    assert record["details"]["rows"] == "windowed"
    true = np.asarray(sj.qube_servo2().to_vector())
    # 3 s of 2048-count angles, windowed rows: quantisation noise limits this (measured 0.9 %).
    assert np.max(np.abs(_theta(record) / true - 1)) < 0.05


@pytest.mark.statistical  # end to end: the command with its velocity choice
def test_fit_without_velocities_chooses_them(tmp_path, capsys, monkeypatch):
    # No --velocity and a file of angles only: the command line asks choose_velocity (the
    # fit itself takes no "auto"), passes its choice on and says what it chose and why.
    path = _simulate(tmp_path / "enc.csv", "--counts-per-rev", "2048", "--no-velocities")
    seen = []
    real = sj.choose_velocity

    def spy(trajectories, **kwargs):
        seen.append(kwargs)
        return real(trajectories, **kwargs)

    monkeypatch.setattr("sysid_jax._judge.velocity_choice.choose_velocity", spy)
    out = tmp_path / "fit.json"
    rc, stdout, err = _fit(capsys, str(path), "--json", str(out))
    assert rc == 0, err
    assert seen == [{"fit_options": {"rows": "cumulative"}, "progress": False}]
    assert "velocities " in stdout and "(auto: " in stdout
    assert "{" not in stdout and "file(s)" not in stdout  # English, not Python reprs
    chosen = json.loads(out.read_text())["velocity"]
    assert chosen["method"] in ("savgol", "butter", "kalman", "diff") and chosen["reason"]


@pytest.mark.statistical
def test_fit_bootstrap_reports_an_honest_std(tmp_path, capsys):
    # --bootstrap: the table's std becomes the bootstrap's, and the JSON carries std, bias and
    # the bias-corrected estimate.
    path = _simulate(tmp_path / "enc.csv", "--counts-per-rev", "2048", "--no-velocities")
    out = tmp_path / "fit.json"
    rc, stdout, _ = _fit(capsys, str(path), "--velocity", "savgol", "--bootstrap", "4",
                         "--json", str(out))
    assert rc == 0 and "std (bootstrap)" in stdout
    boot = json.loads(out.read_text())["bootstrap"]
    assert boot["replicates"] == 4 and len(boot["std"]) == len(boot["bias"]) == 6
    assert np.all(np.array(boot["std"]) > 0) and np.all(np.isfinite(boot["bias"]))
    true = np.asarray(sj.qube_servo2().to_vector())
    assert np.max(np.abs(np.asarray(boot["theta_bias_corrected"]) / true - 1)) < 0.05
    rc, _, err = _fit(capsys, str(path), str(path), "--bootstrap", "4")
    assert rc == 2 and "one file" in err


# ---------------------------------------------------------------------------------- failures


def test_fit_bad_file_names_it_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,angle\n0,1\n1,2\n")
    out = tmp_path / "fit.json"
    rc, _, err = _fit(capsys, str(bad), "--json", str(out))
    assert rc == 2
    assert err.startswith("sysid-jax: error: ") and str(bad) in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]  # no temporary left over


def test_fit_missing_file(tmp_path, capsys):
    missing = tmp_path / "nope.csv"
    rc, _, err = _fit(capsys, str(missing), "--json", str(tmp_path / "fit.json"))
    assert rc == 2 and str(missing) in err and not (tmp_path / "fit.json").exists()


@pytest.mark.statistical
def test_unidentifiable_data_fails_without_output(tmp_path, capsys):
    # A rig at rest (zero input): every regressor column is zero, IdentifiabilityError.
    rest = _simulate(tmp_path / "rest.csv", "--excitation", "step", "--amplitude", "0")
    out = tmp_path / "fit.json"
    rc, _, err = _fit(capsys, str(rest), "--json", str(out))
    assert rc == 2 and "failed" in err and str(rest) in err
    assert not out.exists()


def test_debug_shows_the_traceback_with_the_same_status(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,angle\n0,1\n")
    assert main(["fit", str(bad)]) == 2
    plain = capsys.readouterr().err
    assert main(["fit", str(bad), "--debug"]) == 2  # after the command's name too
    err = capsys.readouterr().err
    assert "Traceback" in err and "Traceback" not in plain
    assert err.strip().splitlines()[-1] == plain.strip() and "bad.csv" in plain


@pytest.mark.parametrize(
    "params, match",
    [("{not json", "neither a JSON file nor valid JSON"),
     ('{"mass": 1}', "unknown parameter"),
     ("[1, 2, 3]", "six numbers")],
)
def test_simulate_rejects_bad_params(tmp_path, capsys, params, match):
    out = tmp_path / "x.csv"
    rc = main(["simulate", "--out", str(out), "--params", params])
    assert rc == 2 and match in capsys.readouterr().err and not out.exists()


def test_bad_columns_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fit", "a.csv", "--columns", "q1"])
    assert exc.value.code == 2 and "ROLE=COLUMN" in capsys.readouterr().err


@pytest.mark.slow
def test_shooting_through_the_cli(tmp_path, capsys):
    pytest.importorskip("sysid_jax._estimate.shooting")
    path = _simulate(tmp_path / "enc.csv", "--counts-per-rev", "2048", "--no-velocities")
    out = tmp_path / "fit.json"
    rc, stdout, err = _fit(capsys, str(path), "--method", "shooting", "--json", str(out))
    assert rc == 0, err
    assert "shooting fit of 1 file(s)" in stdout
    record = json.loads(out.read_text())
    assert record["method"] == "shooting" and record["converged"]
    assert record["delay"] == 0.0 and record["effects"] == {}  # neither estimated
    true = np.asarray(sj.qube_servo2().to_vector())
    # Shooting on 2048-count angles over 3 s: measured worst error about 4e-4 (pendulum
    # damping); 1 % only guards the dispatch, the estimator's own tests check its accuracy.
    assert np.max(np.abs(_theta(record) / true - 1)) < 0.01


def test_compilation_cache_location_follows_the_environment(monkeypatch, tmp_path):
    from pathlib import Path

    from sysid_jax.cli import cache_dir

    monkeypatch.setenv("SYSID_JAX_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    monkeypatch.setenv("SYSID_JAX_CACHE", "off")
    assert cache_dir() is None
    monkeypatch.delenv("SYSID_JAX_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "sysid_jax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_dir() == Path.home() / ".cache" / "sysid_jax" / "jax"
