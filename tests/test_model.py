"""The parameter module, physical conversions and the angle conventions."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sysid_jax as sj
from helpers import quantised, reference_rig, rel_err, unchecked


def test_vector_round_trip():
    p = sj.qube_servo2()
    assert np.array_equal(np.asarray(sj.FurutaParams.from_vector(p.to_vector()).to_vector()),
                          np.asarray(p.to_vector()))
    assert list(p.as_dict()) == list(sj.PARAM_NAMES)


def test_from_vector_rejects_wrong_length():
    with unchecked(), pytest.raises(ValueError, match="`theta` must have a last axis of length 6"):
        sj.FurutaParams.from_vector(jnp.ones(5))


def test_physical_round_trip():
    # Uniform-rod pendulum: to_physical recovers mass, centre of mass and arm length exactly
    # (up to float rounding), and the arm's viscous friction once km is given.
    p = sj.from_physical(pendulum_mass=0.024, arm_length=0.085, pendulum_length=0.129,
                         arm_inertia=5.7e-5, kt=0.042, km=0.042, Rm=8.4,
                         arm_viscous_friction=5e-4, pendulum_viscous_friction=3e-5)
    phys = sj.to_physical(p, kt=0.042, Rm=8.4, km=0.042)
    assert phys.pendulum_mass == pytest.approx(0.024, rel=1e-12)
    assert phys.pendulum_com == pytest.approx(0.129 / 2, rel=1e-12)
    assert phys.arm_length == pytest.approx(0.085, rel=1e-12)
    assert phys.arm_viscous_friction == pytest.approx(5e-4, rel=1e-9)
    assert phys.pendulum_damping == pytest.approx(3e-5, rel=1e-12)


def test_from_physical_rejects_nonpositive():
    with pytest.raises(ValueError, match="`pendulum_mass` must be positive"):
        sj.from_physical(pendulum_mass=0.0, arm_length=0.1, pendulum_length=0.1,
                         arm_inertia=1e-5, kt=0.04, km=0.04, Rm=8.0)


def test_convention_round_trip():
    q = np.random.default_rng(0).normal(size=(50, 2))
    for conv in (sj.Convention("down"), sj.Convention("up", -1, -1), sj.Convention("down", 1, -1)):
        assert np.allclose(np.asarray(conv.q_from_lab(conv.q_to_lab(q))), q, atol=1e-15)
    assert np.allclose(np.asarray(sj.Convention("down").q_to_lab(q))[:, 1], q[:, 1] + np.pi)


def test_convention_bad_values():
    with unchecked(), pytest.raises(ValueError, match="`pendulum_zero` must be 'up' or 'down'"):
        sj.Convention("sideways")
    with pytest.raises(ValueError, match="`arm_sign` must be"):
        sj.Convention("up", 2)


@pytest.mark.statistical
@pytest.mark.parametrize(
    "conv", [sj.Convention("down"), sj.Convention("down", 1, -1), sj.Convention("up", -1, -1)]
)
def test_fit_reports_seed_convention(conv):
    # The same experiment expressed in another convention must give the same parameters
    # (lab convention) to float rounding: the estimator converts before building rows.
    params, traj = reference_rig()
    data = quantised(traj)
    ref = sj.fit_energy(data).theta
    other = data.in_convention(conv)
    assert other.convention == conv
    assert not np.allclose(np.asarray(other.q), np.asarray(data.q))
    assert np.allclose(np.asarray(sj.fit_energy(other).theta), np.asarray(ref), rtol=1e-9)
    assert np.max(np.abs(rel_err(ref, params.to_vector()))) < 2e-3


def test_trajectory_shape_errors():
    t = jnp.linspace(0, 1, 10)
    with unchecked():
        with pytest.raises(ValueError, match="input `v` and times `t` must have the same length"):
            sj.Trajectory(t, jnp.zeros((10, 2)), jnp.zeros(9))
        with pytest.raises(ValueError, match="`q` must have shape"):
            sj.Trajectory(t, jnp.zeros((10, 3)), jnp.zeros(10))


# --- the vectorisable float64 cosine (sysid_jax._model.fastmath) ----------------------------------
# Its range reduction is exact for |x| < 2^20 pi/2 (~1.6e6), so the only errors left are the
# polynomials' roundings: within two ulps of 1 (4.4e-16) of the correctly rounded libm value.
COS_ATOL = 4.5e-16


def test_fast_cos_matches_numpy_over_many_revolutions():
    from sysid_jax._model.fastmath import cos

    rng = np.random.default_rng(0)
    x = np.concatenate([
        rng.uniform(-10, 10, 100_000),
        rng.uniform(-1e6, 1e6, 100_000),
        np.arange(-64, 65) * (np.pi / 4),  # octant boundaries, where the quadrant flips
        np.nextafter(np.arange(-64, 65) * (np.pi / 2), np.inf),
        [0.0, -0.0, 1e-300, np.pi, -np.pi],
    ])
    np.testing.assert_allclose(np.asarray(cos(x)), np.cos(x), rtol=0, atol=COS_ATOL)
    assert np.all(np.isnan(np.asarray(cos(np.array([np.nan, np.inf, -np.inf])))))
    # float32 goes to jnp.cos unchanged
    x32 = np.linspace(-5, 5, 101, dtype=np.float32)
    out = cos(x32)
    assert out.dtype == np.float32
    np.testing.assert_allclose(np.asarray(out), np.cos(x32), atol=1e-6)


@given(st.floats(-1.6e6, 1.6e6, allow_nan=False))
@settings(max_examples=300, deadline=None)
def test_fast_cos_property(x):
    from sysid_jax._model.fastmath import cos

    assert abs(float(cos(np.float64(x))) - np.cos(x)) <= COS_ATOL
