"""How a diagnosis is presented (command line, figure), on a made-up `Diagnosis`: no diagnosis
runs here, so these take a second, not minutes."""

import json
import types

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._judge import diagnose as diagnose_module
from sysid_jax._report.diagnosis_figure import MAX_SCATTER, _figure, diagnosis_figure
from sysid_jax._simulate.predict import Windows
from sysid_jax.cli.diagnose import unexplained_lines

COGGING = {
    "joint": "arm", "features": ["q1"],
    "description": "periodic in q1, 8 per turn, 0.4 V-equivalent", "reduction": 0.62,
    "terms": [{"name": "sin(8 q1)", "coefficient": 0.31, "std": 0.02},
              {"name": "cos(8 q1)", "coefficient": -0.25, "std": None}],
}
DRAG = {
    "joint": "pendulum", "features": ["q2d", "q1"],
    "description": "q2d |q2d| drag, 0.01 V-equivalent at 10 rad/s", "reduction": 0.21,
    "terms": [{"name": "q2d |q2d|", "coefficient": -1e-4, "std": 2e-5}],
}
NEAR_MISS = {"joint": "pendulum", "features": ["q2d"], "description": "sign of q2d, 0.01 V",
             "reduction": 0.03, "z": 1.4, "passes": False}


def _series(entry: dict, rng, n: int = 12_000) -> dict:
    x = rng.uniform(-np.pi, np.pi, n)
    torque = 0.4 * np.sin(8 * x)
    return {"x": x, "x_name": entry["features"][0], "torque": torque,
            "residual": torque + rng.normal(0, 0.5, n), "joint": entry["joint"]}


def fake_diagnosis(discovered: list, *, searched: bool = True, tried: list = ()):
    """A stand-in for a `Diagnosis`: the report (`to_json`) of every field the command line
    and the figure read, with `discovered` residual torques, and the figure's series."""
    rng = np.random.default_rng(0)
    n_w, obs, k = 6, 5, 20
    t = 0.1 * np.arange(n_w)[:, None] + 1e-3 * np.arange(obs + k + 1)[None, :]
    windows = Windows(t=t, q=np.zeros((n_w, obs + k + 1, 2)), vext=np.zeros((n_w, obs + k + 1)),
                      x0=np.zeros((n_w, 4)), experiment=np.zeros(n_w, int), dt=1e-3,
                      observe=obs, horizon=k, margin=0)
    gap = {"arm": 0.1, "pendulum": 0.2}
    effect = {"name": "coulomb_arm", "gap_before": gap, "gap_after": gap, "reduction": 0.32,
              "evidence": {"z": 4.4, "z_critical": 2.7, "passes": True, "refitted": True,
                           "score": 950.0, "converged": True, "bound": None},
              "selected": True}
    screened = {"name": "deadzone", "gap_before": gap, "gap_after": None, "reduction": None,
                "evidence": {"z": None, "z_critical": 2.7, "passes": False, "refitted": False,
                             "score": 1.5, "converged": None, "bound": None},
                "selected": False}
    region = {"equation": "arm", "label": "low arm speed", "mean": 1e-3, "z": 4.0}
    bands = [{"band_hz": [0, 2], "power_share": 0.7}, {"band_hz": [2, None], "power_share": 0.3}]
    report = dict(
        verdict=["coulomb_arm"], effects=[effect, screened], rounds=[[effect, screened]],
        groups=[],
        where={"regions": [region], "frequency": {"arm": bands, "pendulum": bands},
               "strongest_regions": ["arm, low arm speed"]},
        nominal={}, final={}, conclusion="Coulomb friction on the arm.", split={},
        settings={"horizon_s": 0.2, "min_reduction": 0.1}, seconds=12.0,
        unexplained={"gap_share": 0.34, "searched": searched, "discovered": list(discovered),
                     "tried": [*tried, *({**d, "z": 9.0, "passes": True} for d in discovered)]},
    )
    series = {"windows": windows, "e_nominal": rng.normal(0, 1e-3, (n_w, k, 2)),
              "e_final": rng.normal(0, 5e-4, (n_w, k, 2)),
              "discovered": [_series(d, rng) for d in discovered]}
    return types.SimpleNamespace(**report, to_json=lambda advice=None: report, _series=series)


def test_cli_prints_the_gap_share_and_each_discovered_torque():
    lines = unexplained_lines(fake_diagnosis([COGGING, DRAG]).unexplained)
    assert lines[0].startswith("unexplained: the verdict leaves 34 % of the nominal held-out gap")
    assert lines[1] == ("  - arm: periodic in q1, 8 per turn, 0.4 V-equivalent; removes 62 % "
                        "of the remaining gap (depends on q1)")
    assert lines[2].startswith("  - pendulum: q2d |q2d| drag") and "21 %" in lines[2]
    assert lines[2].endswith("(depends on q2d, q1)") and len(lines) == 3


