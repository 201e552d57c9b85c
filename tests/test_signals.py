"""Velocity estimators and their automatic choice."""


import numpy as np
import pytest
from scipy import signal

import sysid_jax as sj
from helpers import DATA, QSTEP, quantised, reference_rig, rel_err
from sysid_jax._judge import velocity_choice as VC
from sysid_jax._signals import velocity as S


def _jittered(n=2000, dt=2e-3, jitter=0.4, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(dt * (1 + jitter * rng.uniform(-1, 1, n)))


def _rts_reference(t, y, cutoff, p0=(1e6, 1e10, 1e14)):
    """Textbook Kalman filter + RTS pass for the constant-acceleration model (one channel)."""
    dt_m = np.median(np.diff(t))
    S_ = (2 * np.pi * cutoff * dt_m) ** 6 / dt_m**5  # R = 1, time in seconds
    n = len(t)
    m, P = np.array([y[0], 0.0, 0.0]), np.diag(p0)
    ms, Ps, mp, Pp, Fs = [], [], [], [], []
    for k in range(n):
        if k:
            d = t[k] - t[k - 1]
            F = np.array([[1, d, d * d / 2], [0, 1, d], [0, 0, 1]])
            Q = S_ * np.array([[d**5 / 20, d**4 / 8, d**3 / 6], [d**4 / 8, d**3 / 3, d**2 / 2],
                               [d**3 / 6, d**2 / 2, d]])
            m, P = F @ m, F @ P @ F.T + Q
            Fs.append(F)
        mp.append(m)
        Pp.append(P)
        K = P[:, 0] / (P[0, 0] + 1.0)
        m = m + K * (y[k] - m[0])
        P = P - np.outer(K, P[0])
        ms.append(m)
        Ps.append(P)
    out = [ms[-1]]
    for k in range(n - 2, -1, -1):
        G = Ps[k] @ Fs[k].T @ np.linalg.inv(Pp[k + 1])
        out.append(ms[k] + G @ (out[-1] - mp[k + 1]))
    return np.array(out[::-1])


def test_quantise_offset_is_a_grid_point():
    from sysid_jax._signals.quantise import encoder_step, smallest_change

    q = np.linspace(-7.0, 7.0, 5001)[:, None] * np.array([1.0, -0.3])
    off = np.array([0.3, -0.1]) * QSTEP
    out = sj.quantise(q, QSTEP, offset=off)
    np.testing.assert_array_equal(sj.quantise(off, QSTEP, offset=off), off)  # on the grid
    assert np.abs((out - off) / QSTEP - np.round((out - off) / QSTEP)).max() < 1e-9
    assert np.abs(out - q).max() <= QSTEP / 2 * (1 + 1e-12)
    np.testing.assert_array_equal(sj.quantise(q, counts_per_rev=2048), sj.quantise(q, QSTEP))
    assert encoder_step(out) == pytest.approx(QSTEP, rel=1e-9)
    assert encoder_step(q) == 0.0 and smallest_change(q) > 0.0  # continuous: no encoder grid
    assert smallest_change(np.zeros(5)) == 0.0
    with pytest.raises(ValueError, match="exactly one of `step`"):
        sj.quantise(q)
    with pytest.raises(ValueError, match="`counts_per_rev` must be positive"):
        sj.quantise(q, counts_per_rev=0)
    with pytest.raises(ValueError, match="`step` must be a positive"):
        sj.quantise(q, -QSTEP)


def test_kalman_equals_textbook_rts_on_jittered_times():
    t = _jittered(300)
    y = sj.quantise(np.sin(2 * np.pi * 1.3 * t) + 0.3 * t, QSTEP)
    ours = S.kalman_smooth(t, y, cutoff=25.0)
    ref = _rts_reference(t, y, 25.0)
    # Same Gauss-Markov model; the reference's finite (nearly diffuse) prior is the only difference.
    np.testing.assert_allclose(ours[:, 0], ref[:, 0], atol=1e-6)
    np.testing.assert_allclose(ours[:, 1], ref[:, 1], atol=1e-5 * np.abs(ref[:, 1]).max())


def test_kalman_cutoff_halves_amplitude_and_jerk_uses_quantisation_noise():
    t = np.arange(20000) * 1e-3
    fc = 20.0
    x = np.sin(2 * np.pi * fc * t)
    sm = S.kalman_smooth(t, x, cutoff=fc)[5000:15000, 0]
    gain = np.std(sm) / np.std(x[5000:15000])
    assert abs(gain - 0.5) < 1e-3  # Wiener smoother H = 1/(1 + (f/fc)^6): 1/2 at fc
    # jerk = R dt (2 pi fc)^6 with R = step^2/12 is the same smoother.
    step = 1e-3
    jerk = step**2 / 12 * 1e-3 * (2 * np.pi * fc) ** 6
    a = S.kalman_smooth(t[:500], x[:500], cutoff=fc)
    b = S.kalman_smooth(t[:500], x[:500], jerk=jerk, step=step)
    # Rounding only (the banded solve at a smoothing ratio ~1e7 keeps ~9 digits).
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * np.abs(a).max())


