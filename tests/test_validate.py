"""Validation: fit % (MATLAB compare), k-step prediction, resid-style correlation tests, figure."""

from __future__ import annotations

import numpy as np
import pytest

import sysid_jax as sj
from helpers import quantised, reference_rig, unchecked
from sysid_jax._judge.validate import correlations, fit_percent, validate
from sysid_jax._model.effects import CoulombArm
from sysid_jax._model.model import Model
from sysid_jax._report.fit_json import model_from_json, read_fit, write_fit


def test_fit_percent_matches_the_definition():
    y = np.stack([np.sin(np.linspace(0, 6, 200)), np.linspace(0, 1, 200)], axis=1)
    assert np.allclose(fit_percent(y, y), 100.0)
    assert np.allclose(fit_percent(y, np.tile(y.mean(0), (200, 1))), 0.0)
    y_hat = y + 0.1
    expect = 100 * (1 - np.linalg.norm(0.1 * np.ones(200)) / np.linalg.norm(y - y.mean(0), axis=0))
    assert np.allclose(fit_percent(y, y_hat), expect)
    # Rows with NaN (no prediction yet) are left out.
    y_hat[:10] = np.nan
    assert np.all(np.isfinite(fit_percent(y, y_hat)))


def test_correlations_of_white_noise_and_a_delayed_input():
    rng = np.random.default_rng(0)
    n = 20000
    u = rng.standard_normal(n)
    e = rng.standard_normal((n, 1))
    lags, auto, cross, band = correlations(e, u, lags=25, confidence=0.99)
    assert lags[0] == -25 and lags[-1] == 25
    assert band == pytest.approx(2.5758 / np.sqrt(n), rel=1e-4)
    assert auto[0, 25] == pytest.approx(1.0)
    # White and independent: at 99 % and 76 lags, a few exceedances at most by chance.
    assert np.sum(np.abs(auto[0, 26:]) > band) <= 2
    assert np.sum(np.abs(cross[0]) > band) <= 3
    # A residual that contains the input 3 samples late shows at lag +3 only.
    e2 = e[:, 0] + 0.5 * np.concatenate([np.zeros(3), u[:-3]])
    _, _, cross2, _ = correlations(e2[:, None], u, lags=25)
    assert np.argmax(np.abs(cross2[0])) == 25 + 3
    with pytest.raises(ValueError, match="too short"):
        correlations(e[:40], u[:40], lags=25)


@pytest.fixture(scope="module")
def rig():
    params, traj = reference_rig(5.0)
    return params, quantised(traj)


@pytest.mark.statistical
def test_true_model_predicts_and_a_wrong_one_is_detected(rig):
    params, data = rig
    good = validate(params, data)
    assert good.horizon == pytest.approx(0.2) and good.horizon_samples == 200
    # The true model: the k-step prediction error is only the propagated error of the
    # estimated initial velocities (savgol on quantised angles, ~0.01-0.05 rad/s, growing
    # over 0.2 s of a swing through upright): measured 99.6 % (arm) and 98.4 % (pendulum).
    assert np.all(good.fit_prediction > 98.0)
    # ... and the residual does not correlate with the input.
    assert np.all(good.independent)
    # 30 % too much arm damping: worse fit, and residuals correlated with the input.
    theta = np.asarray(params.to_vector()) * np.array([1, 1, 1, 1, 1.3, 1])
    bad = validate(sj.FurutaParams.from_vector(theta), data)
    assert np.all(bad.fit_prediction < good.fit_prediction - 1.0)
    assert not np.any(bad.independent)
    s = bad.to_json()
    assert set(s["fit_prediction_percent"]) == {"arm", "pendulum"}
    assert s["confidence"] == 0.99 and s["horizon_samples"] == 200
    # print() gives the numbers, not array shapes.
    text = str(bad)
    assert "fit % 0.2 s ahead" in text and f"{bad.fit_prediction[0]:.1f}" in text
    assert "shape" not in text and "array" not in text


