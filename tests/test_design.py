"""Experiment design and identifiability: the information's pieces against independent
computations, the design within its limits, the excitation file, and (slow) the predicted
scatter against Monte Carlo refits."""

from __future__ import annotations

import inspect
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._design.design import predict
from sysid_jax._design.energy_information import energy_estimate, savgol_operator, savgol_velocity
from sysid_jax._design.information import (
    angle_jacobian,
    default_free,
    offset_covariance,
    setting,
)
from sysid_jax._model.model import Model
from sysid_jax._signals.velocity import velocity

THETA = np.asarray(sj.qube_servo2().to_vector())
STEP = 2 * np.pi / 2048


def test_offset_covariance_matches_rounding_with_random_offsets():
    # A linear map of the rounding errors of a swinging angle record, over many uniformly
    # random grid offsets: the closed form (the sawtooth's Fourier series) against the
    # sample covariance. 10,000 offsets: the sample variances have a relative standard
    # error of about 1.4 % (sqrt(2 / n) for these nearly Gaussian sums), so 5 % is 3.5 of them.
    rng = np.random.default_rng(0)
    t = np.linspace(0, 4, 800)
    q = np.stack([0.7 * np.sin(2.1 * t) + 0.05 * t, np.pi + 0.4 * np.sin(5.3 * t + 1)], 1)
    G = rng.normal(size=(3, t.size, 2)) * np.exp(-t)[None, :, None]
    cov = offset_covariance(G, q, STEP)
    offsets = rng.uniform(0, STEP, size=(10_000, 2))
    errors = sj.quantise(q[None], STEP, offset=offsets[:, None, :]) - q[None]
    sample = np.einsum("pnj,snj->sp", G, errors)
    mc = np.cov(sample.T)
    assert np.allclose(np.diag(cov), np.diag(mc), rtol=0.05)
    # ... and the white-noise formula misses it (the errors of revisited angles are shared).
    white = STEP**2 / 12 * np.einsum("pnj,pnj->p", G, G)
    assert np.max(np.abs(white / np.diag(mc) - 1)) > 0.1


def test_savgol_operator_is_the_library_filter():
    t = np.arange(2001) / 1000.0
    q = np.stack([np.sin(3 * t) + 0.1 * t**2, np.cos(7 * t)], 1)
    centre, edge = savgol_operator(1e-3)
    ours = np.asarray(savgol_velocity(jnp.asarray(q), jnp.asarray(centre), jnp.asarray(edge)))
    assert np.max(np.abs(ours - velocity(t, q, "savgol"))) < 1e-8


@pytest.mark.statistical  # end to end: fits of a simulated record
def test_energy_estimate_is_fit_energy():
    # The differentiable twin must be the same estimate, to rounding (1e-12 relative).
    tr = sj.datasets.withheld_data(seed=3, seconds=2.0)
    theirs = np.asarray(sj.fit_energy(tr, allow_unphysical=True).theta)
    lab = tr.to_lab()
    ours = np.asarray(jax.jit(energy_estimate(np.asarray(lab.t), lab.v))(lab.q))
    assert np.allclose(ours, theirs, rtol=1e-9)


@pytest.mark.statistical  # many simulations (finite differences)
def test_angle_jacobian_matches_finite_differences_of_simulate():
    # The design's Jacobian (Tsit5 on the sample grid, forward mode) against central
    # differences of the adaptive simulator (Dopri8, 1e-10 tolerances): a relative step of
    # 1e-5 leaves a difference error of ~1e-10 relative, far below the 1e-4 allowed, which
    # is the fixed-step solver's own error at 4 ms steps.
    t = np.arange(501) / 250.0
    v = np.clip(2.0 * np.sin(2 * np.pi * 1.3 * t), -1.5, 1.5)
    model = Model(sj.qube_servo2())
    unk, margin, sub, delayed = setting(model, 250.0, default_free(model))
    x0 = jnp.asarray([0.0, np.pi, 0.0, 0.0])
    _, J = angle_jacobian(unk, jnp.asarray(t), jnp.asarray(v), x0, margin=margin,
                          substeps=sub, delayed=delayed)
    for i in (1, 5):  # pendulum inertia, pendulum damping (log units)
        h = 1e-5
        hi, lo = THETA.copy(), THETA.copy()
        hi[i] *= np.exp(h)
        lo[i] *= np.exp(-h)
        fd = (np.asarray(sj.simulate(sj.FurutaParams.from_vector(hi), t, v).q)
              - np.asarray(sj.simulate(sj.FurutaParams.from_vector(lo), t, v).q)) / (2 * h)
        col = np.asarray(J)[:, :, i]
        assert np.max(np.abs(col - fd)) < 1e-4 * np.max(np.abs(fd))


