"""Multiple-shooting fit: accuracy on quantised data, options, failure reporting, honest std."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

import sysid_jax as sj
from helpers import QSTEP, quantised, reference_rig, rel_err, unchecked
from sysid_jax._data import excitation as excitation
from sysid_jax._estimate.shooting import SHOOTING_NAMES, ConvergenceError, fit_shooting
from sysid_jax._model.model import G


@pytest.fixture(scope="module")
def short_rig():
    """3 s of the reference rig at 1 kHz, quantised (fast fits for option tests)."""
    params, traj = reference_rig(3.0)
    return params, quantised(traj)


@pytest.mark.statistical  # ~15-22 s (in the default run again since it runs on two workers)
def test_recovers_quantised_rig_from_50_percent_off():
    # Acceptance 1: 10 s at 1 kHz, 2048 counts/rev, angles only, every parameter 50 % off.
    # The quantisation noise (step/sqrt(12) = 0.9 mrad on 20,000 angles) gives standard
    # deviations of 1e-5..7e-5 relative (see fit.std), so 1e-3 is a bound with >10 sigma margin.
    params, traj = reference_rig()
    true = np.asarray(params.to_vector())
    fit = fit_shooting(quantised(traj), start=sj.FurutaParams.from_vector(1.5 * true))
    assert fit.converged and fit.details()["result"] == 0
    err = rel_err(fit.theta, true)
    assert np.max(np.abs(err)) <= 1e-3, err
    # The reported standard deviations are consistent with the error actually made.
    std = np.asarray(fit.std)[:6]
    assert np.all(np.abs(np.asarray(fit.theta) - true) <= 5 * std)
    # Residuals are the quantisation noise (uniform, step/sqrt(12)) and nothing else.
    assert float(fit.residual_rms) == pytest.approx(QSTEP / np.sqrt(12), rel=0.05)


@pytest.mark.statistical
def test_exact_angles_recovered_to_integrator_accuracy():
    # Exact (unquantised) angles, start from the default energy fit: only the integrator error
    # (Tsit5, 1 ms steps: ~1e-9 rad) and the continuity penalty remain.
    params, traj = reference_rig(3.0)
    data = sj.Trajectory(traj.t, traj.q, traj.v)
    fit = fit_shooting(data, solver=sj.MultipleShooting(warmup=None))
    assert np.max(np.abs(rel_err(fit.theta, params.to_vector()))) < 1e-6


@pytest.mark.slow  # ~22 s
def test_fixed_parameters_stay_at_start(short_rig):
    params, data = short_rig
    true = np.asarray(params.to_vector())
    start = 1.1 * true
    start[4] = true[4] * (1 + 1e-3)  # held, slightly off
    fit = fit_shooting(data, start=sj.FurutaParams.from_vector(start), fixed=("arm_damping",))
    assert float(fit.params.arm_damping) == start[4]
    assert "arm_damping" not in fit.estimated
    assert float(fit.std[4]) == 0.0
    # The free ones move from 10 % off to the truth; the held 0.1 % error leaks into them at
    # most a few times over (pendulum damping is the smallest and most sensitive).
    assert np.max(np.abs(rel_err(fit.theta, true))) < 1e-2


@pytest.mark.statistical  # ~15-22 s (in the default run again since it runs on two workers)
def test_input_delay_estimated(short_rig):
    params, _ = short_rig
    t = np.arange(3001) * 1e-3
    v = excitation.swing(t)
    lag = 4  # samples: the motor sees v(t - 4 ms); exact for a zero-order hold
    applied = np.concatenate([np.zeros(lag), v[:-lag]])
    traj = sj.simulate(params, t, applied)
    data = sj.Trajectory(t, sj.quantise(traj.q, QSTEP), v)
    fit = fit_shooting(data, params, solver=sj.MultipleShooting(estimate_delay=True, warmup=None))
    assert "input_delay" in fit.estimated
    # The covariance rows are named: the six parameters, then the delay.
    assert fit.names == SHOOTING_NAMES == (*sj.PARAM_NAMES, "input_delay")
    assert fit.covariance.shape == (7, 7) and float(fit.std[6]) > 0.0
    # Quantisation limits the delay to ~1e-5 s (fit.std); 1e-4 s is a tenth of a sample.
    assert float(fit.delay) == pytest.approx(lag * 1e-3, abs=1e-4)
    assert np.max(np.abs(rel_err(fit.theta, params.to_vector()))) < 2e-3


@pytest.mark.statistical
def test_joint_fit_of_two_experiments(short_rig):
    params, data = short_rig
    other = sj.simulate(params, np.arange(2001) * 1e-3,
                        excitation.multisine(np.arange(2001) * 1e-3, amplitude=3.0))
    fit = fit_shooting([data, quantised(other)], solver=sj.MultipleShooting(warmup=None))
    assert fit.converged
    assert np.max(np.abs(rel_err(fit.theta, params.to_vector()))) < 2e-3
    # One state per segment of both experiments, none longer than 0.25 s, windows kept out
    # to check the result (the 2 s experiment is too short for one: 15 % of it is 0.3 s).
    layout = fit.layout
    assert fit.segment_states.shape == (layout.n_segments, 4)
    assert set(layout.exp) == {0, 1} and max(layout.length) <= 250
    assert layout.held and {e for e, _, _ in layout.held} <= {0, 1}


@pytest.mark.statistical
def test_continuity_penalty_converges_to_the_constraint(short_rig):
    # A heavier penalty shrinks the continuity defects roughly as 1 / weight^2 ... and the
    # parameters converge (their change falls with the weight).
    params, data = short_rig
    fits = [fit_shooting(data, params,
                         solver=sj.MultipleShooting(continuity_weight=w, warmup=None))
            for w in (1.0, 10.0, 100.0)]
    defects = [float(f.continuity_rms) / w for f, w in zip(fits, (1.0, 10.0, 100.0), strict=True)]
    assert defects[1] < 0.1 * defects[0] and defects[2] < 0.1 * defects[1]
    d1 = np.max(np.abs(rel_err(fits[1].theta, fits[0].theta)))
    d2 = np.max(np.abs(rel_err(fits[2].theta, fits[1].theta)))
    assert d2 < d1


@pytest.mark.statistical
def test_non_convergence_is_reported(short_rig):
    params, data = short_rig
    start = sj.FurutaParams.from_vector(1.5 * np.asarray(params.to_vector()))
    failing = sj.MultipleShooting(max_steps=2, warmup=None, throw=False, restarts=0,
                                  objective="linked")
    fit = fit_shooting(data, start, solver=failing)
    assert not fit.converged and fit.details()["result"] != 0
    assert "maximum number of steps" in fit.message
    # It says why: where the fit is worst, and which quantity moved furthest.
    assert "Worst-fitting segments: experiment 0 at" in fit.message
    assert "furthest from its start is" in fit.message
    assert fit.to_json()["converged"] is False
    with pytest.raises(ConvergenceError, match="did not converge.*after 2 steps"):
        fit_shooting(data, start, solver=dataclasses.replace(failing, throw=True))


@pytest.mark.statistical
def test_undetermined_direction_is_named():
    # No input, the rig at rest hanging down, 1 mrad sensor noise: the angles are the same for
    # any parameters, so no direction is determined: infinite std, named in a warning.
    params = sj.qube_servo2()
    t = np.arange(1001) * 1e-3
    noise = 1e-3 * np.random.default_rng(0).standard_normal((t.size, 2))
    data = sj.Trajectory(t, np.array([0.0, np.pi]) + noise, np.zeros(t.size))
    with pytest.warns(UserWarning, match="cannot determine.*arm_inertia"):
        fit = fit_shooting(data, params, solver=sj.MultipleShooting(warmup=None, throw=False))
    assert len(fit.weak) >= 1
    assert np.all(np.isinf(np.asarray(fit.std)[:6]))
    assert fit.to_json()["std"]["coupling"] is None  # JSON: null, not a number


@pytest.mark.parametrize(
    "kwargs, settings, match",
    [
        ({"fixed": ("mass",)}, {}, "`fixed` names"),
        ({}, {"segment": -1.0}, "`segment` must be"),
        ({}, {"delay": 0.2}, "exceeds `max_delay`"),
        ({"start": sj.FurutaParams(0.05, 0.001, -0.001, 0.02, 0.1, 0.01)}, {}, "coupling"),
    ],
)
def test_argument_errors(short_rig, kwargs, settings, match):
    _, data = short_rig
    with pytest.raises(ValueError, match=match):
        fit_shooting(data, solver=sj.MultipleShooting(**settings), **kwargs)


@pytest.mark.parametrize("settings, match", [
    ({"max_steps": 0}, "`max_steps` must be at least 1"),
    ({"objective": "fast"}, "`objective` must be"),
    ({"holdout": 0.5}, "`holdout` must be in"),
    ({"prior_spread": 0.0}, "`prior_spread` must be positive"),
    ({"velocity": "auto"}, "choose_velocity"),
])
def test_settings_are_checked_when_built(settings, match):
    with pytest.raises(ValueError, match=match):
        sj.MultipleShooting(**settings)


@pytest.mark.parametrize("keyword, field", [
    ("rtol", "rtol"), ("segment", "segment"), ("velocity_options", "velocity")])
def test_old_keywords_name_their_new_home(keyword, field):
    # Issue 27, acceptance 2: the settings are one object; an old keyword says where it went.
    with pytest.raises(TypeError, match=rf"`{keyword}`.*solver=MultipleShooting\({field}="):
        fit_shooting([], **{keyword: 1e-6})
    assert len(inspect.signature(sj.fit_shooting).parameters) <= 6
    with unchecked(), pytest.raises(TypeError, match="`solver` must be a sysid_jax.Multiple"):
        fit_shooting([], solver={"rtol": 1e-6})


def test_argument_errors_data():
    with pytest.raises(ValueError, match="holds no experiments"):
        fit_shooting([])
    with unchecked(), pytest.raises(TypeError, match="not a Trajectory"):
        fit_shooting([np.zeros(3)])


@pytest.mark.statistical
def test_energy_bootstrap_removes_the_velocity_filter_bias():
    from sysid_jax._judge.bootstrap import energy_bootstrap
    from sysid_jax._signals.quantise import encoder_step

    params, traj = reference_rig(3.0)
    data = quantised(traj)
    true = np.asarray(params.to_vector())
    assert encoder_step(np.asarray(data.q)) == pytest.approx(QSTEP, rel=1e-9)
    assert encoder_step(np.asarray(traj.q)) == 0.0  # exact angles: no grid
    boot = energy_bootstrap(data, n=20, seed=0)
    assert boot.replicates.shape == (20, 6) and boot.step == pytest.approx(QSTEP, rel=1e-9)
    # Savitzky-Golay on quantised angles biases arm inertia and coupling low; the bootstrap
    # detects it (a bias over twice the uncertainty of its estimate, std / sqrt(n)). Whether
    # removing it helps is a matter of averages (one recording's own error departs from the
    # mean bias by about one std): the 20-seed test below checks the coverage.
    for i in (0, 2):
        assert boot.bias[i] < -2 * boot.std[i] / np.sqrt(20)
    assert np.all(np.abs(boot.theta - true) < 3 * boot.std)
    with pytest.raises(ValueError, match="at least 2"):
        energy_bootstrap(data, n=1)
    with pytest.raises(ValueError, match=r"has velocities.*with_velocities\(None\)"):
        energy_bootstrap(traj, n=4)


def _noise_seed_data(seed, params, t):
    """One of the acceptance's noise seeds: input phase and a random sub-count encoder offset
    change the trajectory and its quantisation error."""
    rng = np.random.default_rng(seed)
    v = excitation.swing(t + rng.uniform(0.0, 1.0))
    traj = sj.simulate(params, t, v)
    off = rng.uniform(-0.5, 0.5, 2) * QSTEP
    return sj.Trajectory(t, sj.quantise(traj.q, QSTEP, offset=-off), v)


@pytest.mark.slow
def test_standard_deviations_are_honest():
    # Acceptance 3, both fits: true value within 2 sigma in >= 90 % of the noise seeds, for
    # every parameter. The shooting fit over 20 seeds (measured 95-100 %). The energy fit's
    # bootstrap over 60: a calibrated 2-sigma interval covers ~95 %, and with 20 seeds the
    # count of misses alone swings between 1 and 3 per parameter with the bootstrap's random
    # draws (measured 85-100 % for coupling), so 20 seeds cannot show 90 % reliably. Measured
    # over 60 seeds with 60 replicates: 93-98 % per parameter, RMS of the z-scores 0.90-0.95.
    from sysid_jax._judge.bootstrap import energy_bootstrap

    params = sj.qube_servo2()
    true = np.asarray(params.to_vector())
    t = np.arange(10001) * 1e-3
    z_shoot, z_energy = [], []
    for seed in range(60):
        data = _noise_seed_data(seed, params, t)
        if seed < 20:
            fit = fit_shooting(data, solver=sj.MultipleShooting(warmup=None))
            z_shoot.append((np.asarray(fit.theta) - true) / np.asarray(fit.std)[:6])
        boot = energy_bootstrap(data, n=60, seed=seed)
        z_energy.append((boot.theta - true) / boot.std)
    for z in (np.array(z_shoot), np.array(z_energy)):
        assert np.all(np.mean(np.abs(z) <= 2.0, axis=0) >= 0.9), z
        # Neither overstated: an honest std leaves z-scores of unit size, not far below.
        assert np.all(np.sqrt(np.mean(z**2, axis=0)) > 0.5), z


@pytest.mark.statistical
def test_cli_non_convergence_exits_non_zero_and_writes_nothing(tmp_path, monkeypatch, capsys):
    # Acceptance 6 through the command line: the fit is forced to fail (2 LM steps).
    import sysid_jax._estimate.shooting as shooting
    from sysid_jax import cli

    params, traj = reference_rig(3.0)
    path = tmp_path / "data.csv"
    from sysid_jax._data.files import write_trajectory

    write_trajectory(path, quantised(traj))
    original = shooting.fit_shooting

    def failing(*args, solver=None, **kwargs):
        solver = dataclasses.replace(solver or sj.MultipleShooting(), max_steps=2,
                                     warmup=None, restarts=0, objective="linked")
        return original(*args, solver=solver, **kwargs)

    monkeypatch.setattr(shooting, "fit_shooting", failing)
    out = tmp_path / "fit.json"
    rc = cli.main(["fit", str(path), "--method", "shooting", "--json", str(out)])
    assert rc != 0
    assert not out.exists()
    err = capsys.readouterr().err
    assert "did not converge" in err and "maximum number of steps" in err


# ---------------------------------------------------------------- real-rig-like data (twin)

def _twin_fit(seed: int):
    # 10 runs of 4 s at 125 Hz, bang-bang +-7 V, in motion
    runs = sj.datasets.qube_twin(10, seed=seed)
    return fit_shooting(runs, solver=sj.MultipleShooting(estimate_delay=True, throw=False),
                        effects=("coulomb_arm",))


def _twin_ok(fit) -> tuple[bool, str]:
    err = rel_err(fit.theta, sj.qube_servo2().to_vector())  # the twin's true parameters
    delay_err = abs(float(fit.delay) - 0.004)
    ok = fit.converged and np.max(np.abs(err)) <= 0.02 and delay_err <= 1e-3
    return ok, f"{fit.message}; errors {np.round(err, 4)}, delay off {1e3 * delay_err:.3f} ms"


@pytest.mark.slow
def test_twin_recovered_from_default_start():
    # Acceptance 2 (issue 11), one seed: 10 runs of the QUBE-like twin (125 Hz, bang-bang
    # +-7 V, runs that start in motion, the pendulum over the top, 4 ms delay, Coulomb
    # friction 0.02 V on the arm, 2048 counts/rev), fitted with the delay and the friction
    # from the default (energy) start. Quantisation noise alone gives ~1e-4 relative
    # (bench_scale), so 2 % and 1 ms are acceptance bounds, not noise bounds.
    fit = _twin_fit(0)
    ok, why = _twin_ok(fit)
    assert ok, why
    assert fit.model.effect_values()["coulomb_arm"]["friction_arm"] == pytest.approx(0.02, rel=0.05)


@pytest.mark.slow
def test_twin_twenty_seeds():
    # Acceptance 2 (issue 11) in full: 20 seeds of 10 twin runs, at least 19 recovered.
    results = [_twin_ok(_twin_fit(seed)) for seed in range(20)]
    good = sum(ok for ok, _ in results)
    assert good >= 19, [why for ok, why in results if not ok]


def test_unphysical_starts(short_rig):
    from sysid_jax._estimate.shooting.start import simulable as _simulable

    params, data = short_rig
    p = np.asarray(params.to_vector(), dtype=float)
    # A start whose mass matrix is singular somewhere (coupling^2 >= a1 a2) cannot be simulated:
    # refused, naming the reason.
    bad = p.copy()
    bad[2] = 2 * np.sqrt(p[0] * p[1])
    with pytest.raises(ValueError, match="mass matrix is not positive definite"):
        fit_shooting(data, start=sj.FurutaParams.from_vector(bad))
    # A default start with time constants below what 1 ms steps resolve is made simulable:
    # arm time constant a1 / a5 and pendulum period raised to 10 samples; a sane one unchanged.
    tiny = p.copy()
    tiny[0], tiny[1] = 1e-6, 1e-7
    fixed = _simulable(tiny, 1e-3)
    assert fixed[0] / fixed[4] >= 10e-3 * (1 - 1e-12)
    assert 2 * np.pi * np.sqrt(fixed[1] / (G * fixed[3])) >= 10e-3 * (1 - 1e-12)
    np.testing.assert_array_equal(_simulable(p, 1e-3), p)
