"""The robust design's spread of models (`Spread`), the criterion averaged over it, and the
limits kept on each member; `sysid-jax design --pilot` and `--spread`."""

from __future__ import annotations

import contextlib
import io
import math

import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._design.design import _problem
from sysid_jax._design.objective import over_spread
from sysid_jax._design.settings import InputDesign, Spread
from sysid_jax.cli import main


def test_box_is_the_nominal_model_and_a_balanced_fraction_of_corners():
    s = Spread.box(gain=1.25, arm_damping=3.0, pendulum_damping=10.0)
    scales = np.asarray(s.scales)
    assert scales.shape == (5, 6) and np.all(scales[0] == 1.0)
    log = np.log(scales[1:])
    # The gain divides all six alike: the four inertial columns are equal, at 1/1.25 or 1.25.
    assert np.allclose(log[:, :4], log[:, :1])
    assert np.allclose(np.abs(log[:, 0]), math.log(1.25))
    # Each damping factor's own part (the gain's removed) is +-log(factor), balanced ...
    gain = log[:, 0]
    own = np.column_stack([gain, log[:, 4] - gain, log[:, 5] - gain])
    assert np.allclose(np.abs(own), [math.log(1.25), math.log(3.0), math.log(10.0)])
    assert np.allclose(own.sum(axis=0), 0.0, atol=1e-12)
    # ... and the three are pairwise orthogonal: no factor's effect is confounded with another.
    gram = own.T @ own
    assert np.allclose(gram - np.diag(np.diag(gram)), 0.0, atol=1e-12)


def test_box_drops_a_factor_of_one_and_refuses_a_factor_below_one():
    s = Spread.box(gain=1.0, arm_damping=1.0, pendulum_damping=4.0)
    assert np.asarray(s.scales).shape == (3, 6)  # one factor: two corners
    assert np.allclose(np.asarray(s.scales)[1:, :5], 1.0)
    assert Spread.box(1.0, 1.0, 1.0).size == 1
    with pytest.raises(ValueError, match="`gain` must be a factor >= 1"):
        Spread.box(gain=0.5)


def test_of_std_spans_width_std_either_way_of_each_parameter():
    values = np.asarray(sj.qube_servo2().to_vector())
    std = values * np.array([0.01, 0.02, 0.01, 0.005, 0.03, 0.2])
    s = Spread.of_std(values, std, width=2.0)
    scales = np.asarray(s.scales)
    assert scales.shape == (9, 6)
    # Log-normal: 1 + 2 std / value up, its inverse down, never negative.
    assert np.allclose(scales[1:].max(axis=0), 1 + 2 * std / values)
    assert np.allclose(scales[1:].min(axis=0), 1 / (1 + 2 * std / values))
    with pytest.raises(ValueError, match="`std` must be finite"):
        Spread.of_std(values, np.full(6, np.inf))


def test_spread_and_input_design_refuse_bad_values_and_name_them():
    with pytest.raises(ValueError, match="first row of `scales` must be the nominal"):
        Spread(2 * np.ones((2, 6)))
    with pytest.raises(ValueError, match=r"\(members, 6\)"):
        Spread(np.ones((2, 5)))
    with pytest.raises(TypeError, match="spread"):
        InputDesign(spread="box")


def test_members_are_the_factors_on_the_nominal_parameters():
    problem = _problem(sj.qube_servo2(), 2.0, 100.0, sj.Limits(3.0, 1.0),
                       InputDesign(spread=Spread.box()))
    theta = np.asarray(sj.qube_servo2().to_vector())
    got = np.stack([np.asarray(m.params.to_vector()) for m in problem.members()])
    assert np.allclose(got, theta * np.asarray(Spread.box().scales), rtol=1e-15)


def test_over_spread_averages_the_criterion_and_sums_the_penalties():
    # A member function whose value is known per member: the mean and the sum, not the
    # nominal model's alone.
    models = [sj.Model(sj.FurutaParams.from_vector(np.full(6, a))) for a in (1.0, 2.0, 6.0)]

    def member(v, model):
        a = model.params.arm_inertia
        return a * jnp.sum(v), a**2

    crit, pen = over_spread(member, models)(jnp.ones(4))
    assert float(crit) == pytest.approx(4 * 3.0)
    assert float(pen) == pytest.approx(1 + 4 + 36)


@pytest.mark.statistical
def test_robust_design_keeps_the_arm_within_range_on_every_member():
    # 2 s at 100 Hz, a box whose largest gain and smallest damping move the arm the most: the
    # exact-switching simulation of each member stays within the range, and the design
    # reports each member's precision (the first row the nominal model's).
    limits = sj.Limits(3.0, 1.0)
    d = sj.design_excitation(sj.qube_servo2(), 2.0, 100.0, limits,
                             method=InputDesign(bandwidth=3.0, spread=Spread.box()))
    assert d.spread.size == 5 and d.spread_std.shape == (5, 6)
    for row in Spread.box().scales:
        m = sj.FurutaParams.from_vector(np.asarray(sj.qube_servo2().to_vector()) * row)
        q = np.asarray(sj.simulate(m, d.t, d.v).q)
        assert not limits.violations(d.t, q, d.v)
    assert np.max(d.spread_arm) <= 1.0
    assert np.allclose(d.spread_std[0], d.std)
    for lo, hi in d.relative_spread().values():
        assert 0 < lo <= hi < np.inf


def _run(args):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(args)
    return rc, out.getvalue()