@pytest.mark.slow
def test_design_stays_within_limits_and_beats_a_chirp():
    # A short design (3 s at 200 Hz) with every limit: the check simulation keeps the arm in
    # range, the pendulum below the top and the slew under its limit; the criterion rises
    # from its start, and its worst expected relative std is below that of a chirp scaled to
    # the same arm range and voltage limit.
    limits = sj.Limits(voltage=4.0, arm_range=1.0, full_turns=False, slew=40.0)
    d = sj.design_excitation(sj.qube_servo2(), 3.0, 200.0, limits,
                             method=sj.InputDesign(max_steps=25, bandwidth=3.0,
                                                   fits=("shooting",)))
    assert np.max(np.abs(d.v)) <= 4.0
    assert d.criterion > d.start_criterion
    check = sj.simulate(sj.qube_servo2(), d.t, d.v)
    assert limits.violations(d.t, np.asarray(check.q), d.v) == []
    assert np.max(np.abs(np.diff(d.v))) * 200.0 <= 40.0
    gain = _largest_gain(d.t, sj.excitation.chirp(d.t, amplitude=1.0), limits)
    chirp = np.clip(gain * sj.excitation.chirp(d.t, amplitude=1.0), -4, 4)
    theirs = predict(Model(sj.qube_servo2()), d.t, chirp, list(sj.PARAM_NAMES), energy=False)
    assert np.max(d.std[:6] / THETA) < np.max(theirs["std"] / THETA)


def _largest_gain(t, base, limits, iters=12):
    lo, hi = 0.0, 2 * limits.voltage / np.max(np.abs(base))
    for _ in range(iters):
        g = 0.5 * (lo + hi)
        q = np.asarray(sj.simulate(sj.qube_servo2(), t, np.clip(g * base, -limits.voltage,
                                                                  limits.voltage)).q)
        lo, hi = (g, hi) if np.max(np.abs(q[:, 0])) <= limits.arm_range else (lo, g)
    return lo


def test_limits_refuse_bad_values_and_name_them():
    with pytest.raises(ValueError, match="limits.voltage"):
        sj.Limits(voltage=0.0, arm_range=1.0)
    with pytest.raises(ValueError, match="limits.arm_range"):
        sj.Limits(voltage=5.0, arm_range=-1.0)
    with pytest.raises(ValueError, match="limits.slew"):
        sj.Limits(voltage=5.0, arm_range=1.0, slew=0.0)
    lim = sj.Limits(5.0, 1.0, full_turns=False, slew=100.0)
    t = np.arange(4) / 100.0
    q = np.array([[0, np.pi], [1.2, np.pi], [0, -0.1], [0, np.pi]])
    said = lim.violations(t, q, np.array([0.0, 3.0, 0.0, 0.0]))
    assert any("arm reaches 1.2" in s for s in said)
    assert any("over the top" in s for s in said)
    assert any("slews" in s for s in said)


@pytest.mark.parametrize(("old", "new"), [("delay", "estimate_delay"),
                                          ("counts", "counts_per_rev"), ("seed", "seed")])
def test_design_excitation_names_the_new_home_of_an_old_keyword(old, new):
    limits = sj.Limits(voltage=5.0, arm_range=1.0)
    value = {"delay": True, "counts": 2048, "seed": 1}[old]
    with pytest.raises(TypeError, match=rf"`{old}`.*method=InputDesign\({new}=\.\.\.\)"):
        sj.design_excitation(sj.qube_servo2(), 2.0, 100.0, limits, **{old: value})


def test_design_excitation_takes_its_settings_in_one_object():
    assert len(inspect.signature(sj.design_excitation).parameters) <= 6
    method = sj.InputDesign(effects="deadzone", fits="shooting")
    assert method.effects == ("deadzone",) and method.fits == ("shooting",)
    assert sj.InputDesign().fits == ("shooting", "energy")
    limits = sj.Limits(voltage=5.0, arm_range=1.0)
    # (The suite's runtime type checks may say so before the function's own check does.)
    with pytest.raises(TypeError, match="InputDesign"):
        sj.design_excitation(sj.qube_servo2(), 2.0, 100.0, limits, method={"seed": 1})


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"fits": ("kalman",)}, "`fits` must name 'shooting' and/or 'energy'"),
    ({"fits": ()}, "`fits` must name"),
    ({"criterion": "E"}, "`criterion` must be 'worst', 'A' or 'D'"),
    ({"counts_per_rev": 0}, "`counts_per_rev` must be a positive number"),
    ({"bandwidth": -1.0}, "`bandwidth` must be a positive frequency"),
    ({"design_rate": 0.0}, "`design_rate` must be a positive frequency"),
    ({"max_steps": 0}, "`max_steps` must be a positive integer"),
    ({"rounds": -1}, "`rounds` must be a positive integer"),
])
def test_input_design_refuses_bad_values_and_names_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sj.InputDesign(**kwargs)


