"""Levenberg-Marquardt for multiple shooting, with the segment states eliminated by a Schur
complement (as bundle adjusters do; Ceres Solver's Schur solvers are the model).

The unknowns are z (the few shared quantities: parameters, delay, effects) and one initial
state x_s (4 numbers) per segment. Segment s's angle residuals depend on z and x_s only; the
continuity defect of link j depends on z, x_j and x_{j+1}. So the Gauss-Newton matrix is

    [ Hzz   U   ]      U = [U_0 ... U_{S-1}]  (P x 4 blocks),
    [ U^T  Hxx  ]      Hxx block tridiagonal: D_s on the diagonal, E_s next to it,

and the damped step is found without ever forming it: a block-tridiagonal (Thomas) solve of
Hxx against [U^T, g_x], the P x P Schur complement Hzz - U Hxx^-1 U^T, then back-substitution.
Memory and time are linear in the number of segments; only per-segment Jacobians (from
`jax.jacfwd` over the segment's 4 states and the P shared unknowns) are ever stored.

The trust region is Nielsen's: after a step with gain ratio rho > 0 the damping falls by
max(1/3, 1 - (2 rho - 1)^3), after a rejected one it grows by a doubling factor. Damping is
Marquardt's diag(H), so the iteration does not depend on the units of the unknowns.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

# Outcome codes of `levenberg_marquardt` (`shooting.result.MESSAGES` says them in words).
CONVERGED, MAX_STEPS, STAGNATED, NONFINITE = 0, 1, 2, 3


class Blocks(NamedTuple):
    """The Gauss-Newton system of one linearisation, block by block."""

    Hzz: Float[Array, "P P"]
    gz: Float[Array, " P"]
    U: Float[Array, "S P 4"]
    D: Float[Array, "S 4 4"]
    E: Float[Array, "S 4 4"]  # E[s] couples s and s+1 (E[S-1] = 0)
    gx: Float[Array, "S 4"]


def assemble(r, c, A, B, Cz, Cx, cn) -> Blocks:
    """Blocks of J^T J and J^T r.

    **Arguments:** angle residuals `r` (S, n, 2) with Jacobians `A` (S, n, 2, P) in z and `B`
    (S, n, 2, 4) in the segment's own state; continuity defects `c` (S-1, 4) with Jacobians
    `Cz` (S-1, 4, P), `Cx` (S-1, 4, 4) in the earlier segment's state and the diagonal `cn`
    (S-1, 4) in the later one's.
    """
    S = A.shape[0]
    Hzz = jnp.einsum("snkp,snkq->pq", A, A) + jnp.einsum("jkp,jkq->pq", Cz, Cz)
    gz = jnp.einsum("snkp,snk->p", A, r) + jnp.einsum("jkp,jk->p", Cz, c)
    U = jnp.einsum("snkp,snkx->spx", A, B)
    U = U.at[:-1].add(jnp.einsum("jkp,jkx->jpx", Cz, Cx))
    U = U.at[1:].add(Cz.transpose(0, 2, 1) * cn[:, None, :])
    D = jnp.einsum("snkx,snky->sxy", B, B)
    D = D.at[:-1].add(jnp.einsum("jkx,jky->jxy", Cx, Cx))
    D = D.at[1:].add(jax.vmap(jnp.diag)(cn**2))
    # A segment with no residuals at all (a row that pads the batch to a compiled size) has a
    # zero block: an identity there holds its state and keeps every solve regular.
    empty = jnp.trace(D, axis1=1, axis2=2) == 0
    D = D + jnp.where(empty[:, None, None], jnp.eye(4, dtype=D.dtype), 0.0)
    E = jnp.zeros((S, 4, 4), A.dtype).at[:-1].set(Cx.transpose(0, 2, 1) * cn[:, None, :])
    gx = jnp.einsum("snkx,snk->sx", B, r)
    gx = gx.at[:-1].add(jnp.einsum("jkx,jk->jx", Cx, c))
    gx = gx.at[1:].add(cn * c)
    return Blocks(Hzz, gz, U, D, E, gx)


def tridiagonal_solve(D: Float[Array, "S 4 4"], E: Float[Array, "S 4 4"],
                      R: Float[Array, "S 4 k"]) -> Float[Array, "S 4 k"]:
    """Solve the symmetric block-tridiagonal system (D on the diagonal, E[s] at (s, s+1))
    for the right sides R: block Thomas elimination, one forward and one backward scan."""
    E_prev = jnp.concatenate([jnp.zeros_like(E[:1]), E[:-1]], axis=0)

    def forward(carry, inp):
        G_prev, Y_prev = carry
        D_s, Ep, E_s, R_s = inp
        M = D_s - Ep.T @ G_prev
        sol = jnp.linalg.solve(M, jnp.concatenate([E_s, R_s - Ep.T @ Y_prev], axis=1))
        G, Y = sol[:, :4], sol[:, 4:]
        return (G, Y), (G, Y)

    init = (jnp.zeros((4, 4), D.dtype), jnp.zeros(R.shape[1:], D.dtype))
    _, (G, Yp) = jax.lax.scan(forward, init, (D, E_prev, E, R))

    def backward(Y_next, inp):
        G_s, Yp_s = inp
        Y = Yp_s - G_s @ Y_next
        return Y, Y

    _, Y = jax.lax.scan(backward, jnp.zeros(R.shape[1:], D.dtype), (G, Yp), reverse=True)
    return Y


def schur_solve(b: Blocks, lam, dz_diag, dx_diag, active):
    """The damped step (H + lam diag) delta = -g, by elimination of the segment states.

    Shared unknowns with `active` 0 are held: their rows and columns are removed from the
    system before it is solved (zeroing their step afterwards would leave the others' step
    and the predicted reduction those of the problem with them free).

    Returns (delta_z, delta_x, predicted cost reduction)."""
    P = b.Hzz.shape[0]
    inactive = 1.0 - active
    b = b._replace(Hzz=b.Hzz * active[:, None] * active[None, :], gz=b.gz * active,
                   U=b.U * active[None, :, None])
    Dd = b.D + lam * jax.vmap(jnp.diag)(dx_diag)
    rhs = jnp.concatenate([b.U.transpose(0, 2, 1), b.gx[:, :, None]], axis=2)  # (S, 4, P+1)
    Y = tridiagonal_solve(Dd, b.E, rhs)
    Yz, Yg = Y[:, :, :P], Y[:, :, P]
    Szz = b.Hzz + jnp.diag(lam * dz_diag + inactive) - jnp.einsum("spx,sxq->pq", b.U, Yz)
    rz = -b.gz + jnp.einsum("spx,sx->p", b.U, Yg)
    dz = jnp.linalg.solve(Szz, rz) if P else jnp.zeros(0, rz.dtype)
    dx = -Yg - jnp.einsum("sxp,p->sx", Yz, dz)
    g_dot = b.gz @ dz + jnp.sum(b.gx * dx)
    damp = lam * (jnp.sum(dz_diag * dz**2) + jnp.sum(dx_diag * dx**2))
    return dz, dx, 0.5 * (damp - g_dot)


def marginal_information(b: Blocks) -> tuple[Float[Array, "P P"], Float[Array, "S 4 P"]]:
    """F = Hzz - U Hxx^-1 U^T (the information of z with the segment states profiled out) and
    Hxx^-1 U^T, block by block."""
    Yz = tridiagonal_solve(b.D, b.E, b.U.transpose(0, 2, 1))
    F = b.Hzz - jnp.einsum("spx,sxq->pq", b.U, Yz)
    return 0.5 * (F + F.T), Yz


class LMResult(NamedTuple):
    z: Array
    x: Array
    cost: Array
    steps: Array
    status: Array
    lam: Array


def pressed(z, gz, lower, upper):
    """(P,) 1.0 where an unknown sits on its bound with the descent direction pointing out of
    the box (the gradient `gz` pushes it further): such an unknown is held for the step."""
    tiny = 1e-9 * (1.0 + jnp.abs(z))
    return (((z <= lower + tiny) & (gz > 0)) | ((z >= upper - tiny) & (gz < 0))).astype(z.dtype)


def decrement(b: Blocks, active) -> Float[Array, ""]:
    """The cost reduction a full Gauss-Newton step would promise from the linearisation `b`
    (the Newton decrement, 1/2 g^T H^-1 g, with a damping of 1e-9 of the diagonal so that
    undetermined directions do not blow it up): zero at a stationary point."""
    dzd = jnp.maximum(jnp.diag(b.Hzz), 1e-300) * active + (1.0 - active)
    dxd = jnp.maximum(jnp.diagonal(b.D, axis1=1, axis2=2), 1e-300)
    return schur_solve(b, 1e-9, dzd, dxd, active)[2]


def levenberg_marquardt(
    linearise: Callable, cost_of: Callable, z0, x0, *, active, max_steps: int,
    ftol: float, xtol: float, gtol: float | Float[Array, ""] = 0.0,
    floor: float | Float[Array, ""] = 0.0,
    progress: Callable | None = None, progress_args=(), lam0: float = 1e-3, window: int = 15,
    crawl: float | Float[Array, ""] = 3e-3, lower=None, upper=None, cap=None,
) -> LMResult:
    """Minimise 1/2 |residuals|^2 over (z, x), z within [`lower`, `upper`].

    - `linearise(z, x) -> (cost, Blocks)`; `cost_of(z, x) -> cost` (no Jacobian).
    - `active`: (P,) 0/1 weights; inactive unknowns do not move.
    - `lower`, `upper`: (P,) bounds of z (default none). The step is projected: an unknown on
      its bound whose gradient pushes outwards is held for that step (`pressed`), and the
      step is clipped to the box.
    - `cap`: (P,) the largest change of each unknown in one step (default none); a longer
      step is shortened to it, so that a poorly modelled step cannot throw a parameter far
      into a region it never returns from.
    - Converged at a stationary point: the Newton decrement (`decrement`, over the unknowns
      not pressed against a bound) is at most `gtol` times the cost; or at a cost below
      `floor` (residuals far below any sensor's resolution).
    - Stagnated, away from a stationary point: an accepted step lowers the cost by less than
      `ftol` relative and moves no shared unknown by more than `xtol` (z units: relative for
      parameters, samples for the delay); or over `window` steps the cost fell by less than
      `crawl` (relative); or the damping exceeds 1e16; or a nearly Gauss-Newton step
      (damping <= 1e-6) promising under 1e-4 of the cost is rejected.
    - `progress(*progress_args, step, cost, lam, accepted)` is called from inside the
      compiled loop.
    """
    lower = jnp.full_like(z0, -jnp.inf) if lower is None else jnp.asarray(lower, z0.dtype)
    upper = jnp.full_like(z0, jnp.inf) if upper is None else jnp.asarray(upper, z0.dtype)
    cap = jnp.full_like(z0, jnp.inf) if cap is None else jnp.asarray(cap, z0.dtype)
    inactive = 1.0 - active

    def stationary(cost, b, z):
        free = active * (1.0 - pressed(z, b.gz, lower, upper))
        return (decrement(b, free) <= gtol * cost) | (cost <= floor)

    cost0, b0 = linearise(z0, x0)

    def diags(b):
        dz = jnp.diag(b.Hzz)
        dx = jnp.diagonal(b.D, axis1=1, axis2=2)
        floor = 1e-12 * jnp.maximum(jnp.max(dz, initial=0.0), jnp.max(dx))
        return jnp.maximum(dz, floor) * active + inactive, jnp.maximum(dx, floor)

    def cond(s):
        return s["status"] < 0

    def body(s):
        b = s["blocks"]
        free = active * (1.0 - pressed(s["z"], b.gz, lower, upper))
        dzd, dxd = diags(b)
        dz, dx, pred = schur_solve(b, s["lam"], dzd, dxd, free)
        dz = dz * free
        # A step longer than `cap` in some unknown is shortened to it (both parts alike);
        # the quadratic model's promise for the shorter step follows from the long one's:
        # pred(a) = -a g.d - a^2 d.H.d / 2, with d.H.d = -g.d - damping term.
        g_dot = b.gz @ dz + jnp.sum(b.gx * dx)
        damp = s["lam"] * (jnp.sum(dzd * dz**2) + jnp.sum(dxd * dx**2))
        alpha = jnp.minimum(1.0, jnp.min(cap / jnp.maximum(jnp.abs(dz), 1e-300)))
        pred = -alpha * g_dot - 0.5 * alpha**2 * (-g_dot - damp)
        dz, dx = alpha * dz, alpha * dx
        z1 = jnp.clip(s["z"] + dz, lower, upper)
        dz = z1 - s["z"]
        x1 = s["x"] + dx
        c1 = cost_of(z1, x1)
        rho = (s["cost"] - c1) / jnp.where(pred > 0, pred, jnp.inf)
        ok = jnp.isfinite(c1) & (rho > 1e-4) & jnp.all(jnp.isfinite(dz)) & jnp.all(
            jnp.isfinite(dx))
        lam_ok = s["lam"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(ok, jnp.maximum(lam_ok, 1e-12), s["lam"] * s["nu"])
        nu = jnp.where(ok, 2.0, s["nu"] * 2.0)

        def relinearise(_):
            return linearise(z1, x1)

        def keep(_):
            return s["cost"], b

        cost_new, b_new = jax.lax.cond(ok, relinearise, keep, None)
        # A point whose Jacobian is not finite (a mass matrix near singular, say) is no
        # better than a failed step: stay, and damp more.
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in b_new]))
        lam = jnp.where(ok & ~finite, s["lam"] * s["nu"], lam)
        nu = jnp.where(ok & ~finite, s["nu"] * 2.0, nu)
        ok = ok & finite
        cost_new = jnp.where(ok, cost_new, s["cost"])
        b_new = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), b_new, b)
        z_new = jnp.where(ok, z1, s["z"])
        step = s["step"] + 1
        status = jnp.where(ok & stationary(cost_new, b_new, z_new), CONVERGED, -1)
        # A nearly Gauss-Newton step (damping <= 1e-6) that promises under 1e-4 of the cost
        # and is rejected: no step of this model lowers the cost any more. Converged where
        # the point is stationary, else stalled.
        flat = (~ok) & (s["lam"] <= 1e-6) & (pred <= 1e-4 * s["cost"]) & jnp.isfinite(pred)
        status = jnp.where((status < 0) & flat,
                           jnp.where(stationary(s["cost"], b, s["z"]), CONVERGED, STAGNATED),
                           status)
        # Steps that no longer change the cost nor move the unknowns, away from a stationary
        # point: the solver has stalled.
        small = ok & ((s["cost"] - c1) <= ftol * s["cost"]) & (
            jnp.max(jnp.abs(dz), initial=0.0) <= xtol)
        status = jnp.where((status < 0) & small, STAGNATED, status)
        # Every `window` steps the cost must have fallen by more than `crawl`: else it crawls
        # along a valley it will not leave within the budget; stop, so that the caller can
        # restart from better segment states.
        check = (step % window) == 0
        fell = (s["c_ref"] - cost_new) / jnp.maximum(s["c_ref"], 1e-300)
        status = jnp.where((status < 0) & check & (fell <= crawl), STAGNATED, status)
        c_ref = jnp.where(check, cost_new, s["c_ref"])
        status = jnp.where((status < 0) & (lam > 1e16), STAGNATED, status)
        status = jnp.where((status < 0) & (step >= max_steps), MAX_STEPS, status)
        if progress is not None:
            jax.debug.callback(progress, *progress_args, step, cost_new, lam, ok, ordered=True)
        return {
            "z": z_new, "x": jnp.where(ok, x1, s["x"]), "cost": cost_new,
            "blocks": b_new, "lam": lam, "nu": nu, "step": step, "status": status,
            "c_ref": c_ref,
        }

    start = jnp.where(jnp.isfinite(cost0), jnp.where(stationary(cost0, b0, z0), CONVERGED, -1),
                      NONFINITE)
    init = {"z": z0, "x": x0, "cost": cost0, "blocks": b0, "lam": jnp.asarray(lam0, z0.dtype),
            "nu": jnp.asarray(2.0, z0.dtype), "step": jnp.asarray(0), "status": start,
            "c_ref": cost0}
    out = jax.lax.while_loop(cond, body, init)
    return LMResult(out["z"], out["x"], out["cost"], out["step"], out["status"], out["lam"])
