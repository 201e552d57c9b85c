"""The QUBE twin (`sysid_jax.datasets.qube_twin`) has the traits of the user's real recordings."""

import math
from functools import cache

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._simulate import twin

STEP = 2 * math.pi / 2048  # one encoder count [rad]


@cache
def runs(n: int = 8, seed: int = 0) -> tuple:
    return tuple(sj.datasets.qube_twin(n, seed=seed))


@pytest.mark.statistical
def test_format():
    for tr in runs():
        t = np.asarray(tr.t)
        assert t.shape == (501,) and t[0] == 0.0
        np.testing.assert_allclose(np.diff(t), 1 / 125, rtol=1e-12)
        assert tr.qd is None and tr.hold == "zoh" and tr.convention == sj.LAB
        assert set(np.unique(np.asarray(tr.v))) == {-7.0, 7.0}


@pytest.mark.statistical
def test_angles_on_the_encoder_grid():
    # Quantised to 2048 counts/rev with one sub-count offset per encoder: the fractional count
    # is the same at every sample (to float64 rounding of ~30 rad / 3 mrad), and the offset is
    # not zero (a real encoder's zero is arbitrary).
    fracs = []
    for tr in runs():
        counts = np.asarray(tr.q) / STEP
        frac = np.mod(counts - counts[0], 1.0)
        frac = np.minimum(frac, 1.0 - frac)
        assert frac.max() < 1e-6
        fracs.append(np.mod(counts[0], 1.0))
    assert np.ptp(np.asarray(fracs)) > 0  # offsets differ between records/encoders


@pytest.mark.statistical
def test_switching_statistics():
    intervals, switches = [], []
    for tr in runs():
        k = np.flatnonzero(np.diff(np.asarray(tr.v)) != 0) + 1
        switches.append(len(k))
        intervals.extend(np.diff(k))
    # Report: median 3 samples (24 ms), 95 % within ~15 samples, 80-90 switches per 4 s run.
    assert 2 <= np.median(intervals) <= 5
    assert 8 <= np.quantile(intervals, 0.95) <= 25
    assert 60 <= np.median(switches) <= 120


@pytest.mark.statistical
def test_motion_statistics():
    stats = twin.twin_stats(list(runs()))
    # Report: median pendulum span ~3.6 rad, speeds ~25 rad/s; the arm within ~+-2 rad.
    assert 2.5 < stats["pendulum_span_median_rad"] < 5.0
    assert 15 < stats["pendulum_max_speed_median_rad_s"] < 35
    assert stats["arm_abs_max_rad"] < 4.0
    assert stats["fraction_start_in_motion"] >= 0.75


@pytest.mark.statistical
def test_start_at_rest_detected():
    # twin_stats judges "starts at rest" from the angles alone; it must agree with the plan:
    # a record's first run is at rest exactly when the record starts from power-on.
    n = 40
    plans = [twin._record_plan(np.random.default_rng([0, r]), 4.0, 125.0)
             for r in range(n // twin.RUNS_PER_RECORD)]
    at_rest = sum(starts[0] == 0 for starts, _ in plans)
    assert 1 <= at_rest  # the premise: seed 0 has power-on records among its first 10
    stats = twin.twin_stats(list(runs(n)))
    assert stats["fraction_start_in_motion"] == pytest.approx(1 - at_rest / n)


@pytest.mark.statistical
def test_deterministic_and_prefix_stable():
    # Bitwise: 4 runs (one record, batch padded to 8) are the first 4 of 40 (ten, padded to 16).
    a = runs(40)
    b = sj.datasets.qube_twin(4, seed=0)
    for x, y in zip(a[:4], b):
        np.testing.assert_array_equal(np.asarray(x.q), np.asarray(y.q))
        np.testing.assert_array_equal(np.asarray(x.v), np.asarray(y.v))
    c = sj.datasets.qube_twin(1, seed=1)
    assert not np.array_equal(np.asarray(c[0].v), np.asarray(a[0].v))


@pytest.mark.statistical
def test_integration_matches_simulate():
    # The closed loop is integrated by fixed-step RK4 (32 steps per sample); the library's
    # adaptive simulator (Dopri8, rtol 1e-10, exact jumps) on the same input and start must
    # agree far below one count (3.07 mrad) over 1 s of swinging; measured ~1e-6 rad.
    delay, friction = 0.004, 0.02
    plans, _, xs, vs = twin._records(1, seed=0, seconds=4.0, rate=125.0, delay=delay,
                                     friction=friction, voltage=7.0)
    s = plans[0][0][1] + 5
    while vs[0, s - 1] != vs[0, s]:  # start where no switch is pending inside the delay
        s += 1
    n = 126
    tr = sj.simulate(twin.true_model(delay, friction), np.arange(n) / 125.0, vs[0, s:s + n],
                     q0=xs[0, s, :2], qd0=xs[0, s, 2:])
    assert np.abs(xs[0, s:s + n, 3]).max() > 10  # the premise: the pendulum swings hard
    np.testing.assert_allclose(np.asarray(tr.q), xs[0, s:s + n, :2], rtol=0, atol=1e-5)


def test_twin_arguments():
    with pytest.raises(ValueError, match="`n_runs`"):
        sj.datasets.qube_twin(0)
    with pytest.raises(ValueError, match="`delay`"):
        sj.datasets.qube_twin(1, delay=-0.001)
