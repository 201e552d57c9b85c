"""The twins with effects outside the library (benchmarks/outside.py) and the scoring of the
discovery benchmark (benchmarks/bench_diagnose.py --outside)."""

import json
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._model.effects import COULOMB_EPS
from sysid_jax._model.model import Model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_diagnose  # noqa: E402
import outside  # noqa: E402

# States (q1, q2, q1d, q2d, v) that reach every branch: both signs of every variable, the
# Stribeck region |q1d| < 1 and beyond it, |v| above and below the saturation's 2.5 V.
STATES = [(0.3, 3.0, 0.2, -4.0, 1.0), (-1.7, -0.5, -2.5, 12.0, -3.7),
          (4.0, 0.1, 0.7, 0.0, 3.1), (0.0, 2.0, -0.04, 25.0, -0.2)]


def _formula(name, p, q1, q2, q1d, q2d, v):
    """(voltage seen, arm torque, pendulum torque) written out with NumPy."""
    if name == "cogging":
        return v, p[0] * np.sin(8 * q1) + p[1] * np.cos(8 * q1), 0.0
    if name == "amplifier_saturation":
        return v - p[0] * (v - np.clip(v, -2.5, 2.5)), 0.0, 0.0
    if name == "arm_drag":
        return v, -p[0] * q1d * abs(q1d), 0.0
    if name == "arm_stribeck":
        return v, -p[0] * np.exp(-(q1d / 1.0) ** 2) * np.tanh(q1d / COULOMB_EPS), 0.0
    if name == "pendulum_drag":
        return v, 0.0, -p[0] * q2d * abs(q2d)
    if name == "cable_torque":
        return v, -p[0] * q1**3, 0.0
    raise AssertionError(name)


EFFECTS = {
    "cogging": outside.Cogging(0.03, -0.02),
    "amplifier_saturation": outside.AmplifierSaturation(0.7),
    "arm_drag": outside.ArmDrag(0.002),
    "arm_stribeck": outside.ArmStribeck(0.1),
    "pendulum_drag": outside.PendulumDrag(0.0005),
    "cable_torque": outside.CableTorque(0.003),
}


def test_every_outside_effect_is_tested_and_has_a_truth():
    assert set(EFFECTS) == set(outside.OUTSIDE_MAGNITUDE) == set(outside.TRUTH)
    for name, effect in EFFECTS.items():
        assert effect.name == name
        assert len(effect.param_scales) == len(effect.param_names)
        truth = outside.TRUTH[name]
        assert truth.joint in ("arm", "pendulum")
        assert truth.feature in ("q1", "q2", "q1d", "q2d", "v")


@pytest.mark.parametrize("name", list(EFFECTS))
def test_terms_equal_the_formula(name):
    # The same arithmetic in float64 on both sides: agreement to a few ulps (rtol 1e-12).
    effect = EFFECTS[name]
    p = [float(x) for x in effect.values().values()]
    for q1, q2, q1d, q2d, v in STATES:
        got = effect.terms(jnp.array([q1, q2]), jnp.array([q1d, q2d]), jnp.asarray(v))
        want = _formula(name, p, q1, q2, q1d, q2d, v)
        np.testing.assert_allclose([float(got.u), float(got.arm_torque),
                                    float(got.pendulum_torque)], want, rtol=1e-12,
                                   atol=1e-15)
        assert float(got.pendulum_inertia) == 0.0


@pytest.mark.parametrize("name", list(EFFECTS))
def test_nested_at_zero(name):
    # At zero parameters the model is exactly the nominal one (bit for bit: every term is a
    # product with an exact zero), and the effect is not a no-op at its test parameters.
    zero = type(EFFECTS[name])()
    params = sj.qube_servo2()
    nominal, with_zero = Model(params), Model(params, 0.0, (zero,))
    with_effect = Model(params, 0.0, (EFFECTS[name],))
    for q1, q2, q1d, q2d, v in STATES:
        x, u = jnp.array([q1, q2, q1d, q2d]), jnp.asarray(v)
        np.testing.assert_array_equal(with_zero.vector_field(x, u), nominal.vector_field(x, u))
    moved = [not np.array_equal(with_effect.vector_field(jnp.array(s[:4]), jnp.asarray(s[4])),
                                nominal.vector_field(jnp.array(s[:4]), jnp.asarray(s[4])))
             for s in STATES]
    assert any(moved)


def test_saturation_is_a_hard_clip_at_full_compression():
    sat = outside.AmplifierSaturation(1.0)
    for v in (-6.0, -2.5, 0.3, 2.4, 4.0):
        got = sat.terms(jnp.zeros(2), jnp.zeros(2), jnp.asarray(v)).u
        assert float(got) == pytest.approx(np.clip(v, -2.5, 2.5), abs=1e-15)


