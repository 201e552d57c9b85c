"""Parameter uncertainty for both estimators, with the undetermined directions named.

Shooting fit: the Gauss-Newton information H = J^T J of all unknowns (parameters and segment
initial states) is assembled block by block from the per-segment Jacobians; the parameters'
covariance is the parameter block of s^2 H^-1, computed as the inverse of the Schur complement
F = H_pp - H_px H_xx^-1 H_xp (the marginal information once the nuisance states are profiled
out). A Newey-West (Bartlett-kernel) sandwich over each segment's residual series corrects for
serially correlated angle errors.

Energy fit (`energy_bootstrap`): the cumulative rows share every error made before them, so the
OLS formula s^2 (A^T A)^-1 is far too optimistic; and with quantised angles the velocity
filter biases the estimate by more than its scatter (savgol, 2048 counts/rev, 10 s at 1 kHz:
-3e-4 arm inertia, -5e-4 coupling, +4e-4 gravity moment against a seed-to-seed scatter of
1-3e-4), so no variance formula alone can cover the truth. A parametric bootstrap measures
both: the fitted model is re-measured through the quantiser with random sub-count offsets and
refitted; the replicates' mean offset is the bias (removed), their spread the uncertainty.
(Tried and rejected: a Newey-West sandwich over the per-interval increments of the cumulative
rows, which is valid in theory but its finite bandwidth leaves the local velocity errors'
cancellation incomplete and overstates the std some 50-fold; and windowed rows with a HAC
sandwich, which are honest about the scatter but not about the bias.)
"""

from __future__ import annotations

import functools

import jax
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

    # Second, absolute test: directions whose standard deviation exceeds one unit of z (a
    # factor e in the parameters, or one sample of delay) are not determined either, however
    # well conditioned the (column-scaled) information looks.
    lam_c, Vc = np.linalg.eigh(cov_z)
    loose = lam_c > 1.0
    for lam, v in zip(lam_c[loose], Vc[:, loose].T, strict=True):
        order = np.argsort(-np.abs(v))
        terms = [f"{v[i]:+.2f} {free_names[i]}" for i in order if abs(v[i]) >= 0.1]
        weak.append(f"[{' '.join(terms)}] (standard deviation {np.sqrt(lam):.1e} in log units)")
    bad = np.zeros(nf, bool)
    if not ok.all():
        bad |= np.any(np.abs(V[~ok]) >= 0.1, axis=0)
    if loose.any():
        bad |= np.any(np.abs(Vc[:, loose].T) >= 0.1, axis=0)

    out = []
    for cz in (cov_z, cov_hac_z):
        cov = np.zeros((len(names), len(names)))
        cz = cz * np.outer(dtheta, dtheta)
        cov[np.ix_(free, free)] = cz
        for k in np.nonzero(bad)[0]:
            cov[free[k], free[k]] = np.inf
        out.append(cov)
    return out[0], out[1], weak


def quantisation_step(q: np.ndarray) -> float:
    """The encoder step of angles `q` (time, 2): the smallest clearly non-zero change (0 if the
    angles look continuous, i.e. no step occurs at least a tenth of the time)."""
    dq = np.abs(np.diff(np.asarray(q, dtype=float), axis=0)).ravel()
    dq = dq[dq > 1e-12]
    if dq.size == 0:
        return 0.0
    step = float(np.min(dq))
    multiples = dq / step
    on_grid = np.abs(multiples - np.round(multiples)) < 1e-3
    return step if on_grid.mean() > 0.9 else 0.0


class EnergyBootstrap:
    """Result of `energy_bootstrap` (plain NumPy; seed convention).

    - `theta`: the bias-corrected estimate theta_hat - bias.
    - `theta_raw`: the energy fit's own estimate theta_hat.
    - `bias`: mean(theta*) - theta_hat over the replicates (the velocity filter's bias).
    - `covariance`: spread of the replicates plus the uncertainty of the bias estimate.
    - `replicates`: (n, 6) refitted parameters; `step`: quantisation step used [rad].
    """

    def __init__(self, theta, theta_raw, bias, covariance, replicates, step):
        self.theta, self.theta_raw, self.bias = theta, theta_raw, bias
        self.covariance, self.replicates, self.step = covariance, replicates, step

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))


@functools.partial(jax.jit, static_argnums=3)
def _simulate_many(theta, x0s, seg, zoh):
    from ._segments import simulate_segment

    return jax.vmap(lambda x0: simulate_segment(theta, x0, seg, margin=1, zoh=zoh))(x0s)


