"""The structured solve: the Schur-complement step and marginal information equal the dense
ones, the solver's init / step / terminate / postprocess equal its loop, its outcomes reach the
`ShootingFit`, the unknowns pytree, and the segment simulator's exact input delay."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from helpers import quantised, reference_rig
from sysid_jax._estimate import lm as lm
from sysid_jax._estimate.shooting import MultipleShooting, fit_shooting
from sysid_jax._estimate.shooting.result import (
    CODES,
    RESULTS,
    as_result,
    code_of,
)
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


class _Toy:
    """A small nonlinear problem with the shooting structure: 3 shared unknowns, 4 segments
    of 5 two-angle residuals (tanh of a random linear map of (z, x_s)), and continuity
    defects x_j + tanh(K z + x_j) / 10 - x_{j+1} between consecutive segments."""

    S, n, P = 4, 5, 3

    def __init__(self, seed=3):
        rng = np.random.default_rng(seed)
        self.M = jnp.asarray(rng.standard_normal((self.S, 2 * self.n, self.P + 4)) * 0.7)
        self.Y = jnp.asarray(rng.standard_normal((self.S, self.n, 2)) * 0.5)
        self.K = jnp.asarray(rng.standard_normal((4, self.P)) * 0.3)
        self.y0 = (jnp.zeros(self.P), jnp.asarray(rng.standard_normal((self.S, 4)) * 0.1))

    def segment(self, z, xs, M, Y):
        return jnp.tanh(M @ jnp.concatenate([z, xs])).reshape(self.n, 2) - Y

    def link(self, z, xj):
        return xj + 0.1 * jnp.tanh(self.K @ z + xj)

    def residuals(self, z, x):
        r = jax.vmap(self.segment, in_axes=(None, 0, 0, 0))(z, x, self.M, self.Y)
        return r, jax.vmap(self.link, in_axes=(None, 0))(z, x[:-1]) - x[1:]

    def cost_of(self, z, x):
        r, c = self.residuals(z, x)
        return 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))

    def linearise(self, z, x):
        r, c = self.residuals(z, x)
        seg = (None, 0, 0, 0)
        A = jax.vmap(jax.jacfwd(self.segment, 0), in_axes=seg)(z, x, self.M, self.Y)
        B = jax.vmap(jax.jacfwd(self.segment, 1), in_axes=seg)(z, x, self.M, self.Y)
        Cz = jax.vmap(jax.jacfwd(self.link, 0), in_axes=(None, 0))(z, x[:-1])
        Cx = jax.vmap(jax.jacfwd(self.link, 1), in_axes=(None, 0))(z, x[:-1])
        cn = -jnp.ones((self.S - 1, 4))
        return self.cost_of(z, x), lm.assemble(r, c, A, B, Cz, Cx, cn)

    def problem(self, **box):
        P = self.P
        return lm.Problem(self.linearise, self.cost_of, box.get("active", jnp.ones(P)),
                          box.get("lower", jnp.full(P, -jnp.inf)),
                          box.get("upper", jnp.full(P, jnp.inf)),
                          box.get("cap", jnp.full(P, jnp.inf)))


_TOY = _Toy()
# Bounds that press and a cap that shortens the first steps, one unknown held.
_BOX = {"lower": jnp.array([-0.01, -1.0, -1.0]), "upper": jnp.full(3, jnp.inf),
        "cap": jnp.array([0.02, 0.05, 0.05]), "active": jnp.array([1.0, 1.0, 0.0])}
_FREE = {"lower": jnp.full(3, -jnp.inf), "upper": jnp.full(3, jnp.inf),
         "cap": jnp.full(3, jnp.inf), "active": jnp.ones(3)}


def _solver(rtol=1e-12, atol=1e-12):
    return lm.SchurLevenbergMarquardt(rtol=rtol, atol=atol, gtol=1e-10)


# Every argument traced: one compiled program for all the cases below.
_solve = jax.jit(lambda y, box, max_steps, rtol, atol: lm.least_squares(
    _solver(rtol, atol), _TOY.problem(**box), y, max_steps=max_steps))
_init = jax.jit(lambda y, box: _solver().init(_TOY.problem(**box), y))
_step = jax.jit(lambda y, state, box: _solver().step(_TOY.problem(**box), y, state))
_terminate = jax.jit(lambda y, state, box: _solver().terminate(_TOY.problem(**box), y, state))
_postprocess = jax.jit(lambda y, state, result, box: _solver().postprocess(
    _TOY.problem(**box), y, state, result))


def test_steps_by_hand_equal_the_solve():
    # `init`, then `step` while `terminate` says go on, reproduce `least_squares` (its
    # `lax.while_loop` over the same methods): the same iterates and outcome. Each step is
    # compiled on its own here, so XLA may fuse it differently than the loop body; the
    # operations are the same, so at most the last bits can differ (none do on CPU), and
    # a few steps of this well-conditioned problem amplify that far less than to 1e-12.
    max_steps = 30
    full = _solve(_TOY.y0, _BOX, max_steps, 1e-12, 1e-12)
    y, state = _TOY.y0, _init(_TOY.y0, _BOX)
    costs = [float(state.cost)]
    for k in range(max_steps):
        done, result = _terminate(y, state, _BOX)
        assert bool(done) == (k > 0 and k == int(full.steps))
        if done:
            break
        y, state = _step(y, state, _BOX)
        assert int(state.step) == k + 1
        costs.append(float(state.cost))
    assert 2 < int(full.steps) < max_steps  # converged, after a few steps
    assert bool(result == lm.RESULTS.successful) and bool(full.result == result)
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))  # accepted or held
    out = _postprocess(y, state, result, _BOX)
    for mine, theirs in [(out.z, full.z), (out.x, full.x), (out.cost, full.cost),
                         (out.lam, full.lam)]:
        np.testing.assert_allclose(np.asarray(mine), np.asarray(theirs), rtol=1e-12, atol=0)
    assert int(out.steps) == int(full.steps)
    assert float(out.z[2]) == 0.0 and float(out.z[0]) >= -0.01  # held, and within its box


def test_outcomes_of_the_solver():
    out = _solve(_TOY.y0, _FREE, 50, 1e-12, 1e-12)
    assert bool(out.result == lm.RESULTS.successful)
    assert float(out.z[2]) != 0.0 and float(out.z[0]) < -0.01  # free: beyond _BOX's bounds
    out = _solve(_TOY.y0, _FREE, 1, 1e-12, 1e-12)
    assert bool(out.result == lm.RESULTS.max_steps_reached) and int(out.steps) == 1
    z0, x0 = _TOY.y0
    out = _solve((z0, x0.at[0, 0].set(jnp.nan)), _FREE, 50, 1e-12, 1e-12)
    assert bool(out.result == lm.RESULTS.nonfinite) and int(out.steps) == 0
    # Any accepted step "lowers the cost by under rtol and moves under atol": stalled.
    out = _solve(_TOY.y0, _FREE, 50, 1.0, jnp.inf)
    assert bool(out.result == lm.RESULTS.stagnation) and int(out.steps) == 1
    assert lm.RESULTS[lm.RESULTS.max_steps_reached].startswith("the maximum number of steps")
    with pytest.raises(ValueError, match="`window` must be at least 1"):
        lm.SchurLevenbergMarquardt(rtol=0.0, atol=0.0, window=0)


def test_fit_outcomes_and_codes():
    # The fit's outcomes extend the solver's and keep the codes of its JSON.
    assert [code_of(r) for r in CODES] == list(range(6))
    assert bool(as_result(lm.RESULTS.stagnation) == RESULTS.stagnation)
    assert bool(as_result(1) == RESULTS.max_steps_reached)
    assert RESULTS[RESULTS.worse_than_start].startswith("the result predicts the held-out")
    with pytest.raises(TypeError, match="`result` must be a `RESULTS` item or a code 0..5"):
        as_result(6)


@pytest.mark.statistical  # one compile of the fit's solve
@pytest.mark.filterwarnings("ignore:the data barely determine")
def test_max_steps_reaches_the_shooting_fit():
    params, traj = reference_rig(1.0)
    start = sj.FurutaParams.from_vector(1.3 * np.asarray(params.to_vector()))
    solver = MultipleShooting(max_steps=1, warmup=None, restarts=0, objective="linked",
                              throw=False, segment=0.25)
    fit = fit_shooting(quantised(traj), start=start, solver=solver)
    assert bool(fit.result == RESULTS.max_steps_reached) and not fit.converged
    assert fit.message.startswith(RESULTS[RESULTS.max_steps_reached] + " after 1 steps")
    assert fit.details()["result"] == 1 and fit.to_json()["converged"] is False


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
