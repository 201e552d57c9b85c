"""The diagnosis on data whose effect was withheld from the model (angles only, 2048 counts/rev,
1 kHz, 10 s). Each withheld-effect case costs a full diagnosis (~30-60 s on 2 cores), so only
two run by default; the others carry the slow marker (`pytest -m slow`)."""

import inspect
import json
from functools import cache

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._judge.diagnose import diagnose
from sysid_jax._model.effects import EFFECTS, with_values
from sysid_jax._model.model import Model
from sysid_jax._simulate.predict import cut_windows, kstep_errors
from sysid_jax.datasets import REFERENCE_MAGNITUDE  # noqa: E402
from sysid_jax.datasets import withheld_data as withheld  # noqa: E402

# Test magnitude: 1.5x the reference one, so the premise (the nominal model's held-out error
# at least doubles) holds with margin; checked below, since the test is meaningless without it.
SCALE = 1.5
FAST = {"coulomb_arm"}


@cache
def run(effects: tuple = (), seed: int = 0, kind: str = "swing"):
    data = withheld({e: REFERENCE_MAGNITUDE[e] for e in effects}, seed=seed, kind=kind,
                    scale=SCALE)
    return data, diagnose(data)


def true_model(effects: dict) -> Model:
    """The plant of `withheld(effects)` as the union model the diagnosis fits: every built-in
    effect, those not in `effects` at zero."""
    union = tuple(with_values(e, effects.get(name, [0.0] * len(e.param_names)))
                  for name, e in EFFECTS.items() if not e.shifts_input)
    return Model(sj.qube_servo2(), effects.get("input_delay", (0.0,))[0], union)


@pytest.mark.statistical
@pytest.mark.parametrize(
    "effect",
    [e if e in FAST else pytest.param(e, marks=pytest.mark.slow) for e in REFERENCE_MAGNITUDE],
)
def test_single_effect_is_found(effect):
    # Acceptance 1: the verdict is exactly the withheld effect and the held-out gap shrinks by
    # at least 50 % once it is added.
    data, d = run((effect,))
    assert d.verdict == [effect], d.conclusion
    assert d.final["reduction"] >= 0.5
    # Premise: at this magnitude the effect doubles the held-out k-step error of the nominal
    # (true-parameter) model, measured against the true extended model on the same windows.
    held = sj.Trajectory(data.t[6667:], data.q[6667:], data.v[6667:])
    W = cut_windows([held], margin=52)
    mags = {effect: tuple(np.asarray(REFERENCE_MAGNITUDE[effect]) * SCALE)}
    e0 = kstep_errors(true_model({}), W)
    e1 = kstep_errors(true_model(mags), W)
    assert np.sqrt(np.mean(e0**2) / np.mean(e1**2)) >= 2.0
    # The fitted effect parameter is the withheld one, within 3 of its standard deviations
    # or 10 %.
    row = next(r for r in d.effects if r["name"] == effect)
    value = next(iter(row["params"].values()))
    truth = mags[effect][0]
    assert abs(value["value"] - truth) <= max(3 * (value["std"] or 0), 0.1 * abs(truth))


@pytest.mark.statistical
def test_nothing_withheld_gives_empty_verdict(tmp_path):
    # Acceptance 2 (one seed; the benchmark runs ten and two input kinds): no effect in the
    # plant, no effect in the verdict. The report is complete and JSON-serialisable.
    _, d = run(())
    assert d.verdict == [], d.conclusion
    report = d.to_json()
    for key in ("verdict", "effects", "where", "nominal"):
        assert key in report
    assert len(report["nominal"]["theta"]) == 6
    assert set(report["nominal"]["free_run_fit_percent"]) == {"arm", "pendulum"}
    assert {e["name"] for e in report["effects"]} == set(EFFECTS)
    for e in report["effects"]:
        assert {"name", "gap_before", "gap_after", "reduction", "params", "evidence"} <= set(e)
    (tmp_path / "d.json").write_text(json.dumps(report))
    # Nominal parameters are right when nothing is missing (0.1 %, the shooting fit's bound).
    assert np.max(np.abs(np.asarray(report["nominal"]["theta"])
                         / np.asarray(sj.qube_servo2().to_vector()) - 1)) < 1e-3


@pytest.mark.slow
def test_two_effects_are_both_selected():
    # Acceptance 3: Coulomb friction on the arm plus an input delay: both, and nothing else.
    _, d = run(("coulomb_arm", "input_delay"))
    assert sorted(d.verdict) == ["coulomb_arm", "input_delay"], d.conclusion


@pytest.mark.slow
def test_parameter_shift_is_reported():
    # What the nominal parameters absorbed: with an input offset missing, the nominal fit's
    # parameters move; once the effect is in, they return to the truth.
    _, d = run(("input_offset",))
    true = np.asarray(sj.qube_servo2().to_vector())
    nominal_err = np.max(np.abs(np.asarray(d.nominal["theta"]) / true - 1))
    final_err = np.max(np.abs(np.asarray(d.final["theta"]) / true - 1))
    assert final_err < nominal_err
    assert set(d.final["parameter_shift_from_nominal"]) == set(sj.PARAM_NAMES)


def test_bad_arguments():
    data = withheld(None, seconds=1.0)
    with pytest.raises(ValueError, match="`holdout` must be between 0 and 1"):
        sj.EffectSearch(holdout=1.5)
    with pytest.raises(ValueError, match="unknown effect 'backlash'"):
        sj.EffectSearch(candidates=["backlash"])
    with pytest.raises(ValueError, match="`candidates` is empty"):
        sj.EffectSearch(candidates=[])
    with pytest.raises(TypeError, match="search"):  # said by the checker in the tests
        diagnose(data, search={"holdout": 0.5})
    with pytest.raises(ValueError, match="prediction windows"):
        diagnose(data)


@pytest.mark.parametrize("old", [{"holdout": 0.5}, {"candidates": ["deadzone"]},
                                 {"screen_top": 7, "horizon": 0.1}])
def test_an_old_keyword_names_its_new_home(old):
    # The settings moved into one object; a call written for the keyword list says where.
    data = withheld(None, seconds=1.0)
    with pytest.raises(TypeError, match=r"diagnose\(\.\.\., search=EffectSearch\(") as err:
        diagnose(data, **old)
    assert all(f"`{k}`" in str(err.value) for k in old)


def test_the_signature_is_short_and_the_defaults_live_in_the_settings():
    params = inspect.signature(sj.diagnose).parameters
    assert len(params) <= 6
    assert list(params) == ["data", "start", "search", "progress"]
    assert params["search"].default == sj.EffectSearch()
    assert sj.EffectSearch().holdout == pytest.approx(1 / 3) and sj.EffectSearch().horizon == 0.2


def test_cli_refuses_short_data_and_writes_nothing(tmp_path, capsys):
    from sysid_jax.cli import main

    path = sj.write_trajectory(tmp_path / "short.csv", withheld(None, seconds=1.0))
    out = tmp_path / "d.json"
    assert main(["diagnose", str(path), "--json", str(out)]) == 2
    assert "prediction windows" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    from sysid_jax.cli import main

    path = sj.write_trajectory(tmp_path / "run.csv",
                               withheld({"input_delay": REFERENCE_MAGNITUDE["input_delay"]},
                                        scale=SCALE))
    out, fig = tmp_path / "d.json", tmp_path / "d.png"
    assert main(["diagnose", str(path), "--json", str(out), "--plot", str(fig)]) == 0
    report = json.loads(out.read_text())
    assert report["verdict"] == ["input_delay"]
    assert fig.stat().st_size > 10_000
