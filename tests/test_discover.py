"""Discovery and the selection's repairs, end to end. Each case is a full diagnosis (~30 s once
compiled, and the first compiles the dictionary search's solver for ~40 s), so they run with
`pytest -m slow`; the default suite reaches the search through the real-log example, and the
benchmark (`bench_diagnose.py --outside`) runs six outside effects over six seeds."""

from functools import cache

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._data import excitation
from sysid_jax._judge.diagnose import diagnose
from sysid_jax._model.residual import Feature, ResidualTorque, with_features
from sysid_jax.cli.flags import flag_words

STEP = 2 * np.pi / 2048


def _quantised(traj, seed, hold="zoh"):
    rng = np.random.default_rng(seed)
    q = sj.quantise(traj.q, STEP, offset=rng.uniform(0, STEP, 2))
    return sj.Trajectory(traj.t, q, traj.v, hold=hold)


@cache
def cogging_case(amplitude: float = 0.05, per_turn: int = 8, seed: int = 0):
    """A cogging torque a sin(n q1 + 0.3) on the arm: no library effect has it."""
    r = with_features(ResidualTorque(), [Feature("harmonic", "q1", "arm", a=per_turn, b=0.3)])
    r = eqx.tree_at(lambda e: e.c1, r, jnp.asarray(amplitude, dtype=float))
    t = np.arange(10001) / 1000.0
    v = excitation.swing(t, f_swing=1.6, f_slow=0.23)
    data = _quantised(sj.simulate(sj.qube_servo2(), t, v, effects=[r]), seed)
    return diagnose(data)


@pytest.mark.slow  # ~60 s; the benchmark runs 6 seeds, the real-log example the search
def test_cogging_is_discovered_on_the_arm_as_periodic_in_q1():
    d = cogging_case()
    un = d.to_json()["unexplained"]
    assert d.verdict == [], d.conclusion  # no library effect is a cogging torque
    assert un["searched"] and un["gap_share"] > 0.9
    (found,) = un["discovered"]
    assert found["joint"] == "arm" and found["features"] == ["q1"]
    assert "8 per turn" in found["description"]
    assert found["reduction"] >= 0.5
    # The amplitude is recovered: sqrt(s^2 + c^2) of the two terms, within 5 % (the fit's
    # std is ~0.1 %; the rest is what the nominal parameters absorb of it).
    s, c = (t["coefficient"] for t in found["terms"])
    assert np.hypot(s, c) == pytest.approx(0.05, rel=0.05)
    assert {t["name"] for t in found["terms"]} == {"sin(8 q1)", "cos(8 q1)"}
    series = d._series["discovered"][0]
    assert series["x_name"] == "q1" and series["torque"].shape == series["residual"].shape


@pytest.mark.slow
def test_a_negative_delay_is_not_selected_and_the_report_says_why():
    # A continuous input (linear between samples) read as held looks like a delay of minus
    # half a sample; no rig has one, so it is not evidence, and the report names the hold.
    t = np.arange(10001) / 1000.0
    v = excitation.multisine(t, amplitude=3.0, seed=3)
    plant = sj.simulate(sj.qube_servo2(), t, v, hold="continuous")
    d = diagnose(_quantised(plant, 1, hold="zoh"))
    row = next(e for e in d.effects if e["name"] == "input_delay")
    assert "input_delay" not in d.verdict, d.conclusion
    assert row["evidence"]["refitted"], "the delay should be screened as promising"
    delay = row["params"]["input_delay"]["value"]
    assert -0.75e-3 < delay < -0.25e-3  # about minus half a sample
    # Python says the suggested setting as an argument, the command line as a flag.
    assert row["evidence"]["bound"] is not None and 'hold="continuous"' in row["evidence"]["bound"]
    assert 'read the files with `hold="continuous"` of `read_trajectory`' in d.conclusion
    assert "--" not in d.conclusion
    cli = d.to_json(advice=flag_words)
    assert "read the files with --hold continuous" in cli["conclusion"]
    bound = next(e for e in cli["effects"] if e["name"] == "input_delay")["evidence"]["bound"]
    assert "(--hold continuous)" in bound


@pytest.mark.slow
def test_a_forced_wrong_first_pick_is_dropped_by_the_backward_step(monkeypatch):
    # Coulomb friction on the arm and an input delay. The backward step on its own: the
    # first pick is made wrong here, a deadzone, which absorbs part of both (a
    # voltage-dependent torque against the motion). (The one natural wrong first pick seen in
    # 16 two-effect diagnoses is the next test's.) The later rounds add the true effects; the
    # backward step must then drop the deadzone, which no longer earns its place, leaving
    # exactly the withheld pair.
    from sysid_jax._judge import selection as sel

    real_select, calls = sel.select, []

    def wrong_first(tests, group_z):
        calls.append(1)
        if len(calls) > 1:
            return real_select(tests, group_z)
        dz = next(c for c in tests if c.name == "deadzone")
        assert dz.refitted and dz.reduction > 0.1, "the deadzone should explain part of it"
        return sel.Round(tests, dz, ["deadzone"], {})

    monkeypatch.setattr(sel, "select", wrong_first)
    R = sj.datasets.REFERENCE_MAGNITUDE
    data = sj.datasets.withheld_data(
        {"coulomb_arm": R["coulomb_arm"], "input_delay": R["input_delay"]}, seed=1, scale=1.5)
    # Every candidate refitted in the first round.
    d = diagnose(data, search=sj.EffectSearch(screen_top=7))
    assert sorted(d.verdict) == ["coulomb_arm", "input_delay"], d.conclusion
    assert "deadzone was dropped again" in d.conclusion


@pytest.mark.slow
def test_a_spring_taken_first_for_an_offset_gives_way_to_it():
    # A deadzone and an input offset (1.5x their reference magnitudes). With the deadzone still
    # missing, a spring's stiffness helps too, so the first round takes arm_spring, which
    # contains the offset, over input_offset itself (measured: both remove ~100 % of the gap,
    # the spring significantly more). Once the deadzone is in, the simpler offset must take the
    # spring's place: the exact set.
    R = sj.datasets.REFERENCE_MAGNITUDE
    data = sj.datasets.withheld_data({"deadzone": R["deadzone"], "input_offset": R["input_offset"]},
                            seed=0, scale=1.5)
    d = diagnose(data)
    assert d.rounds[0][0]["name"] == "arm_spring" and d.rounds[0][0]["evidence"]["passes"]
    assert sorted(d.verdict) == ["deadzone", "input_offset"], d.conclusion
    assert "input_offset took the place of arm_spring" in d.conclusion
