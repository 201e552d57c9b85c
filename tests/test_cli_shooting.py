"""The command line around the shooting fit: `--estimate-delay` and `--effects`, the delay and
effects in the fit JSON, `validate`/`diagnose --params` reading the whole model, and every way
a fit fails (one line on stderr, non-zero status, nothing written).

The estimators are replaced by stand-ins (modules in `sys.modules`), so these tests take
milliseconds and do not depend on the real fits; `test_cli.py` runs those end to end.
"""

from __future__ import annotations

import json
import sys
import types
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sysid_jax._data.files import write_trajectory
from sysid_jax._estimate.shooting import MultipleShooting, ShootingFit
from sysid_jax._model.effects import EFFECTS, with_values
from sysid_jax._model.model import PARAM_NAMES, FurutaParams, Model, qube_servo2
from sysid_jax._model.trajectory import Trajectory
from sysid_jax.cli import main

DELAY = 0.004  # [s] of the stand-in fit's model
FRICTION = 0.02


def _model(theta=None, delay=DELAY, friction=FRICTION) -> Model:
    params = qube_servo2() if theta is None else FurutaParams.from_vector(theta)
    effect = with_values(EFFECTS["coulomb_arm"], {"friction_arm": friction})
    return Model(params, delay, (effect,))


def _Fit(model: Model) -> ShootingFit:
    """A `ShootingFit` as the solver would return it for `model` (std 1e-4 s of the delay and
    1e-3 of the friction, the six parameters' 1e-6)."""
    names = (*PARAM_NAMES, "input_delay", "friction_arm")
    return ShootingFit(
        model=model, covariance=np.diag([1e-12] * 6 + [1e-8, 1e-6]),
        covariance_hac=np.diag([1e-12] * 6 + [1e-8, 1e-6]), segment_states=jnp.zeros((1, 4)),
        cost=jnp.asarray(1e-6), residual_rms=jnp.asarray(1e-3), continuity_rms=jnp.asarray(0.0),
        n_steps=3, result=0, message="converged", estimated=names, weak=(),
        segment_samples=32, names=names)


class _Shooting:
    """A stand-in `sysid_jax._estimate.shooting`: records each call, returns `result` or
    raises it."""

    class ConvergenceError(RuntimeError):
        pass

    def __init__(self):
        self.calls: list[dict] = []
        self.result: object = _Fit(_model())
        self.warn = False

    def fit_shooting(self, trajectories, **kwargs):
        self.calls.append(kwargs)
        self.trajectories = trajectories
        if self.warn:
            warnings.warn("a warning raised before the failure", stacklevel=2)
        if isinstance(self.result, BaseException):
            raise self.result
        return self.result


@pytest.fixture
def shooting(monkeypatch) -> _Shooting:
    stub = _Shooting()
    module = types.ModuleType("sysid_jax._estimate.shooting")
    module.ConvergenceError = stub.ConvergenceError
    module.MultipleShooting = MultipleShooting
    module.fit_shooting = stub.fit_shooting
    monkeypatch.setitem(sys.modules, "sysid_jax._estimate.shooting", module)
    return stub


@pytest.fixture
def data(tmp_path) -> Path:
    """0.3 s of a gently moving rig at 1 kHz (read through the real file reader)."""
    t = np.arange(301) / 1000.0
    q = np.stack([0.2 * np.sin(5 * t), np.pi + 0.1 * np.cos(7 * t)], axis=1)
    return write_trajectory(tmp_path / "data.csv", Trajectory(t, q, np.sin(3 * t)))


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _fails_cleanly(rc: int, err: str, tmp_path: Path, data: Path) -> str:
    """The contract of every failure: non-zero, one stderr line, no traceback, no file."""
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert sorted(tmp_path.iterdir()) == [data]  # no JSON, no plot, no temporary file
    return lines[0]


# ------------------------------------------------------------------------------------ fit flags


