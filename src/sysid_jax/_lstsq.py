"""Closed-form weighted least squares, solved stably, with identifiability diagnostics.

Columns are scaled to unit norm (the six regressor columns differ by orders of magnitude), the
scaled matrix is QR-factorised, and the small triangular factor is inverted through its SVD, so
that a rank-deficient problem returns the minimum-norm solution and its singular values instead
of infinities. No normal equations, no explicit inverse of A^T A.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._model import PARAM_NAMES


class LstsqSolution(eqx.Module):
    """Solution of a weighted least-squares problem d ~ A theta (batched on leading axes)."""

    theta: Float[Array, "*batch p"]
    covariance: Float[Array, "*batch p p"]
    residual_rms: Float[Array, "*batch"]
    condition_number: Float[Array, "*batch"]
    singular_values: Float[Array, "*batch p"]
    right_vectors: Float[Array, "*batch p p"]  # rows: directions in column-scaled coordinates
    n_rows: Float[Array, "*batch"]


def solve_lstsq(
    A: Float[Array, "rows p"], d: Float[Array, " rows"], w: Float[Array, " rows"]
) -> LstsqSolution:
    """Minimise sum_i w_i^2 (d_i - A_i theta)^2 (rows with w = 0 are ignored)."""
    Aw = A * w[:, None]
    dw = d * w
    scale = jnp.linalg.norm(Aw, axis=0)
    safe = jnp.where(scale > 0, scale, 1.0)
    As = Aw / safe[None, :]
    # QR of the augmented matrix [As | d]: its triangular factor holds R, Q^T d and the residual
    # norm, so the tall Q is never formed (the expensive part of a full QR).
    p = A.shape[1]
    R_aug = jnp.linalg.qr(jnp.concatenate([As, dw[:, None]], axis=1), mode="r")
    R = R_aug[:p, :p]
    qtd = R_aug[:p, p]
    U, S, Vt = jnp.linalg.svd(R)
    tol = S[0] * jnp.finfo(S.dtype).eps * As.shape[0]
    Sinv = jnp.where(S > tol, 1.0 / jnp.where(S > tol, S, 1.0), 0.0)
    x = Vt.T @ (Sinv * (U.T @ qtd))
    theta = x / safe
    # Residual norm^2 = |R_aug[p, p]|^2 plus what a truncated (rank-deficient) solve leaves.
    resid2 = R_aug[p, p] ** 2 + jnp.sum(jnp.where(S > tol, 0.0, (U.T @ qtd) ** 2))
    n_rows = jnp.sum(w > 0)
    dof = jnp.maximum(n_rows - A.shape[1], 1)
    s2 = resid2 / dof
    # (As^T As)^+ = V S^-2 V^T; unscale to theta coordinates.
    cov_x = (Vt.T * Sinv[None, :] ** 2) @ Vt
    cov = s2 * cov_x / (safe[:, None] * safe[None, :])
    cond = jnp.where(S[-1] > 0, S[0] / jnp.where(S[-1] > 0, S[-1], 1.0), jnp.inf)
    return LstsqSolution(
        theta=theta,
        covariance=cov,
        residual_rms=jnp.sqrt(resid2 / jnp.maximum(n_rows, 1)),
        condition_number=cond,
        singular_values=S,
        right_vectors=Vt,
        n_rows=n_rows.astype(A.dtype),
    )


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
    conds = np.atleast_1d(np.asarray(sol.condition_number))
    S = np.asarray(sol.singular_values).reshape(-1, len(names))
    V = np.asarray(sol.right_vectors).reshape(-1, len(names), len(names))
    for b, cond in enumerate(conds):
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
        theta = np.asarray(sol.theta).reshape(-1, len(names))[b]
        cov = np.asarray(sol.covariance).reshape(-1, len(names), len(names))[b]
        rel = np.sqrt(np.clip(np.diag(cov), 0, None)) / np.maximum(np.abs(theta), 1e-300)
        bad = [f"{names[i]} ({100 * rel[i]:.0f} %)" for i in np.flatnonzero(rel > warn_rel_std)]
        if bad:
            warnings.warn(
                f"{label}the data determine these parameters poorly (relative standard error "
                f"above {100 * warn_rel_std:.0f} %): {', '.join(bad)}; poorly determined. "
                f"{hint}".strip(),
                IllConditionedWarning,
                stacklevel=3,
            )
