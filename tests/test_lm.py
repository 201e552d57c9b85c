"""The structured solve: the Schur-complement step and marginal information equal the dense
ones, the unknowns pytree, and the segment simulator's exact input delay."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._estimate import lm as lm
from sysid_jax._estimate.unknowns import make_unknowns, mask_of
from sysid_jax._model.effects import ArmSpring, CoulombArm
from sysid_jax._model.model import Model
from sysid_jax._simulate.segments import Segment, simulate_segment, substeps_for

# Jitted, as the fit runs them (compiled whole rather than op by op: the tests' time halves).
_assemble = jax.jit(lm.assemble)
_schur_solve = jax.jit(lm.schur_solve)


def _random_problem(S=5, n=6, P=3, seed=0, links=(1, 1, 0, 1)):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((S, n, 2, P))
    B = rng.standard_normal((S, n, 2, 4))
    r = rng.standard_normal((S, n, 2))
    link = np.array(links, float)
    Cz = rng.standard_normal((S - 1, 4, P)) * link[:, None, None]
    Cx = rng.standard_normal((S - 1, 4, 4)) * link[:, None, None]
    cn = -rng.uniform(0.5, 2.0, (S - 1, 4)) * link[:, None]
    c = rng.standard_normal((S - 1, 4)) * link[:, None]
    return A, B, r, Cz, Cx, cn, c


def _dense(A, B, r, Cz, Cx, cn, c):
    """The full Jacobian [dz | dx_0 ... dx_{S-1}] and residual vector."""
    S, n, _, P = A.shape
    rows = []
    res = []
    for s in range(S):
        J = np.zeros((n * 2, P + 4 * S))
        J[:, :P] = A[s].reshape(-1, P)
        J[:, P + 4 * s: P + 4 * s + 4] = B[s].reshape(-1, 4)
        rows.append(J)
        res.append(r[s].reshape(-1))
    for j in range(S - 1):
        J = np.zeros((4, P + 4 * S))
        J[:, :P] = Cz[j]
        J[:, P + 4 * j: P + 4 * j + 4] = Cx[j]
        J[:, P + 4 * (j + 1): P + 4 * (j + 2)] = np.diag(cn[j])
        rows.append(J)
        res.append(c[j])
    return np.concatenate(rows), np.concatenate(res)


def test_schur_step_equals_dense_solve():
    A, B, r, Cz, Cx, cn, c = _random_problem()
    blocks = _assemble(*(jnp.asarray(x) for x in (r, c, A, B, Cz, Cx, cn)))
    J, res = _dense(A, B, r, Cz, Cx, cn, c)
    H = J.T @ J
    g = J.T @ res
    P = A.shape[-1]
    lam = 0.3
    dz_diag = np.diag(H)[:P]
    dx_diag = np.diag(H)[P:].reshape(-1, 4)
    dz, dx, pred = _schur_solve(blocks, lam, jnp.asarray(dz_diag), jnp.asarray(dx_diag),
                                  jnp.ones(P))
    delta = np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)
    # Both are direct solves of a well-conditioned 23 x 23 system in float64: agreement to
    # ~1e-12 relative; 1e-9 leaves room for the elimination order.
    np.testing.assert_allclose(np.concatenate([np.asarray(dz), np.asarray(dx).ravel()]), delta,
                               rtol=1e-9, atol=1e-11)
    # The predicted reduction is the quadratic model's: -g.d - 1/2 d.H.d.
    assert float(pred) == pytest.approx(-g @ delta - 0.5 * delta @ H @ delta, rel=1e-9)


def test_inactive_unknowns_are_removed_before_the_solve():
    # Holding a shared unknown (active 0) must give the step of the problem without it, not
    # the full problem's step with that entry zeroed afterwards.
    A, B, r, Cz, Cx, cn, c = _random_problem(seed=2)
    blocks = _assemble(*(jnp.asarray(x) for x in (r, c, A, B, Cz, Cx, cn)))
    J, res = _dense(A, B, r, Cz, Cx, cn, c)
    P = A.shape[-1]
    keep = np.r_[0, 2, P:J.shape[1]]  # unknown 1 held
    H = J[:, keep].T @ J[:, keep]
    g = J[:, keep].T @ res
    lam = 0.1
    delta = np.linalg.solve(H + lam * np.diag(np.diag(H)), -g)
    full = J.T @ J
    active = jnp.array([1.0, 0.0, 1.0])
    dz, dx, _ = _schur_solve(blocks, lam, jnp.asarray(np.diag(full)[:P]),
                               jnp.asarray(np.diag(full)[P:].reshape(-1, 4)), active)
    assert float(dz[1]) == 0.0
    np.testing.assert_allclose(np.concatenate([np.asarray(dz)[[0, 2]], np.asarray(dx).ravel()]),
                               delta, rtol=1e-9, atol=1e-11)


def test_marginal_information_equals_dense_schur_complement():
    A, B, r, Cz, Cx, cn, c = _random_problem(seed=1, links=(1, 0, 1, 1))
    blocks = _assemble(*(jnp.asarray(x) for x in (r, c, A, B, Cz, Cx, cn)))
    J, _ = _dense(A, B, r, Cz, Cx, cn, c)
    H = J.T @ J
    P = A.shape[-1]
    F, _ = lm.marginal_information(blocks)
    # F^-1 is the parameter block of H^-1 (the marginal covariance, up to s^2).
    np.testing.assert_allclose(np.linalg.inv(np.asarray(F)), np.linalg.inv(H)[:P, :P],
                               rtol=1e-9)


def test_unknowns_partition_by_name():
    model = Model(sj.qube_servo2(), 0.002, (CoulombArm(0.01), ArmSpring(0.1, 0.0)))
    unk = make_unknowns(model, ["coupling", "input_delay", "friction_arm"], dt=0.008)
    assert unk.names == ("coupling", "input_delay", "friction_arm")
    out = unk.to_model(jnp.array([np.log(2.0), 1.0, 2.0]))
    assert float(out.params.coupling) == pytest.approx(2 * float(model.params.coupling))
    assert float(out.delay) == pytest.approx(0.002 + 0.008)  # one unit = one sample
    assert out.effect_values()["coulomb_arm"]["friction_arm"] == pytest.approx(0.01 + 2 * 0.05)
    # Everything not named is untouched.
    assert out.effect_values()["arm_spring"] == model.effect_values()["arm_spring"]
    assert float(out.params.arm_inertia) == float(model.params.arm_inertia)
    with pytest.raises(ValueError, match="unknown names.*stiffnes"):
        mask_of(model, ["stiffnes"])
    with pytest.raises(ValueError, match="must start positive"):
        make_unknowns(Model(sj.FurutaParams(1, 1, -1, 1, 1, 1)), ["coupling"], 0.01)


@pytest.mark.statistical
@pytest.mark.parametrize("delay", [0.0031, 0.0125])
def test_segment_delay_is_exact_and_fifth_order(delay):
    # 125 Hz, a bang-bang input, a delay of a fraction of a sample and of one and a half (a
    # whole-sample delay is covered by the shooting tests): the segment simulator splits each
    # interval at the delayed switch, so it matches `simulate` (adaptive Dopri8 with the
    # switch times as jumps, tolerance 1e-12) as closely as Tsit5 integrates, and its error
    # falls like h^5 with the substeps (a factor 32 from 2 to 4; measured 18-36 over these
    # delays). (Smoothed Coulomb friction would spoil the order: tanh(w / 0.05) turns within
    # a fraction of a millisecond.)
    dt = 1 / 125
    t = np.arange(126) * dt
    v = np.where(np.random.default_rng(0).random(t.size) < 0.3, 1, 0).cumsum() % 2 * 14 - 7.0
    model = Model(sj.qube_servo2(), delay)
    x0 = np.array([0.3, 2.0, 3.0, 10.0])
    ref = np.asarray(sj.simulate(model, t, v, q0=x0[:2], qd0=x0[2:], rtol=1e-12, atol=1e-12).q)
    margin = 8
    data = Segment(jnp.asarray(t), jnp.asarray(np.concatenate([np.full(margin, v[0]), v])),
                   jnp.asarray(dt))
    errs = [np.max(np.abs(np.asarray(simulate_segment(model, jnp.asarray(x0), data,
                                                      margin=margin, substeps=k)[:, :2]) - ref))
            for k in (2, 4)]
    assert errs[1] < 1e-8, errs
    assert errs[0] / errs[1] > 12, errs
    assert substeps_for(dt, delayed=True) == 1 and substeps_for(dt) == 2