def test_flags_pass_through_and_json_has_delay_and_effects(shooting, data, tmp_path, capsys):
    out = tmp_path / "fit.json"
    rc, stdout, err = _run(capsys, "fit", str(data), "--method", "shooting", "--estimate-delay",
                           "--effects", "coulomb_arm, deadzone", "--json", str(out))
    assert rc == 0, err
    (call,) = shooting.calls
    assert call["solver"].estimate_delay is True
    assert call["effects"] == ("coulomb_arm", "deadzone")
    record = json.loads(out.read_text())
    assert record["delay"] == pytest.approx(DELAY)
    assert record["effects"] == {"coulomb_arm": {"friction_arm": pytest.approx(FRICTION)}}
    assert record["params"] == pytest.approx(qube_servo2().as_dict())
    assert record["std"]["friction_arm"] == pytest.approx(1e-3) and record["converged"]
    # The table shows the delay in ms (and its std in ms) and the effect's parameter.
    assert any(line.split()[:3] == ["input_delay", "4.000000e+00", "1.0e-01"]
               for line in stdout.splitlines()), stdout
    assert "coulomb_arm.friction_arm" in stdout and "2.000000e-02" in stdout
    assert "input delay 4 ms" in stdout and "effects coulomb_arm" in stdout


def test_the_fit_protocol():
    # Both fits offer the same names; to_json() is their one serialiser, same top-level keys.
    import sysid_jax as sj

    fit = _Fit(_model())
    assert isinstance(fit, sj.Fit) and issubclass(sj.EnergyFit, sj.Fit)
    assert isinstance(fit.std, np.ndarray) and fit.std.shape == (len(fit.names),)
    assert isinstance(fit.covariance, np.ndarray) and fit.converged is True
    doc = fit.to_json()
    assert set(doc) == {"method", "names", "params", "delay", "effects", "std", "std_kind",
                        "covariance", "converged", "physical", "violations", "details"}
    assert doc["std_kind"] == "std (white residuals)" and len(doc["covariance"]) == 8
    assert doc["method"] == "shooting" and doc["std"]["input_delay"] == pytest.approx(1e-4)
    assert doc["delay"] == pytest.approx(DELAY) and json.loads(json.dumps(doc)) == doc


@pytest.mark.parametrize(
    "flags, estimate_delay, effects",
    [([], False, ()),
     (["--estimate-delay"], True, ()),
     (["--effects", "input_delay"], True, ()),  # input_delay is --estimate-delay
     (["--effects", "input_delay,arm_spring,arm_spring"], True, ("arm_spring",))],
)
def test_effects_option(shooting, data, capsys, flags, estimate_delay, effects):
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", *flags)
    assert rc == 0, err
    (call,) = shooting.calls
    assert call["solver"].estimate_delay is estimate_delay and call["effects"] == effects


@pytest.mark.parametrize("spec", ["coulomb_arm,backlash", " , "])
def test_unknown_effect_lists_the_valid_ones(shooting, data, tmp_path, capsys, spec):
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--effects", spec,
                      "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert line.startswith("sysid-jax: error: --effects: ")
    assert ("backlash" in line) == ("backlash" in spec)
    assert all(name in line for name in EFFECTS)
    assert not shooting.calls


def test_ways_out_pass_through(shooting, data, tmp_path, capsys):
    # Issue "Real rigs, part 3", build item 6 and 4: --start, --fix, --max-steps, --segment,
    # --prior and --prior-spread reach the fit as its arguments.
    start = tmp_path / "start.json"
    start.write_text(json.dumps(_Fit(_model(delay=0.0)).to_json()))
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--start", str(start),
                      "--fix", "pendulum_damping, arm_damping", "--max-steps", "300",
                      "--segment", "0.1", "--prior", "preset", "--prior-spread", "0.3")
    assert rc == 0, err
    (call,) = shooting.calls
    solver = call["solver"]
    assert call["fixed"] == ("pendulum_damping", "arm_damping")
    assert solver.max_steps == 300 and solver.segment == 0.1
    assert solver.prior_spread == 0.3
    assert solver.prior.params.as_dict() == pytest.approx(qube_servo2().as_dict())
    assert call["start"].params.as_dict() == pytest.approx(qube_servo2().as_dict())
    shooting.calls.clear()
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--start", "preset",
                      "--segment", "auto")
    assert rc == 0, err
    (call,) = shooting.calls
    assert call["solver"].segment == "auto" and call["start"].params.as_dict() == pytest.approx(
        qube_servo2().as_dict())