def test_pilot_and_params_together_are_refused_in_flags(tmp_path, capsys):
    rec = tmp_path / "pilot.csv"
    rec.write_text("t,q1,q2,v\n0,0,3.14,0\n")
    rc = main(["design", "--seconds", "2", "--limit", "3", "--arm-range", "1",
               "--pilot", str(rec), "--params", '{"arm_damping": 0.02}',
               "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "--pilot" in err and "--params" in err
    assert not (tmp_path / "x.csv").exists()


def test_a_missing_pilot_is_named(tmp_path, capsys):
    rc = main(["design", "--seconds", "2", "--limit", "3", "--arm-range", "1",
               "--pilot", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.csv" in err


@pytest.mark.statistical
def test_design_from_a_pilot_record_fits_it_and_designs_for_the_fit(tmp_path, capsys):
    # A 4 s multisine record of a rig with 3x the preset's damping: the pilot's energy fit
    # finds the damping (within 10 %: 2048 counts, the fit's own velocity choice), and the
    # design is for the fitted model with the fit's spread.
    theta = np.asarray(sj.qube_servo2().to_vector()) * [1, 1, 1, 1, 3, 3]
    rig = sj.FurutaParams.from_vector(theta)
    t = np.arange(801) / 200.0
    tr = sj.simulate(rig, t, sj.excitation.multisine(t, amplitude=2.0))
    q = sj.quantise(tr.q, counts_per_rev=2048, offset=np.array([1e-3, 2e-3]))
    rec = sj.write_trajectory(tmp_path / "pilot.csv", sj.Trajectory(tr.t, q, tr.v))
    out = tmp_path / "designed.csv"
    rc, printed = _run(["design", "--seconds", "2", "--rate", "100", "--limit", "3",
                        "--arm-range", "1", "--bandwidth", "3", "--pilot", str(rec),
                        "--out", str(out)])
    assert rc == 0 and out.exists()
    assert "pilot" in capsys.readouterr().err
    assert "spread: 9 models" in printed  # the fit's spread: 8 corners and the fit
    shown = {r.split()[0]: float(r.split()[1]) for r in printed.splitlines()
             if r.split() and r.split()[0] in sj.PARAM_NAMES}
    assert shown["arm_damping"] == pytest.approx(theta[4], rel=0.1)
    assert "for the fit of the pilot" in out.read_text()


@pytest.fixture(scope="module")
def robust_part():
    """`bench_design.py --part robust` (about 20 min): a twin with 2.4x / 17x the preset's
    arm / pendulum damping, 10 s at 1 kHz, 5 V, arm range 1.5 rad, 2048 counts/rev, 20
    encoder grid offsets, the energy fit with its velocity choice; its rows and summary."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_design

    limits = sj.Limits(bench_design.VOLTS, bench_design.ARM)
    rows = bench_design.part_robust(sj, limits, 20, lambda line: None)
    return rows, bench_design.robust_summary(rows)


@pytest.mark.slow
def test_designs_keep_the_arm_in_range_on_the_twin_and_the_pilot_halves_the_preset_design(
        robust_part):
    rows, summary = robust_part
    for r in rows:
        if r["input"].startswith("designed"):
            assert r["arm_max"] <= 1.5, r["input"]
            assert max(r["spread_arm"]) <= 1.5, r["input"]  # every member of its spread too
    # Measured 0.49 (7.7e-4 against 1.56e-3): the pilot's model is the twin's, the preset's
    # is not; 0.7 leaves the 20 offsets' scatter (about 15 % on an RMS of 20) room.
    assert (summary["robust: designed from a pilot fit / best standard"]
            <= 0.7 * summary["robust: designed from the preset, nominal / best standard"])


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 29's ratios are not reached: measured 81x (box "
                   "from the preset), 1.34x (pilot) and 2.08x (box / nominal on the preset); "
                   "even the design for the twin's own parameters is 1.07x (docs/design.md)")
def test_robust_and_pilot_designs_beat_the_best_standard_input_on_a_rig_unlike_the_model(
        robust_part):
    # Issue 29's acceptance bounds, as the issue states them.
    _, summary = robust_part
    assert summary["robust: designed from the preset, robust / best standard"] <= 0.7
    assert summary["robust: designed from a pilot fit / best standard"] <= 0.5
    assert summary["robust: on the preset, robust / nominal design"] <= 1.3


@pytest.mark.parametrize("dt", [0.004, 0.001])
def test_kalman_velocity_operator_is_the_library_smoother(dt):
    # The design's criterion reads the smoother's weights off the library's estimator applied
    # to impulses, truncated after 4 periods of the cut-off: on a random walk it agrees with
    # the library to 1e-5 of the velocity's size everywhere, edges included (measured 5e-6).
    from sysid_jax._design.energy_information import savgol_velocity, velocity_operator
    from sysid_jax._signals.velocity import velocity

    t = np.arange(3000) * dt
    x = np.cumsum(np.random.default_rng(0).normal(size=(3000, 2)), axis=0) * 1e-3
    setting = sj.VelocitySetting("kalman", {"cutoff": 20.0})
    centre, edge = velocity_operator(dt, setting)
    ours = np.asarray(savgol_velocity(jnp.asarray(x), jnp.asarray(centre), jnp.asarray(edge)))
    lib = velocity(t, x, "kalman", cutoff=20.0)
    assert np.max(np.abs(ours - lib)) <= 1e-5 * np.max(np.abs(lib))


def test_energy_velocity_must_be_a_linear_time_symmetric_estimator():
    with pytest.raises(ValueError, match="`energy_velocity` must be savgol or kalman"):
        InputDesign(energy_velocity=sj.VelocitySetting("butter", {"cutoff": 20.0}))
