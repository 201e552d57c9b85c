"""The residual torque's features, the dictionary, and settings that are data (fast)."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._estimate.unknowns import leaf_names, make_unknowns
from sysid_jax._judge.discover import families_for, with_residual
from sysid_jax._model.dictionary import dictionary
from sysid_jax._model.effects import COULOMB_EPS
from sysid_jax._model.model import Model
from sysid_jax._model.residual import Feature, ResidualTorque, feature_values, with_features

Q, QD, U = np.array([0.3, -0.2]), np.array([1.5, -2.0]), 4.0


def value(f: Feature) -> float:
    spec = jnp.asarray([f.row()])
    return float(feature_values(spec, jnp.asarray(Q), jnp.asarray(QD), jnp.asarray(U))[0])


@pytest.mark.parametrize("feature, expected", [
    (Feature("harmonic", "q1", "arm", a=8), math.sin(8 * 0.3)),
    (Feature("harmonic", "q2", "pendulum", a=2, b=math.pi / 2), math.cos(2 * -0.2)),
    (Feature("stribeck", "q1d", "arm", a=0.5),
     1.5 / math.sqrt(1.5**2 + COULOMB_EPS**2) / (1 + (1.5 / 0.5) ** 2) ** 2),
    (Feature("drag", "q2d", "pendulum"), -2.0 * 2.0),
    (Feature("cube", "q1", "arm"), 0.3**3),
    (Feature("saturation", "v", "arm", a=3.0), 3.0 - 4.0),
    (Feature("product", "v", "arm", other="q1d"), 4.0 * 1.5),
    (Feature("drag", "q1d", "arm", norm=2.0), 1.5 * 1.5 / 2.0),
])
def test_feature_values_are_their_formulas(feature, expected):
    assert value(feature) == pytest.approx(expected, rel=1e-12)


def test_residual_torque_is_nested_and_acts_on_its_joint():
    feats = [Feature("harmonic", "q1", "arm", a=8), Feature("drag", "q2d", "pendulum")]
    r = with_features(ResidualTorque(), feats)
    zero = r.terms(jnp.asarray(Q), jnp.asarray(QD), jnp.asarray(U))
    assert float(zero.arm_torque) == 0.0 and float(zero.pendulum_torque) == 0.0
    r = eqx.tree_at(lambda e: (e.c1, e.c2), r, (jnp.asarray(0.1), jnp.asarray(0.01)))
    t = r.terms(jnp.asarray(Q), jnp.asarray(QD), jnp.asarray(U))
    assert float(t.arm_torque) == pytest.approx(0.1 * math.sin(2.4), rel=1e-12)
    assert float(t.pendulum_torque) == pytest.approx(0.01 * -4.0, rel=1e-12)
    assert float(t.u) == U
    with pytest.raises(ValueError, match="at most 2 features"):
        with_features(ResidualTorque(), feats * 2)


def test_feature_choice_is_data_not_a_parameter_and_does_not_retrace():
    model = Model(sj.qube_servo2(), 0.0, (ResidualTorque(),))
    # The spec is a leaf, but not a quantity: a fit can never free it.
    assert leaf_names(model)[-2:] == ("c1", "c2") and "spec" not in leaf_names(model)
    unk = make_unknowns(model, ["c1"], 1e-3)
    assert unk.names == ("c1",)
    traces = []

    @eqx.filter_jit
    def accel(m, x):
        traces.append(1)
        return m.vector_field(x, jnp.asarray(1.0))

    x = jnp.asarray([0.3, 0.2, 1.0, -2.0])
    a = with_residual(model, [Feature("harmonic", "q1", "arm", a=8)])
    b = with_residual(model, [Feature("saturation", "v", "arm", a=0.5)])
    b = eqx.tree_at(lambda m: m.effects[0].c1, b, jnp.asarray(1.0, dtype=float))
    out_a, out_b = accel(a, x), accel(b, x)
    assert len(traces) == 1  # another feature is another array, not another program
    # With the saturated voltage (0.5 V instead of 1 V), the arm's acceleration is the nominal
    # model's at 0.5 V.
    ref = Model(sj.qube_servo2()).vector_field(x, jnp.asarray(0.5))
    np.testing.assert_allclose(np.asarray(out_b), np.asarray(ref), rtol=1e-12)
    assert not np.allclose(np.asarray(out_a), np.asarray(out_b))


def test_with_residual_keeps_found_coefficients():
    model = Model(sj.qube_servo2(), 0.0, (ResidualTorque(),))
    f1, f2 = Feature("cube", "q1", "arm"), Feature("drag", "q1d", "arm")
    m = with_residual(model, [f1])
    m = eqx.tree_at(lambda m: m.effects[0].c1, m, jnp.asarray(0.7))
    kept = with_residual(m, [f1, f2], keep=1).effects[0]
    assert float(kept.c1) == 0.7 and float(kept.c2) == 0.0
    with pytest.raises(ValueError, match="needs a model with a ResidualTorque"):
        with_residual(Model(sj.qube_servo2()), [f1], keep=1)
    appended = with_residual(Model(sj.qube_servo2()), [f1])
    assert isinstance(appended.effects[-1], ResidualTorque)


@pytest.mark.statistical  # end to end: the dictionary on a simulated record
def test_dictionary_families_are_named_once_and_normalised_on_the_data():
    fams = dictionary(5.0)
    labels = [f.label for f in fams]
    assert len(set(labels)) == len(labels)
    assert {f.joint for f in fams} == {"arm", "pendulum"}
    assert "arm: periodic in q1, 8 per turn" in labels
    data = sj.datasets.withheld_data(None, seconds=2.0)
    normed = families_for([data])
    assert [f.label for f in normed][:16] == labels[:16]
    # Divided by its RMS on the data, every feature has unit RMS there.
    t, q = np.asarray(data.t), np.asarray(data.q)
    qd = sj.estimate_velocities(data).qd
    for fam in normed[::7]:
        for f in fam.features:
            spec = jnp.asarray([f.row()])
            val = np.asarray(feature_values(spec, jnp.asarray(q), jnp.asarray(qd),
                                            jnp.asarray(data.v)))[:, 0]
            assert np.sqrt(np.mean(val**2)) == pytest.approx(1.0, rel=1e-9), f.name
    assert len(t) == len(q)


def test_family_descriptions_read_as_sizes():
    fam = next(f for f in dictionary(5.0) if f.label == "arm: periodic in q1, 8 per turn")
    assert fam.describe([0.3, 0.4]) == "periodic in q1 on the arm, 8 per turn, 0.5 V-equivalent"
    assert fam.variables == ["q1"]
    sat = next(f for f in dictionary(5.0) if f.kind == "saturation")
    assert "1 is a hard clip" in sat.describe([0.98])
    prod = next(f for f in dictionary(5.0) if f.kind == "speed-dependent gain")
    assert prod.variables == ["q1d", "v"]
    assert dataclasses.replace(fam.features[0], norm=2.0).row()[-1] == 2.0
    assert jax.numpy.asarray(0.0).dtype == jnp.float64  # the suite runs in float64