@pytest.mark.parametrize("flags, words", [
    (["--max-steps", "0"], ["--max-steps", "at least 1"]),
    (["--segment", "-0.1"], ["--segment", "positive"]),
    (["--segment", "long"], ["--segment", "seconds or auto"]),
    (["--prior", "preset", "--prior-spread", "0"], ["--prior-spread", "positive"]),
    (["--start", "nowhere.json"], ["--start", "nowhere.json", "no such file"]),
    (["--fix", " , "], ["--fix"]),
])
def test_ways_out_refuse_bad_values(shooting, data, tmp_path, capsys, flags, words):
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", *flags,
                      "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert all(w in line for w in words), line
    assert "`" not in line.replace("`diagnose`", "")  # no Python argument names
    assert not shooting.calls


def test_ways_out_need_the_shooting_fit(shooting, data, tmp_path, capsys):
    rc, _, err = _run(capsys, "fit", str(data), "--prior", "preset", "--max-steps", "9",
                      "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert "--max-steps, --prior need --method shooting" in line


def test_a_convergence_failure_says_what_to_try_in_flags(shooting, data, tmp_path, capsys):
    # The fit's own account (where it fits worst, what moved), then the flags to try, once
    # each: no Python argument names, no repeated text.
    import dataclasses

    failed = dataclasses.replace(
        _Fit(_model()), result=1, message="the maximum number of steps was reached while the "
        "cost still falls after 100 steps. Worst-fitting segments: experiment 0 at 2.50 s "
        "(0.3 rad) (median 0.01 rad).")
    shooting.result = shooting.ConvergenceError("the shooting fit did not converge: x")
    shooting.result.fit = failed
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting",
                      "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert line.count("did not converge") == 1 and "Worst-fitting segments" in line
    for flag in ("--start", "--segment", "--max-steps", "--prior", "--effects"):
        assert flag in line
    assert "`start`" not in line and "max_steps" not in line


def test_crop_keeps_the_window(shooting, data, capsys):
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--crop", "0.1:0.2")
    assert rc == 0, err
    with pytest.raises(SystemExit) as exit_:
        _run(capsys, "fit", str(data), "--crop", "0.25:0.2")
    assert exit_.value.code == 2 and "T1 must be after T0" in capsys.readouterr().err
    rc, _, err = _run(capsys, "fit", str(data), "--crop", "5:")
    assert rc == 2 and "--crop 5:inf keeps 0 samples" in err and "0 to 0.3 s" in err


@pytest.mark.parametrize("flags", [["--estimate-delay"], ["--effects", "coulomb_arm"],
                                   ["--estimate-delay", "--effects", "deadzone"]])
def test_shooting_flags_are_refused_with_the_energy_fit(shooting, data, tmp_path, capsys,
                                                         flags):
    rc, _, err = _run(capsys, "fit", str(data), *flags, "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert "need --method shooting" in line or "needs --method shooting" in line
    assert all(f in line for f in flags if f.startswith("--"))


# ------------------------------------------------------------------------------------ failures


def _nan_theta():
    theta = np.asarray(qube_servo2().to_vector()).copy()
    theta[2] = np.nan
    return _Fit(_model(theta))


FAILURES = {
    "convergence": (lambda s: s.ConvergenceError("segments 4-6 diverged; pendulum_damping "
                                                 "undetermined"),
                    ["did not converge", "segments 4-6", "pendulum_damping", "convention"]),
    "xla_oom": (lambda s: jax.errors.JaxRuntimeError(
        "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 68719476736 bytes.\n"
        "BufferAssignment OOM Debugging.\n" + "buffer 123: 1 GiB\n" * 50),
        ["out of memory", "RESOURCE_EXHAUSTED", "fewer files", "--method energy"]),
    "memory_error": (lambda s: MemoryError(), ["out of memory", "fewer files"]),
    "nan_theta": (lambda s: _nan_theta(), ["NaN or infinite", "coupling", "--pendulum-zero"]),
    "inf_delay": (lambda s: _Fit(_model(delay=np.inf)), ["input_delay", "units"]),
    "nan_effect": (lambda s: _Fit(_model(friction=np.nan)), ["coulomb_arm.friction_arm"]),
}


@pytest.mark.parametrize("kind", FAILURES)
@pytest.mark.parametrize("warn", [False, True])
def test_every_shooting_failure_is_one_line(shooting, data, tmp_path, capsys, kind, warn):
    make, words = FAILURES[kind]
    shooting.result, shooting.warn = make(shooting), warn
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--estimate-delay",
                      "--effects", "coulomb_arm", "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert rc == 2 and line.startswith("sysid-jax: error: ")
    for word in words:
        assert word in line
    assert len(line) < 400  # the XLA buffer dump is not repeated


def test_warnings_of_a_successful_fit_are_shown(shooting, data, capsys):
    shooting.warn = True
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting")
    assert rc == 0 and "sysid-jax: warning: a warning raised before the failure" in err


def test_other_errors_keep_their_traceback(shooting, data):
    # A bug (not a failure of the fit) must stay visible.
    shooting.result = RuntimeError("an internal error")
    with pytest.raises(RuntimeError, match="an internal error"):
        main(["fit", str(data), "--method", "shooting"])


def test_debug_shows_the_traceback_and_keeps_the_status(shooting, data, capsys):
    shooting.result = shooting.ConvergenceError("no luck")
    rc, _, err = _run(capsys, "--debug", "fit", str(data), "--method", "shooting")
    assert rc == 2 and "Traceback" in err and "ConvergenceError: no luck" in err
    assert err.strip().splitlines()[-1].startswith("sysid-jax: error:") and "no luck" in err


def test_interrupted_fit(shooting, data, tmp_path, capsys):
    shooting.result = KeyboardInterrupt()
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting",
                      "--json", str(tmp_path / "fit.json"))
    assert rc == 130
    assert _fails_cleanly(rc, err, tmp_path, data) == "sysid-jax: interrupted; nothing written"


# ---------------------------------------------------------------------- validate and diagnose


class _Validate:
    """A stand-in `sysid_jax._judge.validate`: records the model `validate` gets."""

    def __init__(self):
        self.models: list = []

    def validate(self, model, data, **kwargs):
        self.models.append((model, kwargs))
        per_joint = {"arm": 90.0, "pendulum": 80.0}
        summary = {"fit_simulation_percent": per_joint, "fit_prediction_percent": per_joint,
                   "max_abs_autocorrelation": {"arm": 0.1, "pendulum": 0.2},
                   "max_abs_crosscorrelation": {"arm": 0.1, "pendulum": 0.2},
                   "white": {"arm": True, "pendulum": False},
                   "independent_of_input": {"arm": True, "pendulum": True},
                   "n_samples": 301}
        return types.SimpleNamespace(to_json=lambda: summary, horizon=0.2, confidence=0.99,
                                     band=0.15)


def _install(monkeypatch, name: str, stub) -> None:
    module = types.ModuleType(f"sysid_jax.{name}")
    for attr in dir(stub):
        if not attr.startswith("_"):
            setattr(module, attr, getattr(stub, attr))
    monkeypatch.setitem(sys.modules, f"sysid_jax.{name}", module)


def _fit_json(path: Path, form: str = "params") -> Path:
    theta = ({"params": qube_servo2().as_dict()} if form == "params"
             else {"theta": np.asarray(qube_servo2().to_vector()).tolist()})
    path.write_text(json.dumps({
        **theta, "delay": DELAY, "effects": {"coulomb_arm": {"friction_arm": FRICTION}},
        "method": "shooting"}))
    return path


@pytest.mark.parametrize("form", ["params", "theta"])
def test_validate_reads_the_whole_model(monkeypatch, data, tmp_path, capsys, form):
    # Both the fit JSON written now (`params` by name) and the older one (`theta` list).
    stub = _Validate()
    _install(monkeypatch, "_judge.validate", stub)
    params = _fit_json(tmp_path / "fit.json", form)
    out = tmp_path / "val.json"
    rc, stdout, err = _run(capsys, "validate", str(data), "--params", str(params),
                           "--json", str(out))
    assert rc == 0, err
    ((model, kwargs),) = stub.models
    assert isinstance(model, Model) and float(model.delay) == pytest.approx(DELAY)
    assert "delay" not in kwargs  # the model's own delay is used
    assert model.effect_values() == {"coulomb_arm": {"friction_arm": pytest.approx(FRICTION)}}
    assert np.allclose(model.params.to_vector(), qube_servo2().to_vector())
    record = json.loads(out.read_text())
    assert record["delay_s"] == pytest.approx(DELAY) and "coulomb_arm" in record["effects"]
    assert "input delay 4 ms, effects coulomb_arm" in stdout


@pytest.mark.parametrize("spec", ["[1, 2, 3, 4, 5, 6]", '{"gravity_moment": 0.35}'])
def test_validate_plain_params_give_a_nominal_model(monkeypatch, data, capsys, spec):
    stub = _Validate()
    _install(monkeypatch, "_judge.validate", stub)
    rc, _, err = _run(capsys, "validate", str(data), "--params", spec)
    assert rc == 0, err
    ((model, _),) = stub.models
    assert float(model.delay) == 0.0 and model.effects == ()
    assert float(model.params.to_vector()[3]) == (4.0 if spec.startswith("[") else 0.35)


def test_validate_missing_params_file(monkeypatch, data, tmp_path, capsys):
    _install(monkeypatch, "_judge.validate", _Validate())
    rc, _, err = _run(capsys, "validate", str(data), "--params", str(tmp_path / "nope.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert "nope.json" in line and "no such file" in line


def test_validate_params_file_without_parameters(monkeypatch, data, tmp_path, capsys):
    _install(monkeypatch, "_judge.validate", _Validate())
    bad = tmp_path / "fit.json"
    bad.write_text(json.dumps({"params": {"arm_inertia": 1.0}, "method": "energy"}))
    rc, _, err = _run(capsys, "validate", str(data), "--params", str(bad))
    assert rc == 2 and "fit.json" in err and "missing key `params.pendulum_inertia`" in err


class _Diagnose:
    def __init__(self, result=None):
        self.calls: list[dict] = []
        self.result = result

    def diagnose(self, trajs, **kwargs):
        self.calls.append(kwargs)
        if isinstance(self.result, BaseException):
            raise self.result
        record = dict(
            effects=[], verdict=[], conclusion="nothing to add",
            where={"strongest_regions": []}, seconds=1.0,
            unexplained={"gap_share": 0.0, "searched": False, "discovered": [], "tried": []})
        return types.SimpleNamespace(**record, to_json=lambda advice=None: dict(record))


@pytest.mark.parametrize("with_params", [False, True])
def test_diagnose_params_start_the_fits(monkeypatch, data, tmp_path, capsys, with_params):
    stub = _Diagnose()
    _install(monkeypatch, "_judge.diagnose", stub)
    extra = ["--params", str(_fit_json(tmp_path / "fit.json"))] if with_params else []
    out = tmp_path / "diag.json"
    rc, _, err = _run(capsys, "diagnose", str(data), "--json", str(out), *extra)
    assert rc == 0, err
    (call,) = stub.calls
    assert ("start" in call) == with_params
    if with_params:
        assert isinstance(call["start"], Model)
        assert float(call["start"].delay) == pytest.approx(DELAY)
    assert json.loads(out.read_text())["files"] == [str(data)]


@pytest.mark.parametrize("failure, rc_want, words", [
    (KeyboardInterrupt(), 130, ["interrupted; nothing written"]),
    (MemoryError(), 2, ["out of memory"]),
    (jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: out of memory"), 2, ["out of memory"]),
])
def test_diagnose_failures_are_one_line(monkeypatch, data, tmp_path, capsys, failure, rc_want,
                                        words):
    _install(monkeypatch, "_judge.diagnose", _Diagnose(failure))
    rc, _, err = _run(capsys, "diagnose", str(data), "--json", str(tmp_path / "diag.json"),
                      "--plot", str(tmp_path / "diag.png"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert rc == rc_want and all(w in line for w in words)


def test_the_advice_names_other_values_than_those_given(shooting, data, tmp_path, capsys):
    # A flag the user gave is not suggested again as if it were new.
    import dataclasses

    failed = dataclasses.replace(_Fit(_model()), result=1,
                                 message="the cost still falls after 100 steps")
    shooting.result = shooting.ConvergenceError("the shooting fit did not converge: x")
    shooting.result.fit = failed
    rc, _, err = _run(capsys, "fit", str(data), "--method", "shooting", "--start", "preset",
                      "--segment", "0.1", "--json", str(tmp_path / "fit.json"))
    line = _fails_cleanly(rc, err, tmp_path, data)
    assert "another --start than preset" in line and "--start preset or" not in line
    assert "a shorter --segment than 0.1" in line and "(0.1)" not in line
    assert "--prior preset" in line


def test_a_log_without_its_first_command_is_named(shooting, tmp_path, capsys):
    # The arm turns steadily while the logged input is still 0 (the logger starts with the
    # first command it hears): the command says so and names --crop at that command.
    t = np.arange(0, 2, 0.002)
    arm = 10.0 * t
    v = np.where(t >= 1.0, 3.0, 0.0)
    path = tmp_path / "late.csv"
    write_trajectory(path, Trajectory(t, np.column_stack([arm, 0 * t]), v))
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting")
    assert rc == 0, err
    assert "first command at t = 1.000 s" in err and "--crop 1.00:" in err
    # The crop is rounded up, so that it keeps no sample of the missing command's stretch.
    late = t + 0.0003
    write_trajectory(path, Trajectory(late, np.column_stack([arm, 0 * t]), v))
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting")
    assert "first command at t = 1.000 s" in err and "--crop 1.01:" in err
    # Steady one way before and after the first command: a step, so the backfill is named.
    assert "--backfill-command applies it from t = 0.00 s" in err
    # An arm that waits for the command (a pendulum rocking it a little) is not named.
    write_trajectory(path, Trajectory(t, np.column_stack([0.2 * np.sin(9 * t), 0 * t]), v))
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting")
    assert rc == 0 and "first command" not in err


def _late_step(path: Path, reverse: bool = False) -> Path:
    """An arm at rest, then turned by a command the log lacks (from 0.4 s), the first logged
    command at 1 s; with `reverse`, that command turns it back (another command came first)."""
    t = np.arange(0, 2, 0.002)
    speed = np.where(t < 0.4, 0.0, np.where(reverse & (t >= 1.0), -8.0, 8.0))
    arm = np.concatenate([[0.0], np.cumsum(speed[1:] * np.diff(t))])
    v = np.where(t >= 1.0, -2.0 if reverse else 2.0, 0.0)
    return write_trajectory(path, Trajectory(t, np.column_stack([arm, 0 * t]), v))


def test_backfill_command_applies_the_first_command_from_rest(shooting, tmp_path, capsys):
    path = _late_step(tmp_path / "step.csv")
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting", "--backfill-command")
    assert rc == 0 and "first command" not in err, err
    traj, = shooting.trajectories
    t, v = np.asarray(traj.t), np.asarray(traj.v)
    # From the last sample at rest on (0.398 s: the arm has moved at the next one), 2 V.
    np.testing.assert_array_equal(v[t < 0.398 - 1e-9], 0.0)
    np.testing.assert_array_equal(v[t >= 0.398 - 1e-9], 2.0)


def test_backfill_command_refuses_a_log_whose_arm_turns_back(shooting, tmp_path, capsys):
    path = _late_step(tmp_path / "reverse.csv", reverse=True)
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting")
    assert rc == 0 and "--crop 1.00:" in err and "--backfill-command" not in err
    rc, _, err = _run(capsys, "fit", str(path), "--method", "shooting", "--backfill-command")
    line = _fails_cleanly(rc, err, tmp_path, path)
    assert f"{path}: --backfill-command:" in line and "another command moved it" in line
    # A file with nothing missing is kept as it is.
    rc, _, err = _run(capsys, "fit", str(_late_step(tmp_path / "ok.csv")), "--method",
                      "shooting", "--crop", "1:", "--backfill-command")
    assert rc == 0, err