def energy_bootstrap(data, *, n: int = 20, step: float | None = None, noise_std: float = 0.0,
                     seed: int = 0, **fit_options) -> EnergyBootstrap:
    """Parametric bootstrap of the energy fit: bias-corrected estimate and honest spread.

    Cumulative rows share every error before them, so the OLS covariance is optimistic; worse,
    the velocity filter biases the estimate (with quantised angles the bias of the default
    Savitzky-Golay fit exceeds its scatter). Both show in a parametric bootstrap: the fitted
    model is simulated under the measured input from the measured initial state (one exact
    zero-order-hold simulation), measured again `n` times through a quantiser with a random
    sub-step offset (plus optional white noise), and refitted. The replicates' mean minus the
    estimate is the bias (removed from the returned estimate); their covariance (plus that of
    the bias estimate, /n) is the uncertainty.

    **Arguments:**

    - `data`: one unbatched `Trajectory` of angles without velocities (they are estimated as in
      `fit_energy`).
    - `n`: number of replicates; `seed`: of the offsets and noise.
    - `step`: quantisation step [rad]; default detected from the angles (`quantisation_step`).
    - `noise_std`: additional white angle noise [rad] per replicate.
    - `fit_options`: passed to `fit_energy` (`rows`, `velocity`, ...).

    **Returns:** an `EnergyBootstrap`.
    """
    import jax.numpy as jnp

    from ._energy import fit_energy
    from ._signals import velocity as estimate
    from ._trajectory import Trajectory

    if not isinstance(data, Trajectory) or data.batch_shape:
        raise ValueError("`data` must be one unbatched Trajectory.")
    if n < 2:
        raise ValueError(f"`n` must be at least 2 replicates, got {n}.")
    if data.qd is not None:
        # The replicates are angles only; fitting the data with its own velocities would
        # compare two different analyses.
        raise ValueError(
            "`data` has velocities, but energy_bootstrap models velocities estimated from the "
            "angles; pass `data.with_velocities(None)` to bootstrap that fit."
        )
    tr = data.to_seed()
    t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
    step = quantisation_step(q) if step is None else float(step)
    if fit_options.get("velocity", "auto") == "auto":
        # Chosen once, on the data, scored with the same fit settings as the fits it serves
        # (as fit_energy does); the replicates are refitted with that choice.
        from ._signals import choose_velocity

        settings = {k: o for k, o in fit_options.items() if k not in ("velocity",
                                                                        "velocity_options")}
        choice = choose_velocity(tr, fit_options=settings)
        fit_options = {**fit_options, "velocity": choice.method,
                       "velocity_options": choice.options}
    fit = fit_energy(tr, **fit_options)
    theta_hat = np.asarray(fit.theta, dtype=float)
    method = fit_options["velocity"] or "savgol"
    vopts = fit_options.get("velocity_options") or {}
    qd0 = estimate(t, q, method, **vopts)[0]
    seg = {"t": jnp.asarray(t), "vext": jnp.asarray(np.append(v[:1], v)),
           "dt": jnp.asarray(np.mean(np.diff(t)))}
    zoh = tr.hold == "zoh"
    theta_sim = jnp.asarray(np.append(theta_hat, 0.0))

    def simulate(x0s):
        return np.asarray(_simulate_many(theta_sim, jnp.asarray(np.asarray(x0s)), seg, zoh))

    base = simulate(np.concatenate([q[0], qd0])[None])[0]
    rng = np.random.default_rng(seed)

    def measure(qm):
        qb = qm + noise_std * rng.standard_normal(qm.shape)
        if step > 0:
            off = rng.uniform(-0.5, 0.5, 2) * step
            qb = np.round((qb + off) / step) * step - off
        return qb

    # Each replicate starts from its own initial state: ours plus a fresh draw of the initial
    # velocity's estimation error (the estimator's error at the first sample of a re-measured
    # base trajectory, whose true velocity is known). Over 10 s the swinging pendulum forgets
    # its start, so one simulated trajectory is a single draw from the trajectories the data
    # could have come from, and its quantisation bias is not the data's; replicates that share
    # one trajectory under-spread (coverage 80 % for pendulum_inertia and coupling in the
    # 20-seed test), replicates on their own trajectories spread like the data.
    # (The angle starts likewise, from its own quantisation error.)
    head = min(len(t), 500)
    starts = []
    for _ in range(n):
        qb = measure(base[:head, :2])
        err = estimate(t[:head], qb, method, **vopts)[0] - base[0, 2:]
        starts.append(np.concatenate([q[0] + qb[0] - base[0, :2], qd0 + err]))
    trajectories = simulate(starts)
    reps = []
    for xs in trajectories:
        rep = Trajectory(t, measure(xs[:, :2]), v, hold=tr.hold)
        reps.append(np.asarray(fit_energy(rep, **fit_options).theta))
    reps = np.array(reps)
    bias = reps.mean(axis=0) - theta_hat
    cov = np.cov(reps.T) * (1.0 + 1.0 / n)
    return EnergyBootstrap(theta_hat - bias, theta_hat, bias, cov, reps, step)
