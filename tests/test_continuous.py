"""Continuous inputs (what Simulink logs) fitted as accurately as held ones (issue "Simulink-style
data"): the interval rule's power integral with the ENO cubic voltage and saturation corners,
the continuous plant, and the hold read from the data."""

from __future__ import annotations

from functools import cache

import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import Polynomial

import sysid_jax as sj
from sysid_jax._estimate.quadrature import interval_integrals

TRUTH = np.asarray(sj.qube_servo2().to_vector())
T = np.arange(10001) / 1000.0
STEP = 2 * np.pi / 2048


def smooth(t):
    """The lab's swing without its saturation (peak 4.5 V)."""
    return 3.0 * jnp.sin(2 * jnp.pi * 1.6 * t) + 1.5 * jnp.sin(2 * jnp.pi * 0.23 * t + 1.0)


def saturated(t):
    """The lab's swing through a +-4 V saturation block."""
    raw = 6.0 * jnp.sin(2 * jnp.pi * 1.6 * t) + 3.0 * jnp.sin(2 * jnp.pi * 0.23 * t + 1.0)
    return jnp.clip(raw, -4.0, 4.0)


@cache
def plant(which: str):
    return sj.simulate_input(sj.qube_servo2(), T, {"smooth": smooth, "saturated": saturated}[which])


def worst(fit) -> float:
    return float(np.max(np.abs(np.asarray(fit.theta) - TRUTH) / TRUTH))


# -------------------------------------------------------------------------- the numerics


def _power(t, v, w_poly):
    """The interval rule's power integrals for velocity `w_poly` (a quadratic: the rule's
    velocity is then exact) and the voltage samples `v`."""
    q1 = w_poly.integ()
    q = np.column_stack([q1(t), np.zeros_like(t)])
    qd = np.column_stack([w_poly(t), np.zeros_like(t)])
    out = interval_integrals(jnp.asarray(t), jnp.asarray(q), jnp.asarray(qd), jnp.asarray(v),
                             "continuous", "interval")
    return np.asarray(out[0])


@pytest.mark.statistical  # long simulations
def test_the_power_of_a_cubic_voltage_is_exact_on_any_grid():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 200))
    v_poly = Polynomial([0.3, -2.0, 40.0, -900.0])
    w_poly = Polynomial([1.0, 5.0, -30.0])
    got = _power(t, v_poly(t), w_poly)
    prod = (v_poly * w_poly).integ()
    want = prod(t[1:]) - prod(t[:-1])
    # A degree-5 product integrated by three-point Gauss: exact up to rounding of the
    # Lagrange weights on an irregular grid (relative 1e-10 of each interval's integral).
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-14)


@pytest.mark.statistical  # long simulations
def test_a_saturated_cubic_is_integrated_through_its_corners():
    # A cubic clipped at +-L (plateaus many samples long): each interval that runs into or out
    # of the plateau is split at the corner the unsaturated side's cubic finds.
    t = np.arange(400) * 1e-3
    v_poly = Polynomial([0.0, 80.0, 0.0, -2500.0])  # into and out of +L, then into -L
    w_poly = Polynomial([2.0, -3.0, 4.0])
    L = 2.0
    v = np.clip(v_poly(t), -L, L)
    got = _power(t, v, w_poly)
    fine = np.linspace(0, 1, 20001)
    want = np.array([np.trapezoid(np.clip(v_poly(a + (b - a) * fine), -L, L)
                                  * w_poly(a + (b - a) * fine), dx=(b - a) / 20000)
                     for a, b in zip(t[:-1], t[1:], strict=True)])
    corners = np.abs(np.diff(np.abs(v) >= L - 1e-12)) > 0  # the intervals with a corner
    assert corners.sum() == 3
    # The fine trapezoid is exact to ~1e-9 of an interval's integral; the corners' pieces
    # come from a cubic extrapolated one sample (4th order), within 1e-8 of it.
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(got, want, atol=1e-8 * scale)
    # Interpolated across the corner instead, the error is 100x larger (the old rule):
    linear = 0.5 * (v[:-1] + v[1:]) * np.diff(w_poly.integ()(t))
    assert np.max(np.abs(linear - want)[corners]) > 100 * np.max(np.abs(got - want)[corners])


# -------------------------------------------------------------------- acceptance 1-3


@pytest.mark.statistical
def test_exact_velocities_and_a_smooth_continuous_input_fit_within_1e_7():
    # Issue acceptance 1 (1.5e-5 with the voltage linear between samples). The plant is
    # solved at 1e-11; the rule's error is O(dt^4): measured 3e-8.
    assert worst(sj.fit_energy(plant("smooth"))) <= 1e-7


@pytest.mark.statistical
def test_through_a_saturation_block_within_1e_6():
    # Acceptance 2: kinks in v. Measured 4e-8 (7e-6 when the corners are interpolated).
    assert worst(sj.fit_energy(plant("saturated"))) <= 1e-6


@pytest.mark.statistical
def test_angles_only_a_continuous_input_is_as_good_as_a_held_one():
    # Acceptance 3: 2048 counts/rev, velocities estimated. Measured over three seeds: 0.07-0.09 %
    # continuous, 0.07-0.09 % for the same input held; 2 % when a continuous file is read as held.
    tr = plant("saturated")
    held = sj.simulate(sj.qube_servo2(), T, np.asarray(tr.v), hold="zoh")
    for seed in range(3):
        rng = np.random.default_rng(seed)
        q = sj.quantise(tr.q, STEP, offset=rng.uniform(0, STEP, 2))
        qh = sj.quantise(held.q, STEP, offset=rng.uniform(0, STEP, 2))
        cont = worst(sj.fit_energy(sj.Trajectory(T, q, tr.v, hold="continuous")))
        ref = worst(sj.fit_energy(sj.Trajectory(T, qh, held.v, hold="zoh")))
        assert cont <= 2e-3 and cont <= 1.5 * ref + 2e-4, (seed, cont, ref)


# ----------------------------------------------------------- acceptance 4: the hold


@pytest.mark.statistical
def test_the_hold_is_read_from_the_data_and_a_held_file_is_never_taken_for_continuous():
    tr = plant("saturated")
    held = sj.simulate(sj.qube_servo2(), T, np.asarray(tr.v), hold="zoh")
    found = {"continuous": [], "zoh": []}
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        for truth, src in (("continuous", tr), ("zoh", held)):
            q = sj.quantise(src.q, STEP, offset=rng.uniform(0, STEP, 2))
            report = sj.detect_hold(sj.Trajectory(T, q, src.v))  # hold unknown: read as zoh
            found[truth].append(report)
    assert sum(r.hold == "continuous" for r in found["continuous"]) >= 9
    assert all(r.hold == "zoh" for r in found["zoh"])
    # The evidence is far from the threshold both ways (measured 0.95-0.98 and -0.02-0.02).
    assert min(r.beta for r in found["continuous"]) > 0.8
    assert max(abs(r.beta) for r in found["zoh"]) < 0.2