@pytest.mark.parametrize("method,opts,tol", [
    ("savgol", {}, 2e-3), ("butter", {"cutoff": 20.0}, 2e-2), ("kalman", {}, 1e-2),
    ("diff", {}, 2e-2),
])
def test_estimators_on_jittered_times(method, opts, tol):
    t = _jittered(3000)
    f = 1.5
    x = np.stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)], 1)
    true = 2 * np.pi * f * np.stack([np.cos(2 * np.pi * f * t), -np.sin(2 * np.pi * f * t)], 1)
    est = S.velocity(t, x, method, **opts)
    inner = slice(100, -100)  # edge transients of the zero-phase filters
    err = np.abs(est[inner] - true[inner]).max() / (2 * np.pi * f)
    # Tolerances: savgol is exact for cubics (truncation of a 1.5 Hz sine over 20 ms ~1e-3);
    # butter and kalman attenuate 1.5 Hz by (1.5/20)^4/2 and (1.5/30)^6/2, plus linear
    # interpolation (butter) and diff's O(dt^2) error on 40 % jitter.
    assert err < tol, err


def test_savgol_default_is_scipy_on_uniform_grid():
    t = np.arange(1000) * 1e-3
    x = sj.quantise(np.sin(5 * t), QSTEP)
    ref = signal.savgol_filter(x, 21, 3, deriv=1, delta=1e-3, mode="interp")
    np.testing.assert_array_equal(S.velocity(t, x), ref)