@pytest.mark.statistical
def test_free_run_and_convention_invariance(rig):
    params, data = rig
    val = validate(params, data, residuals="simulation", horizon=0.05)
    # The free run from a savgol initial velocity tracks the arm for 5 s.
    assert val.fit_simulation[0] > 50.0
    assert val.residuals.shape == (data.n_samples, 2)
    other = data.in_convention(sj.Convention("down", arm_sign=-1, pendulum_sign=-1))
    val2 = validate(params, other, residuals="simulation", horizon=0.05)
    assert np.allclose(val2.fit_simulation, val.fit_simulation, atol=1e-6)


@pytest.mark.statistical
def test_figure_is_written(rig, tmp_path):
    from sysid_jax._report.validation_figure import validation_figure

    params, data = rig
    path = validation_figure(validate(params, data), tmp_path / "val.png", title="reference")
    assert path.exists() and path.stat().st_size > 10_000


def test_model_from_json_forms():
    theta = list(np.asarray(sj.qube_servo2().to_vector()))
    m = model_from_json({"theta": theta, "delay": 0.003,
                         "effects": {"coulomb_arm": {"friction_arm": 0.02},
                                     "input_delay": {}}})
    assert isinstance(m, Model) and np.allclose(m.params.to_vector(), theta)
    assert float(m.delay) == 0.003
    assert m.effect_values() == {"coulomb_arm": {"friction_arm": pytest.approx(0.02)}}
    # Nominal: no delay, no effects; a file from before the delay moved to the top level.
    m = model_from_json({"theta": theta})
    assert float(m.delay) == 0.0 and m.effects == ()
    m = model_from_json({"theta": theta, "diagnostics": {"delay": 0.002}})
    assert float(m.delay) == 0.002
    with pytest.raises(ValueError, match="missing key `params`"):
        model_from_json({"arm_inertia": 1.0})
    with pytest.raises(ValueError, match="`theta` must be six"):
        model_from_json({"theta": [1.0, 2.0]})
    with pytest.raises(ValueError, match="`delay` must be a finite number"):
        model_from_json({"theta": theta, "delay": "3 ms"})
    with pytest.raises(ValueError, match="`effects`: unknown effect 'backlash'"):
        model_from_json({"theta": theta, "effects": {"backlash": {"width": 0.1}}})
    with pytest.raises(ValueError, match="`effects.coulomb_arm`: .*no parameters"):
        model_from_json({"theta": theta, "effects": {"coulomb_arm": {"fc": 0.1}}})
    with pytest.raises(ValueError, match="`effects` must map"):
        model_from_json({"theta": theta, "effects": [0.1]})


def test_write_fit_and_read_fit_round_trip(rig, tmp_path):
    # The file that write_fit writes (the fit's to_json() and more) gives back its model; a
    # file without the parameters is refused with its name and the missing key.
    import json

    params, data = rig
    fit = sj.fit_energy(data, velocity="savgol")
    path = write_fit(tmp_path / "fit.json", fit, files=["a.csv"])
    doc = json.loads(path.read_text())
    assert {"method", "names", "params", "std", "converged", "details"} <= set(doc)
    assert doc["files"] == ["a.csv"] and doc["std"].keys() == doc["params"].keys()
    m = read_fit(path)
    assert np.array_equal(np.asarray(m.params.to_vector()), np.asarray(fit.params.to_vector()))
    assert float(m.delay) == 0.0 and m.effects == ()
    del doc["params"]["coupling"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"fit\.json: missing key `params\.coupling`"):
        read_fit(path)
    with pytest.raises(ValueError, match="`extra` keys"):
        write_fit(tmp_path / "other.json", fit, method="mine")


