"""`sysid-jax design`, `identifiability` and the `--excitation-file` of `simulate` and
`record`, in-process through `main([...])`."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._data import excitation
from sysid_jax.cli import main


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """An excitation file (2 s at 100 Hz of a 2.5 V multisine), as `design` writes them."""
    t = np.arange(201) / 100.0
    out = tmp_path_factory.mktemp("planned") / "excitation.csv"
    u = sj.excitation.multisine(t, amplitude=2.5)
    return sj.excitation.write_excitation(out, t, u, "play it held"), None


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    """A small design (2 s at 100 Hz): its file and what the command printed (30-80 s, most
    of it compiling the design's solve)."""
    out = tmp_path_factory.mktemp("design") / "excitation.csv"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["design", "--seconds", "2", "--rate", "100", "--limit", "3",
                   "--arm-range", "1", "--bandwidth", "3", "--out", str(out),
                   "--plot", str(out.with_suffix(".png"))])
    assert rc == 0
    return out, buf.getvalue()


@pytest.mark.slow
def test_design_writes_the_file_and_prints_the_expected_stds(designed):
    path, printed = designed
    t, v = sj.excitation.read_excitation(path)
    assert t.size == 201 and np.max(np.abs(v)) <= 3.0
    for name in sj.PARAM_NAMES:
        assert name in printed
    assert "expected std" in printed and "arm within" in printed
    assert path.with_suffix(".png").stat().st_size > 10_000
    # The file says how to play it.
    assert "zero-order hold" in path.read_text().splitlines()[2]


def test_simulate_plays_the_excitation_file_sample_for_sample(planned, tmp_path, capsys):
    path, _ = planned
    out = tmp_path / "sim.csv"
    assert main(["simulate", "--excitation-file", str(path), "--out", str(out)]) == 0
    tr = sj.read_trajectory(out)
    t, v = sj.excitation.read_excitation(path)
    assert np.allclose(np.asarray(tr.v), v, atol=1e-8)
    assert np.allclose(np.asarray(tr.t), t, atol=1e-8)
    assert "the input of" in capsys.readouterr().out


def test_simulate_refuses_both_inputs(planned, tmp_path, capsys):
    path, _ = planned
    rc = main(["simulate", "--excitation-file", str(path), "--excitation", "chirp",
               "--out", str(tmp_path / "x.csv")])
    assert rc == 2
    assert "not both" in capsys.readouterr().err


@pytest.mark.statistical  # end to end: two commands
def test_identifiability_of_a_planned_input_and_a_recording(planned, tmp_path, capsys):
    path, _ = planned
    js = tmp_path / "ident.json"
    capsys.readouterr()
    assert main(["identifiability", str(path), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "planned input, from rest" in out and "weakest combinations" in out
    assert "input_offset / arm_spring" in out  # the structurally equal pair
    # A plan has no angles: the counts are a guess, said so with the flag that settles it.
    assert "noise assumed: the rounding of 2048 counts/rev (not known" in out
    assert "--counts-per-rev N" in out and "lower bounds" in out
    rep = json.loads(js.read_text())
    assert rep["counts_source"] == "assumed" and "lower bounds" in rep["noise"]
    assert set(rep["std"]) == set(sj.PARAM_NAMES)
    assert ["input_offset", "arm_spring"] in rep["inseparable"]
    # A recording of the same input: its rate, its encoder step, its own energy fit.
    rec = tmp_path / "rec.csv"
    assert main(["simulate", "--excitation-file", str(path), "--out", str(rec),
                 "--counts-per-rev", "2048", "--no-velocities"]) == 0
    capsys.readouterr()
    assert main(["identifiability", str(rec)]) == 0
    out = capsys.readouterr().out
    assert "(recording)" in out and "2048 counts/rev (read from the angles' step)" in out


def test_identifiability_errors_name_the_file_or_flag(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,v\n0,1\n0.1,oops\n")
    assert main(["identifiability", str(bad)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert main(["identifiability", str(tmp_path / "missing.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["identifiability", str(bad), "--estimate", "cogging"]) == 2
    assert "--estimate" in capsys.readouterr().err


def test_design_flag_errors(tmp_path, capsys):
    args = ["design", "--seconds", "2", "--limit", "3", "--arm-range", "1", "--out",
            str(tmp_path / "e.csv")]
    assert main([*args, "--for", "kalman"]) == 2
    assert "--for kalman" in capsys.readouterr().err
    assert main([*args, "--separate", "cogging"]) == 2
    assert "--separate" in capsys.readouterr().err
    assert main([*args[:4], "-1", *args[5:]]) == 2
    assert "--limit must be positive" in capsys.readouterr().err


def test_record_plays_the_excitation_file(planned, tmp_path, capsys):
    # The simulated rig at five times real time: the recording's input is the file's, held,
    # tick for tick (the rig's 1 kHz ticks against the file's 100 Hz samples).
    path, _ = planned
    out = tmp_path / "rec.csv"
    rc = main(["record", "--simulated", "--speed", "5", "--excitation-file", str(path),
               "--limit", "3", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    tr = sj.read_trajectory(out)
    t_file, v_file = sj.excitation.read_excitation(path)
    held = excitation.held(t_file, v_file)
    t = np.asarray(tr.t) - float(np.asarray(tr.t)[0])
    assert t[-1] >= 1.9
    assert np.allclose(np.asarray(tr.v), held(t), atol=0.02)  # the DAC's resolution
    assert main(["record", "--simulated", "--excitation-file", str(path), "--limit", "1",
                 "--out", str(tmp_path / "r2.csv")]) == 2
    assert "beyond --limit 1" in capsys.readouterr().err