def test_validation_messages():
    t = np.arange(100) * 1e-3
    with pytest.raises(ValueError, match="`method` must be one of"):
        S.velocity(t, t, "spline")
    with pytest.raises(ValueError, match="Nyquist"):
        S.velocity(t, t, "butter", cutoff=600.0)
    with pytest.raises(ValueError, match="exactly one of `cutoff`"):
        S.kalman_smooth(t, t, cutoff=5.0, jerk=1.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        S.velocity(t[::-1], t)
    with pytest.raises(ValueError, match="`holdout`"):
        VC.choose_velocity(sj.Trajectory(t, np.zeros((100, 2)), t), holdout=0.9)
    with pytest.raises(ValueError, match="too few"):
        VC.choose_velocity(sj.Trajectory(t, np.zeros((100, 2)), t), horizon=1.0)


@pytest.mark.statistical
def test_estimators_on_shared_real_log_keep_time_base():
    """Acceptance 5: jittered real stamps (gaps up to 23x the median) need no resampling."""
    tr = sj.read_trajectory(DATA / "hardware_pure_joint1_oscillations.csv.gz",
                            columns={"q1": "theta_arm", "q2": "theta_pend", "v": "u_effort"},
                            pendulum_zero="down", use_velocities=False)
    t, q = np.asarray(tr.t), np.asarray(tr.q)
    logged = np.asarray(sj.read_trajectory(
        DATA / "hardware_pure_joint1_oscillations.csv.gz",
        columns={"q1": "theta_arm", "q2": "theta_pend", "v": "u_effort", "w1": "dtheta_arm",
                 "w2": "dtheta_pend"}, pendulum_zero="down").qd)
    cases = [("savgol", {}), ("butter", {"cutoff": 20.0}), ("kalman", {"cutoff": 20.0})]
    for method, opts in cases:
        w = S.velocity(t, q, method, **opts)
        assert w.shape == q.shape and np.all(np.isfinite(w))
        # Agreement with the drive's own velocity estimate on the swinging pendulum: the same
        # signal, so correlation near 1 (a time-base error of even 5 ms would cost more).
        c = np.corrcoef(w[:, 1], logged[:, 1])[0, 1]
        assert c > 0.97, (method, c)


@pytest.mark.statistical
def test_choose_velocity_scores():
    # (Its speed, which makes it fit_energy's default, is the benchmarks' to measure.)
    params, exact = reference_rig()
    data = quantised(exact)
    choice = VC.choose_velocity(data)
    scores = {(s["method"], str(s["options"])): s for s in choice.scores}
    assert len(scores) == len(VC.DEFAULT_CANDIDATES)
    # The score cannot beat the quantisation floor step/sqrt(12) (both joints quantised).
    assert min(s["score"] for s in choice.scores) > 0.99 * QSTEP / np.sqrt(12)
    chosen = scores[(choice.method, str(choice.options))]
    assert chosen["admissible"] and "preferred" in choice.reason
    # The badly smoothed settings are rejected outright: their fits' worst parameter errors are
    # 0.4-5 % against the chosen one's 0.06 %.
    for method, opts in [("savgol", {"window": 0.01}), ("butter", {"cutoff": 20.0}),
                         ("kalman", {"cutoff": 15.0})]:
        assert not scores[(method, str(opts))]["admissible"]
    # A preferred setting that predicts significantly worse is overruled by the best score.
    overruled = VC.choose_velocity(data, prefer=("savgol", {"window": 0.01}))
    best = min(choice.scores, key=lambda s: s["score"])
    assert (overruled.method, overruled.options) == (best["method"], best["options"])
    assert "standard errors worse" in overruled.reason


@pytest.mark.statistical
def test_choose_velocity_scores_as_the_fit_on_estimated_velocities():
    # The choice serves a fit on estimated velocities, which has a row at every sample and the
    # four-point rule; the automatic settings of given velocities (rows 10 ms apart, the
    # interval rule) must not leak into its scoring, also when the caller passes the defaults
    # explicitly, as fit_energy does.
    _, exact = reference_rig(3.0)
    data = quantised(exact)
    cands = VC.DEFAULT_CANDIDATES[:3]
    options = (None, {"stride": 1, "quadrature": "cubic"}, {"stride": "auto", "quadrature": None},
               {"stride": 10}, {"quadrature": "interval"})
    scores = [[s["score"] for s in VC.choose_velocity(data, cands, fit_options=o).scores]
              for o in options]
    assert scores[0] == scores[1] == scores[2]
    assert scores[3] != scores[0] and scores[4] != scores[0]


@pytest.mark.statistical  # ~15-22 s (in the default run again since it runs on two workers)
def test_acceptance_4_auto_within_10_percent_of_best_fixed():
    # Acceptance 4 on 2048 counts/rev at 1 kHz, over 10 random encoder offsets: the automatic
    # choice's mean worst parameter error is within 10 % of the best fixed setting's mean.
    # (Per single recording the best fixed setting is a matter of luck -- it changes from one
    # offset to the next between savgol 20 ms, kalman 45 Hz and savgol 30 ms -- so "the best
    # fixed setting" is the best on average; no data-driven choice can find the per-recording
    # best.) Measured: auto 0.086 %, best fixed (savgol 20 ms) 0.096 %, while picking the
    # minimum score outright gives 0.16 %.
    params, exact = reference_rig()
    true = params.to_vector()
    cands = list(VC.DEFAULT_CANDIDATES)
    errs, auto, minimum = [], [], []
    for seed in range(10):
        off = np.random.default_rng(seed).uniform(-0.5, 0.5, 2) * QSTEP
        data = sj.Trajectory(exact.t, sj.quantise(exact.q, QSTEP, offset=-off), exact.v)
        choice = VC.choose_velocity(data)
        e = [np.abs(rel_err(sj.fit_energy(data, velocity=m, velocity_options=o).theta,
                            true)).max() for m, o in cands]
        errs.append(e)
        auto.append(e[cands.index((choice.method, choice.options))])
        best = min(choice.scores, key=lambda s: s["score"])
        minimum.append(e[cands.index((best["method"], best["options"]))])
    best_fixed = np.min(np.mean(errs, axis=0))
    assert np.mean(auto) <= 1.1 * best_fixed, (np.mean(auto), best_fixed)
    assert np.mean(minimum) > np.mean(auto)  # why the rule keeps the preferred setting


def test_kalman_in_pieces_is_the_whole_record_smoother(monkeypatch):
    # Long records are smoothed in overlapping pieces; the middles must be the one-piece
    # estimate. Relative bounds 1e-8 (angle, velocity) and 1e-7 (acceleration): the banded
    # solve's own rounding on 2048-count angles, which grows with each derivative (measured
    # 2e-10, 3e-9, 6e-8), far below the encoder's noise.
    t = np.arange(30_000) / 1000.0
    x = sj.quantise(3.0 * np.sin(2 * np.pi * 0.7 * t), counts_per_rev=2048)
    monkeypatch.setattr(S, "KALMAN_CHUNK", 5_000)
    pieces = S.kalman_smooth(t, x, cutoff=45.0)
    monkeypatch.setattr(S, "KALMAN_CHUNK", 10**9)
    whole = S.kalman_smooth(t, x, cutoff=45.0)
    scale = np.abs(whole).max(axis=0)
    assert np.all(np.abs(pieces - whole).max(axis=0) <= np.array([1e-8, 1e-8, 1e-7]) * scale)
