"""The score statistics of the dictionary screen: from one linearisation with the slots'
columns added per choice (`score_residual_slots`) they equal those of a full linearisation per
choice (`score_tests`), with every slot free and with one slot kept.

Slow (~80 s): the fits compile a solver for a model of their own; the default suite runs the
screen through the real-log example."""

from functools import cache

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._data import excitation
from sysid_jax._estimate.shooting.score import score_residual_slots, score_tests
from sysid_jax._judge.discover import screen, with_residual
from sysid_jax._judge.evidence import MAX_DELAY
from sysid_jax._model.dictionary import Family
from sysid_jax._model.residual import Feature, ResidualTorque, slot_names, with_features

SEGMENT = 0.25
COG = Feature("harmonic", "q1", "arm", a=3, b=0.0, norm=1.0)


@cache
def case():
    """3 s of a swing with a small cogging torque (3 per turn), fitted with a residual torque
    that holds it in slot 1; slot 2 is free."""
    r = with_features(ResidualTorque(), [COG])
    r = eqx.tree_at(lambda e: e.c1, r, jnp.asarray(0.05))
    t = np.arange(3001) / 1000.0
    v = excitation.swing(t, f_swing=1.6, f_slow=0.23)
    truth = sj.simulate(sj.qube_servo2(), t, v, effects=[r])
    step = 2 * np.pi / 2048
    data = sj.Trajectory(t, sj.quantise(truth.q, step, offset=np.array([0.3, 0.7]) * step), v)
    fit = sj.fit_shooting(data, effects=[with_features(ResidualTorque(), [COG])],
                          solver=sj.MultipleShooting(active=["c1"], segment=SEGMENT,
                                                     max_delay=MAX_DELAY, estimate_delay=True))
    assert fit.converged, fit.message
    return data, fit


FEATURES = [Feature("drag", "q1d", "arm", norm=3.0), Feature("cube", "q2", "pendulum", norm=0.5),
            Feature("harmonic", "q1", "arm", a=5, b=np.pi / 2, norm=1.0)]


@pytest.mark.slow
def test_slot_scores_equal_a_full_linearisation_per_choice():
    data, fit = case()
    # Slot 1 kept (estimated in the fit), slot 2 tried with each feature.
    specs = [np.asarray(with_features(ResidualTorque(), [COG, f]).spec) for f in FEATURES]
    fast = score_residual_slots(fit, data, fit.model, np.stack(specs), [[["c2"]]] * 3,
                                max_delay=MAX_DELAY)
    for f, (got,) in zip(FEATURES, fast, strict=True):
        model = with_residual(fit.model, [COG, f], keep=1)
        want = score_tests(fit, data, {"f": ["c2"]}, model=model,
                           max_delay=MAX_DELAY)["f"]
        # The same arithmetic on the same columns, assembled in another order: agreement to
        # rounding of a statistic that is a ratio of sums over ~6000 residuals.
        assert got == pytest.approx(want, rel=1e-8)
        assert want > 0


@pytest.mark.slow
def test_the_screen_ranks_the_missing_feature_first_and_pads_without_effect():
    data, fit = case()
    # On top of a fit *without* the cogging torque's slot estimated, the screen over a few
    # families puts the cogging family first; the padding choices change nothing.
    nominal = sj.fit_shooting(data, effects=[ResidualTorque()],
                              solver=sj.MultipleShooting(active=[], segment=SEGMENT,
                                                         max_delay=MAX_DELAY, estimate_delay=True))
    cog = Family("periodic in q1", "arm",
                 (COG, Feature("harmonic", "q1", "arm", a=3, b=np.pi / 2, norm=1.0)),
                 "3 per turn")
    others = [Family(f.name, f.joint, (f,)) for f in FEATURES]
    ranked = screen(nominal, [data], [*others, cog], max_delay=MAX_DELAY)
    assert ranked[0][0] is cog
    assert len(ranked) == 4
    labels = {f.label: s for f, s in ranked}
    direct = score_tests(nominal, data, {"cog": slot_names(list(cog.features))},
                         model=with_residual(nominal.model, list(cog.features)),
                         max_delay=MAX_DELAY)["cog"]
    assert labels[cog.label] == pytest.approx(direct, rel=1e-8)