@pytest.mark.statistical
def test_effects_and_fit_results_are_simulated(rig):
    # A plant with Coulomb friction on the arm, exact velocities: the model that has the
    # effect predicts it to the solver's accuracy (measured 99.99996 %; Tsit5 with 1 ms
    # steps against the 1e-10 reference), the nominal one does not (99.77 / 99.50 %).
    params, data = rig
    effect = CoulombArm(friction_arm=0.03)
    plant = sj.simulate(params, data.t, data.v, effects=[effect])
    right = Model(params, 0.0, (effect,))
    good = validate(right, plant)
    bad = validate(params, plant)
    assert np.all(good.fit_prediction > 99.999)
    assert np.all(bad.fit_prediction < 99.9)

    fit = sj.fit_energy(plant)  # a fit (the Fit protocol) is judged by its model
    assert np.array_equal(validate(fit, plant).fit_prediction,
                          validate(fit.params, plant).fit_prediction)
    with pytest.raises(TypeError, match="read_fit"):
        validate({"params": params.as_dict()}, plant)  # a fit's JSON is read first
    # `delay=` replaces the model's delay and keeps its effects.
    delayed = validate(right, plant, delay=0.002)
    assert np.all(delayed.fit_prediction < 99.9)


@pytest.mark.statistical
def test_kstep_prediction_at_125_hz_and_with_a_delay():
    # On exact (unquantised) data the true model's k-step error is the integrator's alone.
    # At 125 Hz one Tsit5 step per 8 ms sample leaves up to 7.6e-6 rad; the two 4 ms steps of
    # `substeps_for` 7.9e-8 rad (measured, delayed or not), far below an encoder count (3e-3).
    from sysid_jax._data import excitation as excitation
    from sysid_jax._simulate.predict import cut_windows, kstep_errors

    params = sj.qube_servo2()
    t = np.arange(3 * 125 + 1) / 125.0
    v = excitation.make("swing", t)
    model = Model(params, 0.004)  # half a sample: the delay switches between samples
    windows = {}
    for name, m in (("nominal", params), ("delayed", model)):
        exact = sj.simulate(m, t, v)
        # Same shapes for both (margin 2, enough for the delay): one compilation per model.
        windows[name] = cut_windows([sj.Trajectory(exact.t, exact.q, exact.v)], margin=2)
    assert np.max(np.abs(kstep_errors(params, windows["nominal"]))) < 2e-7
    assert np.max(np.abs(kstep_errors(model, windows["delayed"]))) < 2e-7
    assert np.max(np.abs(kstep_errors(params, windows["delayed"]))) > 1e-4
    with pytest.raises(ValueError, match="`margin` >= 2"):
        kstep_errors(model, cut_windows([sj.Trajectory(t, np.zeros((t.size, 2)), v)],
                                        margin=1))


def test_validate_argument_errors():
    # The arguments are checked before anything is simulated: a rig at rest will do.
    params, t = sj.qube_servo2(), np.arange(1001) * 1e-3
    data = sj.Trajectory(t, np.tile([0.0, np.pi], (t.size, 1)), np.zeros(t.size))
    with unchecked(), pytest.raises(ValueError, match="`residuals`"):
        validate(params, data, residuals="free")
    with pytest.raises(TypeError, match="`model`"):
        validate("params", data)
    with pytest.raises(ValueError, match="too few"):
        validate(params, sj.Trajectory(data.t[:50], data.q[:50], data.v[:50]))


@pytest.mark.statistical
def test_cli_validate(rig, tmp_path, capsys):
    import json

    from sysid_jax import cli
    from sysid_jax._data.files import write_trajectory

    params, data = rig
    path = tmp_path / "held_out.csv"
    write_trajectory(path, data)
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps({"theta": np.asarray(params.to_vector()).tolist()}))
    rc = cli.main(["validate", str(path), "--params", str(fit), "--plot",
                   str(tmp_path / "v.png"), "--json", str(tmp_path / "v.json")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "0.2 s-ahead fit %" in printed and "pendulum" in printed
    summary = json.loads((tmp_path / "v.json").read_text())
    assert summary["fit_prediction_percent"]["arm"] > 98.0
    assert (tmp_path / "v.png").stat().st_size > 10_000
    # A parameter file that is not one: exit status 2 and a message naming it.
    bad = tmp_path / "bad.json"
    bad.write_text("{\"theta\": [1, 2]}")
    assert cli.main(["validate", str(path), "--params", str(bad)]) == 2
    assert "bad.json" in capsys.readouterr().err