def test_cli_says_when_nothing_is_left_or_nothing_was_searched():
    lines = unexplained_lines(fake_diagnosis([], tried=[NEAR_MISS]).unexplained)
    assert lines[1] == ("  nothing significant left (1 tried; the strongest: pendulum, sign of "
                        "q2d, 0.01 V, 3 %, z 1.4)")
    assert unexplained_lines(fake_diagnosis([]).unexplained)[1:] == ["  nothing significant left"]
    lines = unexplained_lines(fake_diagnosis([], searched=False).unexplained)
    assert lines[1:] == ["  the remaining gap is within noise (not searched)"]


def test_cli_run_prints_the_unexplained_part(tmp_path, capsys, monkeypatch):
    # The command itself, with the diagnosis replaced by the made-up one.
    t = np.arange(0, 2.0, 1e-3)
    traj = sj.Trajectory(t, np.stack([np.sin(t), 0.1 * np.cos(t)], axis=1), np.sin(3 * t))
    path = sj.write_trajectory(tmp_path / "run.csv", traj)
    diag = fake_diagnosis([COGGING])
    monkeypatch.setattr(diagnose_module, "diagnose", lambda *a, **k: diag)
    from sysid_jax.cli import main

    out, fig = tmp_path / "d.json", tmp_path / "d.png"
    assert main(["diagnose", str(path), "--json", str(out), "--plot", str(fig)]) == 0
    printed = capsys.readouterr().out
    assert "verdict: coulomb_arm" in printed
    assert "the verdict leaves 34 % of the nominal held-out gap" in printed
    assert "  - arm: periodic in q1, 8 per turn" in printed
    assert printed.index("verdict:") < printed.index("unexplained:")
    # A candidate the screen did not refit shows its score and no held-out figures.
    row = next(line for line in printed.splitlines() if line.lstrip().startswith("deadzone"))
    assert "not refitted" in row and "2" in row.split()[1]
    assert json.loads(out.read_text())["unexplained"]["discovered"][0]["joint"] == "arm"
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("found", [[], [COGGING], [COGGING, DRAG]],
                         ids=lambda f: f"{len(f)}-discovered")
def test_figure_has_one_panel_per_discovered_torque(found, tmp_path):
    diag = fake_diagnosis(found)
    fig = _figure(diag, "made up")
    assert len(fig.axes) == 4 + len(found)
    for a, entry in zip(fig.axes[4:], found):
        assert a.get_title().startswith(f"{entry['joint']}: {entry['description'][:20]}")
        scatter = a.lines[0].get_xdata()
        assert len(scatter) == MAX_SCATTER  # 12 000 samples, subsampled
    path = diagnosis_figure(diag, tmp_path / "d.png", title="made up")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_figure_refuses_series_that_do_not_match_the_entries(tmp_path):
    diag = fake_diagnosis([COGGING])
    diag._series["discovered"].append(diag._series["discovered"][0])
    with pytest.raises(ValueError, match="one per discovered torque"):
        diagnosis_figure(diag, tmp_path / "d.png")
    diag._series["discovered"][1:] = [{**diag._series["discovered"][0], "x": np.zeros(3)}]
    diag.unexplained["discovered"].append(DRAG)
    with pytest.raises(ValueError, match=r"of one shape \(samples,\)"):
        diagnosis_figure(diag, tmp_path / "d.png")
    assert not (tmp_path / "d.png").exists()


def test_a_suggested_setting_is_a_flag_on_the_command_line_and_an_argument_in_python():
    # The judging layer returns the setting as data; each front end says it its own way.
    from sysid_jax._judge.evidence import out_of_bounds
    from sysid_jax._judge.findings import continuous_input
    from sysid_jax._model.advice import Setting
    from sysid_jax._model.effects import get_effect
    from sysid_jax._report.diagnosis_text import bound_text, finding_text
    from sysid_jax.cli.flags import flag_words

    negative = {"input_delay": {"value": -5e-4, "std": 1e-5}}
    bound = out_of_bounds(get_effect("input_delay"), negative)
    assert bound.cause == "out_of_bounds" and bound.setting == Setting(
        "hold", "continuous", "read_trajectory")
    python, cli = bound_text(bound), bound_text(bound, flag_words)
    assert 'held (`hold="continuous"` of `read_trajectory`)' in python and "--" not in python
    assert python.startswith("input_delay = -0.0005 < 0: no rig has a negative delay")
    assert "held (--hold continuous), or the input column" in cli
    assert out_of_bounds(get_effect("input_delay"), {"input_delay": {"value": 1e-3,
                                                                     "std": 1e-5}}) is None

    test = lambda d: types.SimpleNamespace(  # noqa: E731
        name="input_delay", params={"input_delay": {"value": d, "std": 1e-5}})
    hold = continuous_input([test(-0.49e-3)], 1e-3, True)
    assert hold.cause == "continuous_input" and hold.evidence["delay"] == -0.49e-3
    assert finding_text(hold, flag_words).endswith("read the files with --hold continuous.")
    assert finding_text(hold).endswith('read the files with `hold="continuous"` of '
                                       "`read_trajectory`.")
    assert continuous_input([test(2e-3)], 1e-3, True) is None
    assert continuous_input([test(-2e-3)], 1e-3, True) is None
    assert continuous_input([test(-0.5e-3)], 1e-3, False) is None  # read as continuous already
