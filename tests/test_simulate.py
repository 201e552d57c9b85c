"""The simulator against the energy it must conserve, and against the regressor."""

import numpy as np
import pytest

import sysid_jax as sj
from helpers import reference_rig, unchecked
from sysid_jax._estimate.energy import energy_rows


@pytest.mark.statistical
def test_energy_conserved_without_input_and_damping():
    # Acceptance: relative drift <= 1e-9 over 10 s. Dopri8 at rtol = atol = 1e-12 with 1 ms
    # steps has a local error far below that; the bound leaves room for round-off accumulation
    # over 10,000 steps (~1e4 * eps * |H| ~ 2e-12 |H|).
    p = sj.qube_servo2()
    conservative = sj.FurutaParams.from_vector(np.asarray(p.to_vector()) * [1, 1, 1, 1, 0, 0])
    t = np.arange(10001) * 1e-3
    traj = sj.simulate(conservative, t, np.zeros_like(t), q0=(0.0, 2.5), qd0=(3.0, -1.0),
                       rtol=1e-12, atol=1e-12)
    H = np.asarray(sj.energy(conservative, traj.q, traj.qd))
    assert np.max(np.abs(H - H[0])) / abs(H[0]) <= 1e-9
    # ...and the motion is not trivial: the pendulum swings through large angles.
    assert np.ptp(np.asarray(traj.q)[:, 1]) > 1.0


@pytest.mark.statistical
def test_energy_balance_with_input_and_damping():
    # The simulator and the regressor agree: with exact velocities the energy-balance rows
    # evaluated at the true parameters vanish to quadrature accuracy (O(dt^4) per interval).
    params, traj = reference_rig()
    A, d, w = energy_rows(traj)
    resid = np.asarray(A @ params.to_vector() - d)
    assert np.max(np.abs(resid)) < 1e-7 * np.max(np.abs(np.asarray(d)))


def test_zoh_jumps_are_respected():
    # A single step in v: the ZOH simulation must equal two continuous-time solves glued at
    # the step, i.e. the solver must not smear the jump across the interval.
    p = sj.qube_servo2()
    t = np.arange(201) * 1e-3
    v = np.where(t >= 0.1, 2.0, 0.0)
    a = sj.simulate(p, t, v, rtol=1e-12, atol=1e-12)
    first = sj.simulate(p, t[:101], np.zeros(101), hold="continuous", rtol=1e-12, atol=1e-12)
    second = sj.simulate(p, t[100:], np.full(101, 2.0), q0=first.q[-1], qd0=first.qd[-1],
                         hold="continuous", rtol=1e-12, atol=1e-12)
    assert np.allclose(np.asarray(a.q[100:]), np.asarray(second.q), atol=1e-10)


def test_simulate_argument_errors():
    p = sj.qube_servo2()
    with unchecked(), pytest.raises(ValueError, match="`t` and `v` must be 1-D of equal length"):
        sj.simulate(p, np.arange(10.0), np.zeros(9))
