"""The shooting fit's parameter covariance, from the same block structure as its solve.

The information of all unknowns is never formed: from the Schur complement that
`sysid_jax._estimate.lm.marginal_information` gives, the covariance of z is s^2 F^-1, in time and
memory linear in the number of segments, with a Newey-West sandwich over each segment's
residual series. Directions the data cannot determine get infinite standard deviations.
"""

from __future__ import annotations

import numpy as np

from .lstsq import weak_directions


def newey_west(c: np.ndarray, lags: int) -> np.ndarray:
    """Newey-West (Bartlett-kernel) sum of outer products of serially correlated series.

    Omega = sum_t c_t c_t^T + sum_{l=1}^{L} (1 - l / (L + 1)) (G_l + G_l^T), where
    G_l = sum_t c_t c_{t+l}^T sums the lag-l products within each series (never across two).
    The triangular weights keep Omega positive semi-definite. Divide by the number of samples
    for the long-run covariance of one sample.

    **Arguments:**

    - `c`: (series, time, ..., f): independent series of `time` samples, each sample a vector
      of `f` values (any axes between `time` and `f` are more channels of the same series).
    - `lags`: the bandwidth L [samples].

    **Returns:** (f, f) Omega.
    """
    c = np.asarray(c, dtype=float)
    c = c.reshape(c.shape[0], c.shape[1], -1, c.shape[-1])
    n = c.shape[1]
    omega = np.einsum("snkf,snkg->fg", c, c)
    for lag in range(1, min(lags, n - 1) + 1):
        wl = 1.0 - lag / (lags + 1)
        m = np.einsum("snkf,snkg->fg", c[:, :-lag], c[:, lag:])
        omega += wl * (m + m.T)
    return omega


def newey_west_series(series: list[np.ndarray], lags: int) -> np.ndarray:
    """`newey_west` over series of different lengths, each (time, ..., f)."""
    f = series[0].shape[-1]
    omega = np.zeros((f, f))
    for x in series:
        omega += newey_west(x[None], lags)
    return omega


def white(series: list[np.ndarray], lags: int = 20, alpha: float = 0.01) -> bool:
    """Whether every channel of every series, each (time, channels), passes the Ljung-Box
    test of whiteness over lags 1..`lags` at level `alpha` (Bonferroni over the channels and
    series); series shorter than 2 `lags` are not judged."""
    from scipy.stats import chi2

    judged = [x - x.mean(axis=0) for x in series if x.shape[0] > 2 * lags]
    if not judged:
        return True
    level = alpha / sum(x.shape[1] for x in judged)
    for x in judged:
        n = x.shape[0]
        var = np.sum(x**2, axis=0)
        if not np.all(var > 0):
            continue
        rho = np.stack([np.sum(x[k:] * x[:-k], axis=0) / var for k in range(1, lags + 1)])
        q = n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, lags + 1))[:, None], axis=0)
        if np.any(chi2.sf(q, lags) < level):
            return False
    return True


def pinv_scaled(F: np.ndarray, threshold: float):
    """Pseudo-inverse of a symmetric PSD matrix after scaling to unit diagonal.

    Returns (inverse, singular values of sqrt(F_scaled) descending, right vectors as rows,
    mask of the determined directions).
    """
    d = np.sqrt(np.clip(np.diag(F), 1e-300, None))
    Fs = F / np.outer(d, d)
    lam, V = np.linalg.eigh(Fs)
    lam, V = lam[::-1], V[:, ::-1]
    sv = np.sqrt(np.clip(lam, 0.0, None))
    ok = sv > sv[0] / threshold
    inv = (V[:, ok] / lam[ok]) @ V[:, ok].T
    return inv / np.outer(d, d), sv, V.T, ok


#: A relative (log) quantity whose whole effect on the angles, per residual, is below this
#: share of the residuals' RMS is barely determined (`marginal_covariance`): below the noise
#: itself. On the balance twin the pendulum's damping sits at 0.25-0.31 (0.31 where it came
#: out 1.7 times too large, at 4.6 % relative std), every other quantity at 5.7 or more.
BARELY = 1.0