def test_unknown_kind_says_which_exist():
    with pytest.raises(ValueError, match="the outside effects are"):
        outside.outside_data("backlash", seed=0)
    with pytest.raises(ValueError, match="the outside effects are"):
        outside.outside_effect("backlash", 1.0, np.random.default_rng(0))


def test_cogging_phase_varies_with_the_seed_at_fixed_amplitude():
    a = [outside.outside_effect("cogging", 0.05, np.random.default_rng([s, 1]))
         for s in range(4)]
    amp = [np.hypot(float(e.cogging_sin), float(e.cogging_cos)) for e in a]
    np.testing.assert_allclose(amp, 0.05, rtol=1e-12)
    assert len({round(float(e.cogging_sin), 12) for e in a}) == 4


SHORT = 1.0  # [s]: the data tests simulate 1 s, enough to tell records apart


@pytest.mark.statistical  # end to end: twin simulations
def test_outside_data_is_deterministic_and_varies_with_the_seed():
    a = outside.outside_data("arm_drag", seed=3, input="multisine", seconds=SHORT)
    b = outside.outside_data("arm_drag", seed=3, input="multisine", seconds=SHORT)
    c = outside.outside_data("arm_drag", seed=4, input="multisine", seconds=SHORT)
    assert a.qd is None and a.q.shape == (1001, 2)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)
    assert not np.array_equal(a.v, c.v)  # other input phases
    step = 2 * np.pi / outside.COUNTS_PER_REV
    # Quantised: every sample on the grid of its first one (float64 rounding ~1e-12 counts).
    frac = np.mod((np.asarray(a.q) - np.asarray(a.q)[0]) / step + 0.5, 1.0) - 0.5
    assert np.abs(frac).max() < 1e-6


@pytest.mark.statistical  # end to end: twin simulations
def test_scale_zero_is_the_nominal_twin():
    # The effect's draws come from their own stream: at scale 0 the record is
    # `withheld_data(None)`'s, sample for sample (exact zeros in the vector field).
    a = outside.outside_data("cogging", seed=5, scale=0.0, input="swing", seconds=SHORT)
    b = sj.datasets.withheld_data(None, seed=5, kind="swing", seconds=SHORT)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.v, b.v)
    c = outside.outside_data("cogging", seed=5, scale=1.0, input="swing", seconds=SHORT)
    assert not np.array_equal(a.q, c.q)


# ------------------------------------------------------------------ the benchmark's scoring

ENTRY = {"joint": "arm", "features": ["q1", "q1d"], "description": "", "reduction": 0.6,
         "terms": []}


def test_discovered_needs_joint_feature_and_reduction():
    truth = outside.Truth("arm", "q1")
    ok = bench_diagnose.is_discovered
    assert ok([ENTRY], truth)
    assert not ok([], truth)
    assert not ok([{**ENTRY, "joint": "pendulum"}], truth)
    assert not ok([{**ENTRY, "features": ["q1d"]}], truth)
    assert not ok([{**ENTRY, "reduction": 0.49}], truth)
    assert ok([{**ENTRY, "reduction": 0.49}, {**ENTRY, "reduction": 0.5}], truth)


class _FakeDiagnosis:
    verdict: list = []

    def __init__(self, report):
        self.report = report

    def to_json(self):
        return self.report


def test_a_report_without_unexplained_is_an_error_of_its_run(monkeypatch):
    # Until the discovery lands, each run's line says so; the benchmark goes on.
    monkeypatch.setattr(outside, "outside_data", lambda *a, **k: None)
    monkeypatch.setattr(bench_diagnose, "diagnose",
                        lambda data: _FakeDiagnosis({"verdict": []}))
    r = bench_diagnose.run_outside("cogging", 0, "swing")
    assert r["correct"] is False and "no 'unexplained' entry" in r["error"]
    with pytest.raises(KeyError, match="lacks 'discovered'"):
        bench_diagnose.unexplained({"unexplained": {"gap_share": 0.5}})


def _fake_pendulum_drag_found(monkeypatch):
    """Every run's diagnosis finds a pendulum drag (no data simulated, nothing fitted)."""
    found = {"gap_share": 0.2, "discovered": [{**ENTRY, "features": ["q2d"],
                                               "joint": "pendulum"}]}
    monkeypatch.setattr(outside, "outside_data", lambda *a, **k: None)
    monkeypatch.setattr(bench_diagnose, "withheld", lambda *a, **k: None)
    monkeypatch.setattr(bench_diagnose, "diagnose",
                        lambda data: _FakeDiagnosis({"unexplained": found}))


