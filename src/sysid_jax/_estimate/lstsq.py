"""Closed-form weighted least squares, solved stably, with identifiability diagnostics.

`solve_lstsq` (the reference) scales columns to unit norm and factorises by CholeskyQR2; a
rank-deficient problem gets the minimum-norm solution and its singular values, never an explicit
inverse of A^T A. `solve_normal` (the energy fit's fast path) solves the Gram matrix with one
refinement, as accurate as the QR up to condition `fast_condition`, and reports `ok = False` above.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve, solve_triangular
from jaxtyping import Array, ArrayLike, Float

from .._model.model import PARAM_NAMES


class LstsqSolution(eqx.Module):
    """Solution of a weighted least-squares problem d ~ A theta (batched on leading axes)."""

    theta: Float[Array, "*batch p"]
    covariance: Float[Array, "*batch p p"]
    residual_rms: Float[Array, "*batch"]
    condition_number: Float[Array, "*batch"]
    singular_values: Float[Array, "*batch p"]
    right_vectors: Float[Array, "*batch p p"]  # rows: directions in column-scaled coordinates
    n_rows: Float[Array, "*batch"]


def _upper_cholesky(G):
    return jnp.linalg.cholesky(G).T


def thin_qr(M: Float[Array, "rows k"]) -> tuple[Array, Array, Array]:
    """Thin QR factorisation M = Q R, Q (rows, k) with orthonormal columns, R (k, k) upper.

    Returns (Q, R, ok); ok is False when M is numerically rank deficient and the Cholesky
    refinement broke down (then R is the shifted first pass and must not be trusted).

    Cholesky QR applied twice (CholeskyQR2): each pass factors the small Gram matrix and
    multiplies by the inverse of its triangular factor (k x k).
    """
    n, k = M.shape
    eye = jnp.eye(k, dtype=M.dtype)
    # Cholesky QR twice (CholeskyQR2): orthogonal to working precision whenever the first
    # Cholesky factorisation succeeds, i.e. for condition numbers below ~1/sqrt(eps) (~7e7),
    # far beyond what the column-scaled regressor of a usable experiment has (tens to
    # thousands). Beyond that the factorisation breaks down, `ok` turns False and the caller
    # falls back to an eigen-decomposition that reports the rank deficiency.
    R1 = _upper_cholesky(M.T @ M)
    Q1 = M @ solve_triangular(R1, eye, lower=False)
    R2 = _upper_cholesky(Q1.T @ Q1)
    Q = Q1 @ solve_triangular(R2, eye, lower=False)
    R = R2 @ R1
    ok = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(Q))
    safe_r = jnp.where(jnp.isfinite(R), R, 0.0)
    return jnp.where(ok, Q, 0.0), jnp.where(ok, safe_r, 0.0), ok


def _column_scale(norms, n_rows: int):
    """(negligible, safe) for columns of these norms over `n_rows` rows.

    A column that is zero up to round-off (sin(pi) ~ 1e-16 when the pendulum never moves) must
    stay zero, not be blown up to unit norm: it carries no information.
    """
    negligible = norms <= jnp.finfo(norms.dtype).eps * n_rows * jnp.max(norms, -1, keepdims=True)
    return negligible, jnp.where(negligible, 1.0, norms)


def _covariance(s2, Vt, sinv2, safe):
    """s^2 (As^T As)^+ = s^2 V S^-2 V^T, unscaled to theta coordinates (batched)."""
    cov_x = jnp.einsum("...ki,...k,...kj->...ij", Vt, sinv2, Vt)
    return jnp.asarray(s2)[..., None, None] * cov_x / (safe[..., :, None] * safe[..., None, :])


def solve_lstsq(
    A: Float[ArrayLike, "rows p"],
    d: Float[ArrayLike, " rows"],
    w: Float[ArrayLike, " rows"],
) -> LstsqSolution:
    """Minimise sum_i w_i^2 (d_i - A_i theta)^2 (rows with w = 0 are ignored)."""
    Aw = A * w[:, None]
    dw = d * w
    negligible, safe = _column_scale(jnp.linalg.norm(Aw, axis=0), A.shape[0])
    As = jnp.where(negligible[None, :], 0.0, Aw / safe[None, :])
    Q, R, ok = thin_qr(As)
    U, S, Vt = jnp.linalg.svd(R)
    # Rank-deficient data (the QR refinement broke down): singular values and directions from
    # the eigen-decomposition of the small Gram matrix, accurate enough to expose the
    # deficiency (values below sqrt(eps) come out as ~0), and the minimum-norm solution.
    evals, evecs = jnp.linalg.eigh(As.T @ As)
    S = jnp.where(ok, S, jnp.sqrt(jnp.clip(evals[::-1], 0.0, None)))
    Vt = jnp.where(ok, Vt, evecs[:, ::-1].T)
    eps = jnp.finfo(S.dtype).eps
    tol = S[0] * jnp.where(ok, eps * As.shape[0], jnp.sqrt(eps))
    Sinv = jnp.where(S > tol, 1.0 / jnp.where(S > tol, S, 1.0), 0.0)
    x_qr = Vt.T @ (Sinv * (U.T @ (Q.T @ dw)))
    x_eig = Vt.T @ (Sinv**2 * (Vt @ (As.T @ dw)))
    x = jnp.where(ok, x_qr, x_eig)
    theta = x / safe
    resid2 = jnp.sum((dw - Aw @ theta) ** 2)
    n_rows = jnp.sum(w > 0, dtype=A.dtype)  # a float count: no int-float promotion below
    dof = jnp.maximum(n_rows - A.shape[1], 1)
    s2 = resid2 / dof
    cov = _covariance(s2, Vt, Sinv**2, safe)
    cond = jnp.where(S[-1] > tol, S[0] / jnp.where(S[-1] > 0, S[-1], 1.0), jnp.inf)
    return LstsqSolution(
        theta=theta,
        covariance=cov,
        residual_rms=jnp.sqrt(resid2 / jnp.maximum(n_rows, 1)),
        condition_number=cond,
        singular_values=S,
        right_vectors=Vt,
        n_rows=n_rows.astype(A.dtype),
    )


def solve_normal(
    M: Float[ArrayLike, "*batch k rows"],
    w: Float[ArrayLike, "*batch rows"],
    *,
    joint: bool = False,
    center: bool = False,
    fast_condition: float = 1e4,
) -> tuple[LstsqSolution, Array]:
    """The problem of `solve_lstsq` from the Gram matrix of its column-major regressor.

    `M` stacks the regressor's p = k - 1 columns as rows and the right-hand side as its last
    row. Minimises sum_i w_i (y_i - theta . X[:, i])^2 (w is 0 or 1: row in or out) for each
    batch element, or one problem over all of them when `joint`. With `center`, each batch
    element's rows are centred on their (weighted) mean first, i.e. each gets a free
    intercept, which is done on the small Gram matrix (after a shift by the first row, see
    the code) rather than by another pass over the data.

    Each pass over the rows is a single reduction (the Gram matrix; then the residual and its
    projection for the refinement), so a batch of long experiments costs two streaming passes
    instead of a QR's several. Returns the solution and `ok`: False where the condition number
    exceeds `fast_condition`, a column vanishes or the factorisation failed; re-solve those
    with `solve_lstsq` (docs/design/estimation.md gives the error bound).
    """
    p = M.shape[-2] - 1
    if center:
        # Centring on the Gram matrix (G - s mu^T) cancels (|mean| / spread)^2 digits; shifting
        # by the first row first (a constant, which the centring removes anyway) keeps the
        # values of the order of their spread.
        M = M - M[..., :, :1]
    Mw = M * w[..., None, :]
    # The products as one multiply-and-reduce, not a batched matrix product: XLA's CPU backend
    # runs batched 7 x 7 products of long rows as tiny matrix multiplications, slowly (the sums
    # below are faster, and as accurate).
    G = jnp.sum(Mw[..., :, None, :] * M[..., None, :, :], -1)
    n_rows = jnp.sum(w, axis=-1)
    if center:
        s = jnp.sum(Mw, axis=-1)
        mu = s / jnp.maximum(n_rows, 1.0)[..., None]
        G = G - s[..., :, None] * mu[..., None, :]
    else:
        mu = jnp.zeros(M.shape[:-1], M.dtype)
    axes = tuple(range(M.ndim - 2))
    Gj = G.sum(axes) if joint else G
    n_tot = n_rows.sum(axes) if joint else n_rows
    norms = jnp.sqrt(jnp.clip(jnp.diagonal(Gj[..., :p, :p], axis1=-2, axis2=-1), 0.0, None))
    negligible, safe = _column_scale(norms, M.shape[-1])
    Gs = Gj[..., :p, :p] / (safe[..., :, None] * safe[..., None, :])
    L = jnp.linalg.cholesky(Gs)
    solve = jnp.vectorize(lambda L, r: cho_solve((L, True), r), signature="(p,p),(p)->(p)")
    x = solve(L, Gj[..., :p, p] / safe)

    # The true residual, from the data: r = y - theta . X (centred), and X^T r, in one pass.
    theta0 = x / safe
    coef = jnp.concatenate([-theta0, jnp.ones(theta0.shape[:-1] + (1,), M.dtype)], axis=-1)
    if joint:
        coef = jnp.broadcast_to(coef, M.shape[:-1])
    offset = jnp.sum(coef * mu, axis=-1)
    r = (sum(coef[..., i, None] * M[..., i, :] for i in range(p + 1)) - offset[..., None]) * w
    Mr = jnp.sum(M * r[..., None, :], -1) - mu * jnp.sum(r, -1, keepdims=True)
    if joint:
        Mr = Mr.sum(axes)
    # One refinement step with the true residual. `resid2` (y.r at the unrefined solution)
    # differs from the refined one's in the second order of a step of size eps * cond^2.
    x = x + solve(L, Mr[..., :p] / safe)
    resid2 = Mr[..., p] + jnp.sum(theta0 * Mr[..., :p], -1)
    evals, evecs = jnp.linalg.eigh(Gs)
    S = jnp.sqrt(jnp.clip(evals[..., ::-1], 0.0, None))
    Vt = jnp.swapaxes(evecs[..., ::-1], -1, -2)
    cond = S[..., 0] / jnp.where(S[..., -1] > 0, S[..., -1], jnp.nan)
    ok = (jnp.all(jnp.isfinite(L), (-2, -1)) & jnp.all(jnp.isfinite(x), -1)
          & ~jnp.any(negligible, -1) & (cond < fast_condition))
    Sinv2 = 1.0 / jnp.where(S > 0, S, 1.0) ** 2
    dof = jnp.maximum(n_tot - p, 1)
    cov = _covariance(resid2 / dof, Vt, Sinv2, safe)
    sol = LstsqSolution(
        theta=x / safe,
        covariance=cov,
        residual_rms=jnp.sqrt(jnp.clip(resid2, 0.0, None) / jnp.maximum(n_tot, 1)),
        condition_number=jnp.where(ok, cond, jnp.inf),
        singular_values=S,
        right_vectors=Vt,
        n_rows=n_tot.astype(M.dtype),
    )
    return sol, ok


class IdentifiabilityError(ValueError):
    """The data cannot determine some combination of the parameters."""


class IllConditionedWarning(UserWarning):
    """The regressor is ill-conditioned: some parameter combinations are poorly determined."""


def weak_directions(
    singular_values, right_vectors, names=PARAM_NAMES, threshold: float = 1e6
) -> list[str]:
    """Describe, in words, the parameter combinations with relative singular value < 1/threshold.

    Directions are in column-scaled coordinates, i.e. relative to each regressor column's size.
    """
    S = np.asarray(singular_values)
    V = np.asarray(right_vectors)
    out = []
    for s, v in zip(S, V):
        rel = s / S[0] if S[0] > 0 else 0.0
        if rel < 1.0 / threshold:
            order = np.argsort(-np.abs(v))
            terms = [f"{v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) >= 0.1]
            out.append(f"[{' '.join(terms)}] (relative singular value {rel:.1e})")
    return out


def check_identifiable(
    sol: LstsqSolution,
    names=PARAM_NAMES,
    warn_condition: float = 1e6,
    max_condition: float = 1e12,
    warn_rel_std: float = 0.05,
    hint: str = "",
) -> None:
    """Warn when ill-conditioned, raise `IdentifiabilityError` when (numerically) singular.

    A well-conditioned regressor can still be uninformative when the signal is weak against the
    noise, so parameters whose relative standard error exceeds `warn_rel_std` are warned about
    too (the OLS standard error, itself optimistic for correlated rows).
    """
    p = len(names)
    conds = np.atleast_1d(np.asarray(sol.condition_number))
    S = np.asarray(sol.singular_values).reshape(-1, p)
    V = np.asarray(sol.right_vectors).reshape(-1, p, p)
    theta = np.asarray(sol.theta).reshape(-1, p)
    var = np.clip(np.diagonal(np.asarray(sol.covariance).reshape(-1, p, p), axis1=1, axis2=2),
                  0, None)
    rel = np.sqrt(var) / np.maximum(np.abs(theta), 1e-300)
    # Vectorised screening first: a large batch of healthy fits costs no Python loop.
    flagged = ~np.isfinite(conds) | (conds > warn_condition) | np.any(rel > warn_rel_std, 1)
    for b in np.flatnonzero(flagged):
        cond = conds[b]
        label = f"experiment {b}: " if conds.size > 1 else ""
        if not np.isfinite(cond) or cond > max_condition:
            combos = weak_directions(S[b], V[b], names, threshold=max_condition) or \
                weak_directions(S[b], V[b], names, threshold=warn_condition)
            raise IdentifiabilityError(
                f"{label}the regressor is singular (condition number {cond:.3g}); the data cannot "
                f"determine: {'; '.join(combos)}. {hint}".strip()
            )
        if cond > warn_condition:
            combos = weak_directions(S[b], V[b], names, threshold=warn_condition)
            warnings.warn(
                f"{label}the regressor is ill-conditioned (condition number {cond:.3g}); poorly "
                f"determined: {'; '.join(combos)}. {hint}".strip(),
                IllConditionedWarning,
                stacklevel=3,
            )
            continue
        bad = [f"{names[i]} ({100 * rel[b, i]:.0f} %)" if rel[b, i] < 1e4
               else f"{names[i]} (> 1e6 %)" for i in np.flatnonzero(rel[b] > warn_rel_std)]
        warnings.warn(
            f"{label}the data determine these parameters poorly (relative standard error "
            f"above {100 * warn_rel_std:.0f} %): {', '.join(bad)}; poorly determined. "
            f"{hint}".strip(),
            IllConditionedWarning,
            stacklevel=3,
        )
