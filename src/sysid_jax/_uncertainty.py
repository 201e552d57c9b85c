"""Parameter uncertainty for both estimators, with the undetermined directions named.

Shooting fit: the Gauss-Newton information H = J^T J of all unknowns (parameters and segment
initial states) is assembled block by block from the per-segment Jacobians; the parameters'
covariance is the parameter block of s^2 H^-1, computed as the inverse of the Schur complement
F = H_pp - H_px H_xx^-1 H_xp (the marginal information once the nuisance states are profiled
out). A Newey-West (Bartlett-kernel) sandwich over each segment's residual series corrects for
serially correlated angle errors.

Energy fit (`energy_covariance`): the cumulative rows share every error made before them, so the
OLS formula s^2 (A^T A)^-1 is far too optimistic. Here the estimate is kept as it is and its
covariance comes from a moving-block bootstrap of its per-interval increments, the
uncorrelated building blocks of every row: see `energy_covariance`.
"""

from __future__ import annotations

import numpy as np

from ._lstsq import weak_directions


def _pinv_scaled(F: np.ndarray, threshold: float):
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


def marginal_covariance(jt, jx, r_ang, w, link, cscale, free, dtheta, xscale, n_ang, n_exp,
                        names, threshold=1e6, hac_lags=20):
    """Covariance (7 x 7, physical units) of the shooting fit's estimated quantities.

    **Arguments:**

    - `jt`, `jx`: (S, n, 4, 7) and (S, n, 4, 4) derivatives of the segment states with respect
      to the model quantities and to the segment initial states.
    - `r_ang`, `w`: (S, n, 2) weighted angle residuals and (S, n) their weights.
    - `link`, `cscale`: (S-1,) continuity links and the (4,) defect scales.
    - `free`, `dtheta`: indices of the estimated quantities and d theta / d z for each.
    - `xscale`: (4,) scale of the segment-state unknowns; `n_ang`: number of angle residuals;
      `n_exp`: number of experiments (their initial states are the independent nuisances).

    **Returns:** (covariance, Newey-West covariance, list of undetermined combinations).
    """
    S, n = w.shape
    nf = len(free)
    Jt = jt[:, :, :2, :][..., free] * dtheta * w[..., None, None]  # (S, n, 2, nf)
    Jx = jx[:, :, :2, :] * xscale * w[..., None, None]  # (S, n, 2, 4)
    # Continuity rows of link j: d defect / d (z, x_j, x_{j+1}).
    Ct = jt[:-1, -1][..., free] * dtheta * cscale[:, None] * link[:, None, None]  # (S-1, 4, nf)
    Cx = jx[:-1, -1] * xscale * cscale[:, None] * link[:, None, None]  # (S-1, 4, 4)
    Cn = -np.eye(4) * (xscale * cscale) * link[:, None, None]  # (S-1, 4, 4)

    Hpp = np.einsum("snkf,snkg->fg", Jt, Jt) + np.einsum("jkf,jkg->fg", Ct, Ct)
    Hpx = np.zeros((nf, S, 4))
    Hpx += np.einsum("snkf,snkx->fsx", Jt, Jx)
    Hpx[:, :-1] += np.einsum("jkf,jkx->fjx", Ct, Cx)
    Hpx[:, 1:] += np.einsum("jkf,jkx->fjx", Ct, Cn)
    Hxx = np.zeros((S, 4, S, 4))
    blocks = np.einsum("snkx,snky->sxy", Jx, Jx)
    blocks[:-1] += np.einsum("jkx,jky->jxy", Cx, Cx)
    blocks[1:] += np.einsum("jkx,jky->jxy", Cn, Cn)
    for s in range(S):
        Hxx[s, :, s, :] = blocks[s]
    off = np.einsum("jkx,jky->jxy", Cx, Cn)
    for j in range(S - 1):
        Hxx[j, :, j + 1, :] = off[j]
        Hxx[j + 1, :, j, :] = off[j].T
    Hpx = Hpx.reshape(nf, 4 * S)
    Hxx = Hxx.reshape(4 * S, 4 * S)
    K = np.linalg.solve(Hxx, Hpx.T).T  # H_px H_xx^-1, (nf, 4S)
    F = Hpp - K @ Hpx.T
    F = 0.5 * (F + F.T)

    free_names = [names[i] for i in free]
    Finv, sv, V, ok = _pinv_scaled(F, threshold)
    weak = weak_directions(sv, V, free_names, threshold=threshold)
    dof = max(n_ang - nf - 4 * n_exp, 1)
    s2 = float(np.sum(r_ang**2)) / dof
    cov_z = s2 * Finv

    # Per-residual influence on z: c = F^-1 (J_p^T r - K_s J_x^T r), then Bartlett-weighted
    # lagged sums along each segment's residual series (one per angle channel).
    Ks = K.reshape(nf, S, 4)
    g = np.einsum("snkf,snk->snkf", Jt, r_ang) - np.einsum(
        "fsx,snkx,snk->snkf", Ks, Jx, r_ang
    )
    c = g @ Finv.T  # (S, n, 2, nf)
    omega = np.einsum("snkf,snkg->fg", c, c)
    for lag in range(1, min(hac_lags, n - 1) + 1):
        wl = 1.0 - lag / (hac_lags + 1)
        m = np.einsum("snkf,snkg->fg", c[:, :-lag], c[:, lag:])
        omega += wl * (m + m.T)
    cov_hac_z = omega

    out = []
    for cz in (cov_z, cov_hac_z):
        cov = np.zeros((len(names), len(names)))
        cz = cz * np.outer(dtheta, dtheta)
        cov[np.ix_(free, free)] = cz
        if not ok.all():
            bad = np.any(np.abs(V[~ok]) >= 0.1, axis=0)
            for k in np.nonzero(bad)[0]:
                cov[free[k], free[k]] = np.inf
        out.append(cov)
    return out[0], out[1], weak
