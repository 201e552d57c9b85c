"""Records a controller holds near an unstable point (issue "Real rigs, part 3"): the twins'
traits, their conventions and holds read from the data, and the shooting fit on them.

`benchmarks/bench_closed_loop.py` runs the same over 20 seeds each; these are one or a few.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import sysid_jax as sj
from helpers import balance, foreign_csv, rel_err, swingup
from sysid_jax._judge.conventions import detect_convention
from sysid_jax._judge.hold_choice import detect_hold
from sysid_jax._signals.quantise import encoder_step
from sysid_jax.cli import main


def _wrapped(q2):
    return np.arctan2(np.sin(q2), np.cos(q2))


# ------------------------------------------------------------------------------ the twins


def test_swingup_twin_swings_up_catches_and_balances():
    run = swingup(0)
    lab = run.traj.to_lab()
    t, q, v = (np.asarray(a) for a in (lab.t, lab.q, lab.v))
    # 10 s at 500 Hz in the files' convention (zero upright, a positive voltage turns q1
    # negative), angles on the 2048-count grid.
    assert run.traj.convention == sj.Convention("up", arm_sign=-1, pendulum_sign=1)
    assert t.size == 5001 and np.diff(t) == pytest.approx(0.002)
    assert encoder_step(np.asarray(run.traj.q)) == pytest.approx(2 * np.pi / 2048, rel=1e-9)
    # It starts in motion near the bottom and is caught after 2-4 s ...
    assert abs(abs(_wrapped(q[0, 1])) - np.pi) < 0.2
    assert 1.8 <= run.catch <= 4.6
    # ... then stays within 0.1 rad of upright; the voltage spikes at the switch.
    after = t > run.catch + 0.5
    assert np.max(np.abs(_wrapped(q[after, 1]))) < 0.1
    switch = (t > run.catch - 0.02) & (t < run.catch + 0.2)
    assert np.max(np.abs(v[switch])) > 5 * np.std(v[after])
    # The plant: Coulomb friction and a cable spring on the arm, a delay of 1-3 ms.
    assert {e.name for e in run.model.effects} == {"coulomb_arm", "arm_spring"}
    assert 0.001 <= float(run.model.delay) <= 0.003


def test_balance_twin_is_held_upright_by_a_noisy_policy():
    run = balance(0)
    t, q, v = (np.asarray(a) for a in (run.traj.t, run.traj.q, run.traj.v))
    h = np.diff(t)
    # Jittered stamps: median 2 ms, within 0.5-3 ms.
    assert np.median(h) == pytest.approx(0.002, abs=2e-4)
    assert h.min() >= 0.0005 and h.max() <= 0.003
    # A voltage that jumps with the counts (std 1-2 V, within 3.5 V), the pendulum within
    # 0.1 rad of upright, the arm wandering over about 0.6 rad.
    assert 1.0 <= np.std(v) <= 2.0 and np.max(np.abs(v)) <= 3.5
    assert np.max(np.abs(_wrapped(q[:, 1]))) < 0.1
    assert 0.3 <= np.ptp(q[:, 0]) <= 1.2
    assert run.model.effect_values() == {"deadzone": {"deadzone": pytest.approx(0.65)}}


# -------------------------------------------------------------------- conventions, holds


@pytest.mark.statistical
@pytest.mark.parametrize("make", [swingup, balance], ids=["swingup", "balance"])
def test_a_pendulum_held_upright_is_not_read_as_hanging(make):
    # The rest evidence alone would say "hanging" (the pendulum stays near the data's zero);
    # the pendulum's own equation is unstable there, so the zero is upright. Three seeds
    # here, 20 in the benchmark (40 of 40 right).
    for seed in range(3):
        tr = make(seed).traj
        report = detect_convention(sj.Trajectory(tr.t, tr.q, tr.v))
        assert report.convention == tr.convention, report.evidence
        assert any("held upright" in e or "unstable" in e for e in report.evidence)


@pytest.mark.statistical  # end to end: hold detection on closed-loop twins
def test_holds_outside_the_range_are_named_as_neither():
    # The swing-up twin's input is held, but its delay of 1-3 ms pulls the share below zero;
    # the balance twin's stamps jitter (a rig host's receive times): both read as held.
    report = detect_hold(swingup(0).traj)
    assert report.reading == "neither" and report.hold == "zoh"
    assert report.beta < -0.25 and "input delay" in report.evidence
    report = detect_hold(balance(0).traj)
    assert report.reading == "jitter" and report.hold == "zoh" and "jitter" in report.evidence
    # A held input without a delay is held, as before.
    free = sj.datasets.swingup_twin(0, delay=0.0)
    assert detect_hold(free.traj).reading == "held"


@pytest.mark.statistical
def test_two_runs_of_one_rig_get_one_hold(tmp_path, capsys):
    # One run's share alone may read continuous and the other's held; the rig gets one hold
    # from the evidence of both, so the joint fit never stops on a mismatch.
    files = [foreign_csv(tmp_path / f"run{i}.csv", swingup(3, run=i).traj) for i in (0, 1)]
    out = tmp_path / "fit.json"
    rc = main(["fit", *map(str, files), "--pendulum-zero", "up", "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "hold=" not in err
    record = json.loads(out.read_text())
    assert record["converged"]


# ------------------------------------------------------------------------ the shooting fit


@pytest.mark.slow  # ~100 s; bench_closed_loop.py runs 20 seeds of it
def test_swingup_fit_with_its_effects_recovers_the_rig(tmp_path, capsys):
    # Acceptance 1 on one seed, from the command line as a new user runs it (20 seeds in the
    # benchmark). Quantisation gives ~0.05 % errors; 3 %, 0.5 ms and 10 % are the issue's.
    run, other = swingup(0), swingup(0, run=1)
    path = foreign_csv(tmp_path / "run.csv", run.traj)
    out = tmp_path / "fit.json"
    rc = main(["fit", str(path), "--pendulum-zero", "up", "--method", "shooting",
               "--estimate-delay", "--effects", "coulomb_arm,arm_spring", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = json.loads(out.read_text())
    theta = np.array([rec["params"][n] for n in sj.PARAM_NAMES])
    assert rec["converged"] and rec["physical"]
    assert np.max(np.abs(rel_err(theta, run.model.params.to_vector()))) <= 0.03
    assert 0.0 <= rec["delay"] and abs(rec["delay"] - float(run.model.delay)) <= 5e-4
    assert rec["effects"]["coulomb_arm"]["friction_arm"] == pytest.approx(0.03, rel=0.1)
    assert rec["effects"]["arm_spring"]["stiffness"] == pytest.approx(0.02, rel=0.1)
    held = rec["details"]["held_out"]
    assert held["result"]["score"] <= held["start"]["score"]
    # Another run of the same rig, predicted 0.2 s ahead as well as by the true model.
    from sysid_jax._report.fit_json import model_from_json
    from sysid_jax._simulate.predict import cut_windows, kstep_errors, nrmse

    windows = cut_windows([other.traj.to_lab()], horizon=0.2, observe=0.05, margin=30)
    fit_pc = lambda m: 100 * (1 - nrmse(kstep_errors(m, windows), windows))  # noqa: E731
    assert np.all(fit_pc(model_from_json(rec)) >= fit_pc(run.model) - 2.0)


@pytest.mark.slow  # ~60 s; bench_closed_loop.py runs 20 seeds of it
def test_swingup_fit_without_its_effects_ends_at_a_stationary_point():
    # The model lacks the friction, the spring and the delay: the fit is biased, but it ends
    # at a physical stationary point and says so.
    fit = sj.fit_shooting(swingup(1).traj, solver=sj.MultipleShooting(throw=False))
    assert fit.converged and fit.physical
    assert "stationary point" in fit.message and fit.stationarity <= 0.01
    assert fit.objective == "linked"


@pytest.mark.slow  # ~60 s; bench_closed_loop.py runs 20 seeds of it
def test_balance_fit_converges_and_is_honest():
    # Acceptance 3 on one seed: the gain-free ratio within 5 %, every parameter within 3 of
    # its reported standard deviations, or reported as barely determined (the pendulum's
    # damping: its whole effect is a small fraction of the residual, and the controller that
    # sees the encoder noise biases it).
    run = balance(0)
    with pytest.warns(UserWarning, match="barely determine pendulum_damping"):
        fit = sj.fit_shooting(run.traj, effects=["deadzone"])
    true = np.asarray(run.model.params.to_vector())
    theta = np.asarray(fit.theta)
    assert fit.converged
    assert theta[3] / theta[1] == pytest.approx(true[3] / true[1], rel=0.05)
    z = (theta - true) / np.asarray(fit.std_hac)[:6]
    for name, zi in zip(sj.PARAM_NAMES, z, strict=True):
        assert abs(zi) <= 3 or name in fit.barely, (name, zi)
    assert "pendulum_damping" in fit.barely
    assert fit.model.effect_values()["deadzone"]["deadzone"] == pytest.approx(0.65, rel=0.05)


@pytest.mark.slow  # ~2 min
def test_bang_bang_rig_six_times_weaker_than_the_preset():
    # Acceptance 2 on one seed (20 in the benchmark): from the default start and from the
    # preset, six times off in every parameter.
    gain = 1 / 6
    runs = sj.datasets.qube_twin(10, seed=0, gain=gain)
    true = np.asarray(sj.qube_servo2().to_vector()) / gain
    for start in (None, sj.qube_servo2()):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fit = sj.fit_shooting(runs, start, effects=("coulomb_arm",),
                                  solver=sj.MultipleShooting(estimate_delay=True))
        assert fit.converged
        assert np.max(np.abs(rel_err(fit.theta, true))) <= 0.02
        # Six times the stated start is named (the default start states none).
        far = [str(w.message) for w in caught if "far from its start" in str(w.message)]
        assert bool(far) == (start is not None), far


@pytest.mark.statistical  # end to end: shooting fits of closed-loop twins
def test_the_delay_never_goes_below_zero():
    # An input that is continuous between samples, read as held, looks like a delay of minus
    # half a sample: the fit stops at zero and says what that suggests.
    params = sj.qube_servo2()
    t = np.arange(1501) * 1e-3
    v = 2.0 * np.sin(2 * np.pi * 1.3 * t) + 1.5 * np.sin(2 * np.pi * 3.1 * t)
    cont = sj.simulate(params, t, v, hold="continuous")
    data = sj.Trajectory(t, sj.quantise(cont.q, 2 * np.pi / 4096), v)  # read as held
    with pytest.warns(UserWarning, match="presses against zero.*continuous"):
        fit = sj.fit_shooting(data, params, solver=sj.MultipleShooting(
            estimate_delay=True, warmup=None, holdout=0.0, throw=False))
    assert float(fit.delay) >= 0.0 and any("presses against zero" in n for n in fit.notes)


@pytest.mark.statistical  # ~30 s
def test_a_prior_holds_what_the_data_barely_determine(tmp_path, capsys):
    # Acceptance 9: a small step response barely moves the pendulum. With --prior preset the
    # pendulum's parameters stay within two of the prior's spreads of Quanser's values, while
    # the arm's (here 1.3 and 2 times the preset's) come from the data; the JSON says so.
    from sysid_jax._data.files import write_trajectory

    preset = np.asarray(sj.qube_servo2().to_vector())
    truth = preset * np.array([1.3, 1.0, 1.0, 1.0, 2.0, 1.0])
    t = np.arange(3001) * 1e-3
    v = np.where(t > 0.2, 0.3, 0.0)
    traj = sj.simulate(sj.FurutaParams.from_vector(truth), t, v)
    q = sj.quantise(traj.q, 2 * np.pi / 2048, offset=np.array([1e-4, 2e-4]))
    path = write_trajectory(tmp_path / "step.csv", sj.Trajectory(t, q, v))
    out = tmp_path / "fit.json"
    rc = main(["fit", str(path), "--method", "shooting", "--prior", "preset",
               "--prior-spread", "0.5", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = json.loads(out.read_text())
    theta = np.array([rec["params"][n] for n in sj.PARAM_NAMES])
    assert rec["details"]["prior"]["spread"] == 0.5
    assert rec["details"]["prior"]["center"] == pytest.approx(dict(zip(sj.PARAM_NAMES,
                                                                       preset, strict=True)))
    log_ratio = np.log(theta / preset)
    assert np.all(np.abs(log_ratio[[1, 2, 3, 5]]) <= 2 * 0.5), log_ratio
    assert np.max(np.abs(rel_err(theta[[0, 4]], truth[[0, 4]]))) <= 0.05


@pytest.mark.statistical  # ~40 s
def test_a_weak_run_follows_the_rig(tmp_path, capsys):
    # Acceptance 10: 20 runs of one rig, one of them with a tiny input that shows no sign of
    # its own; with only --pendulum-zero given the weak file takes the convention its 19
    # siblings show, and the joint fit runs.
    conv = sj.Convention("down", arm_sign=1, pendulum_sign=-1)  # the QUBE's own encoders
    runs = sj.datasets.qube_twin(19, seed=2)
    t = np.arange(501) / 125.0
    tiny = sj.simulate(sj.qube_servo2(), t, 0.05 * np.sin(2 * np.pi * 0.7 * t),
                       q0=(0.0, np.pi))
    tiny = sj.Trajectory(t, sj.quantise(tiny.q, 2 * np.pi / 2048), tiny.v)
    files = [foreign_csv(tmp_path / f"run{i:02d}.csv", tr.in_convention(conv))
             for i, tr in enumerate([*runs[:7], tiny, *runs[7:]])]
    out = tmp_path / "joint.json"
    # (The energy fit of this twin, whose friction and delay it lacks, is not physical:
    # --allow-unphysical keeps it, labelled; the shooting fit with those effects is physical.)
    rc = main(["fit", *map(str, files), "--pendulum-zero", "down", "--allow-unphysical",
               "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    weak = [line for line in err.splitlines() if line.startswith(str(files[7]))]
    assert weak and "from the rig's other files" in weak[0], weak
    record = json.loads(out.read_text())
    for name, c in record["conventions"].items():
        assert (c["pendulum_zero"], c["arm_sign"], c["pendulum_sign"]) == ("down", 1, -1), name


@pytest.mark.slow  # a whole diagnosis of two closed-loop twin runs, minutes
def test_diagnose_never_calls_a_gap_far_above_its_floor_noise():
    # Acceptance 10, second half: the swing-up twin's friction, spring and delay are not among
    # the candidates offered, so none passes; the nominal model's held-out error is far above
    # the noise floor, and the conclusion says so instead of "within noise".
    diag = sj.diagnose([swingup(4).traj, swingup(4, run=1).traj],
                       search=sj.EffectSearch(candidates=["pendulum_inertia"], discover_top=0))
    over = diag.nominal["over_noise_floor"]
    assert over > 10
    assert diag.verdict == [] and "within noise" not in diag.conclusion
    assert "times the noise floor" in diag.conclusion
    # The nominal fit is the command line's fit (segments from the instability).
    assert diag.settings["segment_s"] == "auto" and diag.nominal["converged"]
    # Held near upright, a free run diverges whatever the model: no fit % is made of it.
    assert diag.nominal["free_run_fit_percent"]["arm"] is None


def test_the_conclusion_follows_the_noise_floor():
    from sysid_jax._report.diagnosis_text import conclude

    first = [{"name": "deadzone", "reduction": 0.02,
              "evidence": {"z": 0.4, "z_critical": 2.7}}]
    far = conclude([], [], first, {}, {"over_noise_floor": 3e4})
    near = conclude([], [], first, {}, {"over_noise_floor": 1.1})
    assert "within noise" not in far and "30,000 times the noise floor" in far
    assert "within noise" in near