def test_excitation_file_round_trip_and_errors(tmp_path):
    t = np.arange(11) / 10.0
    v = np.sin(t)
    path = sj.excitation.write_excitation(tmp_path / "e.csv", t, v, "a comment\nsecond line")
    t2, v2 = sj.excitation.read_excitation(path)
    assert np.allclose(t2, t, atol=1e-9) and np.allclose(v2, v, atol=1e-9)
    assert path.read_text().startswith("# sysid_jax excitation\n# a comment\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("time,volts\n0,1\n")
    with pytest.raises(ValueError, match=r"bad.csv: no column 't' or 'v'"):
        sj.excitation.read_excitation(bad)
    bad.write_text("t,v\n0,1\n0.1,x\n")
    with pytest.raises(ValueError, match="row 3"):
        sj.excitation.read_excitation(bad)
    bad.write_text("t,v\n0,1\n0,2\n")
    with pytest.raises(ValueError, match="column `t` must increase"):
        sj.excitation.read_excitation(bad)


def test_prbs_is_a_binary_sequence_switching_on_its_period():
    t = np.arange(1000) / 1000.0
    v = sj.excitation.prbs(t, amplitude=0.5, period=0.05)
    assert set(np.unique(v)) == {-0.5, 0.5}
    changes = np.flatnonzero(np.diff(v)) + 1
    assert np.all(changes % 50 == 0)


@pytest.mark.statistical  # end to end: identifiability of a simulated record
def test_identifiability_names_the_structurally_equal_pair():
    # An input offset and the spring's rest-angle torque are the same constant torque: any
    # experiment leaves them inseparable (distance ~0), while Coulomb friction and the
    # deadzone differ on this swing.
    t = np.arange(1001) / 100.0
    v = sj.excitation.swing(t)
    rep = sj.identifiability(None, (t, v))
    pair = {(p.first, p.second): p.distance for p in rep.pairs}
    assert pair[("input_offset", "arm_spring")] < 1e-3
    assert ["input_offset", "arm_spring"] in rep.to_json()["inseparable"]
    assert pair[("coulomb_arm", "deadzone")] > rep.threshold
    assert rep.names == sj.PARAM_NAMES and np.all(np.isfinite(rep.std))
    assert rep.worst[0] in sj.PARAM_NAMES
    # The delay and an effect join the six on request (the same Jacobian, other columns).
    more = sj.identifiability(None, (t, v), estimate=["input_delay", "coulomb_arm"])
    assert more.names == (*sj.PARAM_NAMES, "input_delay", "friction_arm")
    assert np.all(np.isfinite(more.std)) and np.all(more.std > 0)
    # Estimating more can only loosen the six's Cramer-Rao bound.
    assert np.all(more.std_white[:6] >= rep.std_white[:6] * (1 - 1e-9))


@pytest.mark.slow
def test_predicted_std_agrees_with_monte_carlo_refits():
    # Acceptance 3 of issue 17. A designed 4 s record at 250 Hz, rounded to 2048 counts with
    # 30 random grid offsets (and starts perturbed by up to 10 mrad), refitted by single
    # shooting: the sample std of 30 refits has a relative standard error of about 13 %
    # (sqrt(1 / (2 * 29))), so 30 % is over two of them. The white-noise bound is shown to
    # differ, which is why the prediction models the rounding.
    limits = sj.Limits(voltage=5.0, arm_range=1.5)
    d = sj.design_excitation(sj.qube_servo2(), 4.0, 250.0, limits,
                             method=sj.InputDesign(max_steps=30, fits=("shooting",)))
    est = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        q0 = (rng.uniform(-0.01, 0.01), np.pi + rng.uniform(-0.01, 0.01))
        tr = sj.simulate(sj.qube_servo2(), d.t, d.v, q0=q0)
        q = sj.quantise(tr.q, STEP, offset=rng.uniform(0, STEP, 2))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = sj.fit_shooting(sj.Trajectory(tr.t, q, tr.v),
                                  solver=sj.MultipleShooting(segment=None))
        est.append(np.asarray(fit.theta))
    mc = np.std(est, axis=0, ddof=1)
    ratio = mc / d.std[:6]
    assert np.all(np.abs(ratio - 1) < 0.3), ratio