def test_runs_are_scored_against_the_truth(monkeypatch):
    _fake_pendulum_drag_found(monkeypatch)
    assert bench_diagnose.run_outside("pendulum_drag", 0, "swing")["correct"]
    assert not bench_diagnose.run_outside("arm_drag", 0, "swing")["correct"]
    null = bench_diagnose.run_outside(None, 0, "swing", library="coulomb_arm")
    assert not null["correct"] and null["verdict_correct"] is False
    assert null["gap_share"] == 0.2


# ------------------------------------------------------------------ the twins' strength

@pytest.mark.slow
@pytest.mark.parametrize("name, kind", [("cogging", "multisine"), ("pendulum_drag", "multisine")])
def test_reference_magnitude_leaves_a_gap_twice_the_floor(name, kind):
    # Premise of the discovery benchmark: at the reference magnitude the *fitted* nominal
    # model's held-out k-step MSE exceeds the noise floor by at least twice the floor (the
    # gap a discovery is asked to halve), measured as the diagnosis measures it.
    mse, floor = outside.nominal_ratio(outside.outside_data(name, seed=0, input=kind))
    assert mse - floor >= 2 * floor, (mse, floor)


def test_table_counts_per_effect_input_and_null(monkeypatch, tmp_path, capsys):
    _fake_pendulum_drag_found(monkeypatch)
    runs = [bench_diagnose.run_outside("pendulum_drag", s, k)
            for s, k in [(0, "swing"), (1, "multisine"), (2, "swing")]]
    runs += [bench_diagnose.run_outside("arm_drag", 0, "swing"),
             bench_diagnose.run_outside(None, 0, "swing")]
    path = tmp_path / "r.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in runs) + "\n")
    bench_diagnose.main(["--table", str(path)])
    out = capsys.readouterr().out
    mag = outside.OUTSIDE_MAGNITUDE
    assert (f"| pendulum_drag | pendulum, q2d | {mag['pendulum_drag']:g} | 2/2 | 1/1 | 3/3 | "
            "0.60 | 0 |") in out
    assert f"| arm_drag | arm, q1d | {mag['arm_drag']:g} | 0/1 | - | 0/1 | 0.00 | 0 |" in out
    assert "| null: nothing withheld | - | - | 0/1 | - | 0/1 (nothing discovered)" in out


def test_outside_mode_runs_every_case_and_summarises(monkeypatch, capsys):
    # With a diagnosis that lacks "unexplained" (today's), every run is an error of its own
    # line and the summary still comes: nothing discovered, nulls not credited.
    monkeypatch.setattr(outside, "outside_data", lambda *a, **k: None)
    monkeypatch.setattr(bench_diagnose, "withheld", lambda *a, **k: None)
    monkeypatch.setattr(bench_diagnose, "diagnose", lambda data: _FakeDiagnosis({}))
    calls = []

    def fake_run(cmd, env, **kw):  # the new-process runs: one works, one fails
        calls.append((json.loads(cmd[cmd.index("--case") + 1]), env["SYSID_JAX_PROGRAMS"]))
        if env["SYSID_JAX_PROGRAMS"] == "on":
            return subprocess.CompletedProcess(cmd, 0, 'noise\n{"seconds": 12.5}\n', "")
        return subprocess.CompletedProcess(cmd, 1, "", "Traceback ...\nMemoryError")

    monkeypatch.setattr(bench_diagnose.subprocess, "run", fake_run)
    bench_diagnose.main(["--outside", "--quick", "--effects", "cable_torque,cogging"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    runs, first, summary = lines[:-3], lines[-3:-1], lines[-1]
    # the first case again, in a new process with and without the kept programs
    assert calls == [(["cable_torque", 200, "multisine", None], "on"),
                     (["cable_torque", 200, "multisine", None], "off")]
    assert [r["mode"] for r in first] == ["first_run"] * 2
    assert first[0]["seconds"] == 12.5 and "MemoryError" in first[1]["error"]
    assert summary["first_run_seconds"] == {"on": 12.5, "off": None}
    assert len(runs) == 2 * 2 + 4 + 4 and all("error" in r for r in runs)
    assert [r["input"] for r in runs if r["effect"] == "cable_torque"] == ["multisine"] * 2
    assert [r["input"] for r in runs if r["effect"] == "cogging"] == ["swing", "multisine"]
    assert summary["errors"] == len(runs)
    assert summary["effects"]["cogging"]["discovered"] == "0/2"
    assert summary["null_library"] == {"library": "coulomb_arm", "empty": "0/4",
                                       "verdict_correct": "0/4"}
    with pytest.raises(SystemExit, match="not outside effects"):
        bench_diagnose.main(["--outside", "--effects", "coulomb_arm"])