def marginal_covariance(F, Yz, A, B, r, *, active, dtheta, free_names, all_names, n_ang,
                        n_exp, threshold=1e6, hac_lags=20, series=None, relative=None,
                        prior=None):
    """Covariance (physical units, rows `all_names`) of the estimated quantities.

    **Arguments:**

    - `F`, `Yz`: (P, P) marginal information and (S, 4, P) Hxx^-1 U^T, in z units.
    - `A`, `B`, `r`: (S, n, 2, P), (S, n, 2, 4) Jacobians of the weighted angle residuals `r`
      (S, n, 2) in z and in the segment's own state.
    - `active`: indices (into the P free unknowns) that were really estimated.
    - `dtheta`: (P,) d value / d z; `free_names`: (P,) their names; `all_names`: every row.
    - `n_ang`: number of angle residuals; `n_exp`: number of experiments (their initial states
      are the independent nuisances).
    - `series`: per experiment, the (segment, sample) index pairs of its angle residuals in
      time order, so that the Newey-West sums run across segment boundaries (default: each
      segment its own series).
    - `relative`: (P,) True where z is a log (relative) quantity, the six parameters; such a
      quantity whose linearised effect on the angles (RMS per residual, for a change of its
      own size) is below `BARELY` of the residuals' RMS is *barely determined*: its value
      then rests on faint features of the data that small systematic errors (a feedback
      controller that sees the encoder noise, an unmodelled effect) shift by its own size.
      Its variance is widened to one unit of z (a factor e), and the others' by the part of
      them that leans on it (their regression on it).
    - `prior`: (P,) prior information added to F (z units), or None.

    **Returns:** (covariance, Newey-West covariance, list of undetermined combinations, names
    of the barely determined quantities).
    """
    act = np.asarray(active, dtype=int)
    nf = act.size
    names = [free_names[i] for i in act]
    size = len(all_names)
    if nf == 0:
        return np.zeros((size, size)), np.zeros((size, size)), [], []
    effect = np.diag(F)[act].copy()
    if prior is not None:
        F = F + np.diag(prior)
    F = F[np.ix_(act, act)]
    if not (np.all(np.isfinite(F)) and np.all(np.isfinite(A)) and np.all(np.isfinite(r))):
        cov = np.zeros((size, size))
        rows = [list(all_names).index(nm) for nm in names]
        cov[rows, rows] = np.inf
        return cov, cov.copy(), ["all estimated quantities (the Jacobian is not finite at the "
                                 "result)"], []
    K = np.transpose(Yz[:, :, act], (0, 2, 1))  # (S, nf, 4): H_zx H_xx^-1, per segment
    At = A[..., act]

    Finv, sv, V, ok = pinv_scaled(F, threshold)
    weak = weak_directions(sv, V, names, threshold=threshold)
    dof = max(n_ang - nf - 4 * n_exp, 1)
    s2 = float(np.sum(r**2)) / dof
    cov_z = s2 * Finv

    # Per-residual influence on z: c = F^-1 (A^T r - K_s B^T r), then Bartlett-weighted lagged
    # sums along each segment's residual series (one per angle channel).
    g = At * r[..., None] - np.einsum("spx,snkx,snk->snkp", K, B, r)
    c = g @ Finv.T  # (S, n, 2, nf)
    if series is None:
        cov_hac_z = newey_west(c, hac_lags)
    else:
        cov_hac_z = newey_west_series([c[s, k] for s, k in series], hac_lags)

    # Second, absolute test: directions whose standard deviation exceeds one unit of z (a
    # factor e in the parameters, or one sample of delay) are not determined either, however
    # well conditioned the (column-scaled) information looks.
    lam_c, Vc = np.linalg.eigh(cov_z)
    loose = lam_c > 1.0
    for lam, v in zip(lam_c[loose], Vc[:, loose].T, strict=True):
        order = np.argsort(-np.abs(v))
        terms = [f"{v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) >= 0.1]
        weak.append(f"[{' '.join(terms)}] (standard deviation {np.sqrt(lam):.1e} in log units)")
    bad = np.zeros(nf, bool)
    if not ok.all():
        bad |= np.any(np.abs(V[~ok]) >= 0.1, axis=0)
    if loose.any():
        bad |= np.any(np.abs(Vc[:, loose].T) >= 0.1, axis=0)

    barely = []
    if relative is not None:
        ratio = np.sqrt(np.maximum(effect, 0.0) / max(n_ang * s2, 1e-300))
        for k in map(int, np.flatnonzero(np.asarray(relative)[act] & (ratio < BARELY) & ~bad)):
            barely.append(names[k])
            cov_z, cov_hac_z = (_widened(c, k) for c in (cov_z, cov_hac_z))

    rows = [list(all_names).index(nm) for nm in names]
    step = np.asarray(dtheta)[act]
    out = []
    for cz in (cov_z, cov_hac_z):
        cov = np.zeros((size, size))
        cov[np.ix_(rows, rows)] = cz * np.outer(step, step)
        for k in np.nonzero(bad)[0]:
            cov[rows[k], rows[k]] = np.inf
        out.append(cov)
    return out[0], out[1], weak, barely


def _widened(cov: np.ndarray, k: int, variance: float = 1.0) -> np.ndarray:
    """`cov` with quantity `k`'s variance raised to at least `variance`, the others moved with
    it along their regression on it (the extra uncertainty is k's, and the others' estimates
    lean on k's by that regression)."""
    v = cov[k, k]
    if not v < variance:
        return cov
    c = cov[:, k] / v if v > 0 else np.eye(cov.shape[0])[k]
    return cov + (variance - v) * np.outer(c, c)
