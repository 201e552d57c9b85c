"""Levenberg-Marquardt for multiple shooting, in optimistix's shape, with the segment states
eliminated by a Schur complement (as bundle adjusters do).

`least_squares` runs `SchurLevenbergMarquardt` (init / step / terminate / postprocess over an
`LMState`) in one `lax.while_loop` and reports a `RESULTS` item; its step (`schur_solve`) never
forms the Gauss-Newton matrix, in time and memory linear in the number of segments.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

# Guards a division or a floor against an exact zero (far below any cost or curvature here).
TINY = 1e-300
# Relative damping of `decrement`'s step: keeps undetermined directions from blowing it up.
DECREMENT_DAMPING = 1e-9
# An unknown within this much (relative to 1 + |z|) of its bound sits on it (`pressed`).
BOUND_TOLERANCE = 1e-9


class RESULTS(eqx.Enumeration):
    """How `least_squares` ended (as `optimistix.RESULTS`; the items' messages say it)."""

    successful = "converged to a stationary point of the cost"
    max_steps_reached = "the maximum number of steps was reached while the cost still falls"
    stagnation = ("the solver stagnated away from a stationary point (the trust region "
                  "collapsed, or the cost fell by under 0.3 % over 15 steps)")
    nonfinite = "the cost is not finite at the start (NaN or inf in the simulation)"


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


def pressed(z, gz, lower, upper):
    """(P,) 1.0 where an unknown sits on its bound with the descent direction pointing out of
    the box (the gradient `gz` pushes it further): such an unknown is held for the step."""
    tiny = BOUND_TOLERANCE * (1.0 + jnp.abs(z))
    return (((z <= lower + tiny) & (gz > 0)) | ((z >= upper - tiny) & (gz < 0))).astype(z.dtype)


def decrement(b: Blocks, active) -> Float[Array, ""]:
    """The cost reduction a full Gauss-Newton step would promise from the linearisation `b`
    (the Newton decrement, 1/2 g^T H^-1 g, damped by `DECREMENT_DAMPING` of the diagonal so
    that undetermined directions do not blow it up): zero at a stationary point."""
    dzd = jnp.maximum(jnp.diag(b.Hzz), TINY) * active + (1.0 - active)
    dxd = jnp.maximum(jnp.diagonal(b.D, axis1=1, axis2=2), TINY)
    return schur_solve(b, DECREMENT_DAMPING, dzd, dxd, active)[2]


class Problem(eqx.Module):
    """What `SchurLevenbergMarquardt` minimises: 1/2 |residuals|^2 over (z, x). Final.

    **Fields:**

    - `linearise(z, x) -> (cost, Blocks)`; `cost_of(z, x) -> cost` (no Jacobian).
    - `active`: (P,) 0/1 weights; inactive unknowns do not move.
    - `lower`, `upper`: (P,) bounds of z. The step is projected: an unknown on its bound
      whose gradient pushes outwards is held for that step (`pressed`), and the step is
      clipped to the box.
    - `cap`: (P,) the largest change of each unknown in one step; a longer step is shortened
      to it, so that a poorly modelled step cannot throw a parameter far into a region it
      never returns from.
    - `progress(*progress_args, step, cost, lam, accepted)`, if given, is called from inside
      the compiled loop after each step, as an ordered callback unless `ordered` is False
      (a program over several devices, where JAX orders no callbacks; the loop's steps
      still run one after another).
    """

    linearise: Callable[[Array, Array], tuple[Array, Blocks]] = eqx.field(static=True)
    cost_of: Callable[[Array, Array], Array] = eqx.field(static=True)
    active: Float[Array, " P"]
    lower: Float[Array, " P"]
    upper: Float[Array, " P"]
    cap: Float[Array, " P"]
    progress: Callable | None = eqx.field(static=True, default=None)
    progress_args: tuple = ()
    ordered: bool = eqx.field(static=True, default=True)


class LMState(eqx.Module):
    """The solver's state between steps (the iterate y = (z, x) is carried beside it).
    Final."""

    cost: Float[Array, ""]
    blocks: Blocks  # the linearisation at y
    lam: Float[Array, ""]  # damping
    nu: Float[Array, ""]  # Nielsen's growth factor for the next rejection
    step: Int[Array, ""]
    c_ref: Float[Array, ""]  # the cost at the last `window` check
    done: Bool[Array, ""]
    result: RESULTS


class LMResult(eqx.Module):
    """What `least_squares` returns (`postprocess`). Final."""

    z: Float[Array, " P"]
    x: Float[Array, "S 4"]
    cost: Float[Array, ""]
    steps: Int[Array, ""]
    result: RESULTS
    lam: Float[Array, ""]


def _stop(done, result, pred, why):
    """(done, result) once `pred` also ends the solve with `why`: an earlier reason stays."""
    return done | pred, RESULTS.where(~done & pred, why, result)


class SchurLevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt with the Schur-complement step (docs/design/estimation.md). Final.

    Converged (`RESULTS.successful`) at a stationary point: the Newton decrement
    (`decrement`, over the unknowns not pressed against a bound) is at most `gtol` times the
    cost; or at a cost below `floor`. Stagnated (`RESULTS.stagnation`), away from one: an
    accepted step lowers the cost by less than `rtol` relative and moves no shared unknown by
    more than `atol`; or over `window` steps the cost fell by less than `crawl` (relative); or
    the damping exceeds `max_damping`; or a nearly Gauss-Newton step (damping at most
    `gauss_newton_damping`) promising under `flat_promise` of the cost is rejected.

    **Fields:**

    - `rtol`: relative cost decrease of a stalled step.
    - `atol`: largest change of a shared unknown in a stalled step (z units: relative for
      parameters, samples for the delay).
    - `gtol`, `floor`, `crawl`, `window`: as above.
    - `initial_damping`: the damping of the first step (times diag(H)).
    - `damping_growth`: after a rejected step the damping grows by Nielsen's nu, which starts
      at this factor and grows by it with each further rejection.
    - `max_damping_fall`: after an accepted step with gain ratio rho the damping falls by
      max(1 / `max_damping_fall`, 1 - (2 rho - 1)^3) (Nielsen's).
    - `min_damping`, `max_damping`: the damping's floor, and the ceiling past which the
      trust region has collapsed.
    - `accept_ratio`: the least gain ratio (actual over predicted reduction) of an accepted
      step.
    - `gauss_newton_damping`, `flat_promise`: see `RESULTS.stagnation` above.
    - `diagonal_floor`: Marquardt's diag(H) is kept above this share of its largest entry,
      so that a direction without curvature is still damped.
    """

    rtol: float | Float[Array, ""]
    atol: float | Float[Array, ""]
    gtol: float | Float[Array, ""] = 0.0
    floor: float | Float[Array, ""] = 0.0
    crawl: float | Float[Array, ""] = 3e-3
    window: int = eqx.field(static=True, default=15)
    initial_damping: float = 1e-3
    damping_growth: float = 2.0
    max_damping_fall: float = 3.0
    min_damping: float = 1e-12
    max_damping: float = 1e16
    accept_ratio: float = 1e-4
    gauss_newton_damping: float = 1e-6
    flat_promise: float = 1e-4
    diagonal_floor: float = 1e-12

    def __check_init__(self):
        if not self.window >= 1:
            raise ValueError(f"`window` must be at least 1 step, got {self.window}.")

    def _stationary(self, problem: Problem, cost, b: Blocks, z) -> Bool[Array, ""]:
        free = problem.active * (1.0 - pressed(z, b.gz, problem.lower, problem.upper))
        return (decrement(b, free) <= self.gtol * cost) | (cost <= self.floor)

    def _diagonals(self, problem: Problem, b: Blocks):
        """Marquardt's damping diagonals of z and x, floored (`diagonal_floor`)."""
        dz = jnp.diag(b.Hzz)
        dx = jnp.diagonal(b.D, axis1=1, axis2=2)
        floor = self.diagonal_floor * jnp.maximum(jnp.max(dz, initial=0.0), jnp.max(dx))
        return (jnp.maximum(dz, floor) * problem.active + (1.0 - problem.active),
                jnp.maximum(dx, floor))

    def init(self, problem: Problem, y: tuple[Array, Array]) -> LMState:
        """The state at the start: its linearisation; done already where the cost is not
        finite (`RESULTS.nonfinite`) or the start is stationary."""
        z0, x0 = y
        cost0, b0 = problem.linearise(z0, x0)
        finite = jnp.isfinite(cost0)
        done = ~finite | self._stationary(problem, cost0, b0, z0)
        result = RESULTS.where(finite, RESULTS.successful, RESULTS.nonfinite)
        return LMState(cost=cost0, blocks=b0, lam=jnp.asarray(self.initial_damping, z0.dtype),
                       nu=jnp.asarray(self.damping_growth, z0.dtype), step=jnp.asarray(0),
                       c_ref=cost0, done=done, result=result)

    def step(self, problem: Problem, y: tuple[Array, Array], state: LMState
             ) -> tuple[tuple[Array, Array], LMState]:
        """One damped step from y: taken where it lowers the cost as its model promises, the
        damping updated either way; the new iterate and state."""
        z, x = y
        s, b = state, state.blocks
        lower, upper, cap = problem.lower, problem.upper, problem.cap
        free = problem.active * (1.0 - pressed(z, b.gz, lower, upper))
        dzd, dxd = self._diagonals(problem, b)
        dz, dx, pred = schur_solve(b, s.lam, dzd, dxd, free)
        dz = dz * free
        # A step longer than `cap` in some unknown is shortened to it (both parts alike);
        # the quadratic model's promise for the shorter step follows from the long one's:
        # pred(a) = -a g.d - a^2 d.H.d / 2, with d.H.d = -g.d - damping term.
        g_dot = b.gz @ dz + jnp.sum(b.gx * dx)
        damp = s.lam * (jnp.sum(dzd * dz**2) + jnp.sum(dxd * dx**2))
        alpha = jnp.minimum(1.0, jnp.min(cap / jnp.maximum(jnp.abs(dz), TINY)))
        pred = -alpha * g_dot - 0.5 * alpha**2 * (-g_dot - damp)
        dz, dx = alpha * dz, alpha * dx
        z1 = jnp.clip(z + dz, lower, upper)
        dz = z1 - z
        x1 = x + dx
        c1 = problem.cost_of(z1, x1)
        rho = (s.cost - c1) / jnp.where(pred > 0, pred, jnp.inf)
        ok = jnp.isfinite(c1) & (rho > self.accept_ratio) & jnp.all(jnp.isfinite(dz)) & (
            jnp.all(jnp.isfinite(dx)))
        lam_ok = s.lam * jnp.maximum(1.0 / self.max_damping_fall,
                                     1.0 - (2.0 * rho - 1.0) ** 3)
        grown = s.lam * s.nu
        lam = jnp.where(ok, jnp.maximum(lam_ok, self.min_damping), grown)
        nu = jnp.where(ok, self.damping_growth, s.nu * self.damping_growth)

        cost_new, b_new = jax.lax.cond(ok, lambda: problem.linearise(z1, x1),
                                       lambda: (s.cost, b))
        # A point whose Jacobian is not finite (a mass matrix near singular, say) is no
        # better than a failed step: stay, and damp more.
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in b_new]))
        lam = jnp.where(ok & ~finite, grown, lam)
        nu = jnp.where(ok & ~finite, s.nu * self.damping_growth, nu)
        ok = ok & finite
        cost_new = jnp.where(ok, cost_new, s.cost)
        b_new = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), b_new, b)
        z_new = jnp.where(ok, z1, z)
        step = s.step + 1
        done = ok & self._stationary(problem, cost_new, b_new, z_new)
        result = RESULTS.successful
        # A nearly Gauss-Newton step that promises under `flat_promise` of the cost and is
        # rejected: no step of this model lowers the cost any more. Converged where the point
        # is stationary, else stalled.
        flat = ((~ok) & (s.lam <= self.gauss_newton_damping)
                & (pred <= self.flat_promise * s.cost) & jnp.isfinite(pred))
        done, result = _stop(done, result, flat, RESULTS.where(
            self._stationary(problem, s.cost, b, z), RESULTS.successful, RESULTS.stagnation))
        # Steps that no longer change the cost nor move the unknowns, away from a stationary
        # point: the solver has stalled.
        small = ok & ((s.cost - c1) <= self.rtol * s.cost) & (
            jnp.max(jnp.abs(dz), initial=0.0) <= self.atol)
        done, result = _stop(done, result, small, RESULTS.stagnation)
        # Every `window` steps the cost must have fallen by more than `crawl`: else it crawls
        # along a valley it will not leave within the budget; stop, so that the caller can
        # restart from better segment states.
        check = (step % self.window) == 0
        fell = (s.c_ref - cost_new) / jnp.maximum(s.c_ref, TINY)
        done, result = _stop(done, result, check & (fell <= self.crawl), RESULTS.stagnation)
        c_ref = jnp.where(check, cost_new, s.c_ref)
        done, result = _stop(done, result, lam > self.max_damping, RESULTS.stagnation)
        if problem.progress is not None:
            jax.debug.callback(problem.progress, *problem.progress_args, step, cost_new, lam,
                               ok, ordered=problem.ordered)
        state = LMState(cost=cost_new, blocks=b_new, lam=lam, nu=nu, step=step, c_ref=c_ref,
                        done=done, result=result)
        return (z_new, jnp.where(ok, x1, x)), state

    def terminate(self, problem: Problem, y: tuple[Array, Array], state: LMState
                  ) -> tuple[Bool[Array, ""], RESULTS]:
        """Whether to stop, and why (decided by the step that got there)."""
        del problem, y
        return state.done, state.result

    def postprocess(self, problem: Problem, y: tuple[Array, Array], state: LMState,
                    result: RESULTS) -> LMResult:
        """The `LMResult` of the final iterate and state."""
        del problem
        z, x = y
        return LMResult(z=z, x=x, cost=state.cost, steps=state.step, result=result,
                        lam=state.lam)


def least_squares(solver: SchurLevenbergMarquardt, problem: Problem,
                  y0: tuple[Float[Array, " P"], Float[Array, "S 4"]], *,
                  max_steps: int | Int[Array, ""]) -> LMResult:
    """Run `solver` on `problem` from y0 = (z0, x0): `init`, then `step` while `terminate`
    says go on, at most `max_steps` times (then `RESULTS.max_steps_reached` unless the last
    step ended the solve), then `postprocess`. One `lax.while_loop`."""
    state = solver.init(problem, y0)

    def cond(carry):
        y, state = carry
        done, _ = solver.terminate(problem, y, state)
        return ~done & (state.step < max_steps)

    def body(carry):
        return solver.step(problem, *carry)

    y, state = jax.lax.while_loop(cond, body, (y0, state))
    done, result = solver.terminate(problem, y, state)
    result = RESULTS.where(done, result, RESULTS.max_steps_reached)
    return solver.postprocess(problem, y, state, result)


def levenberg_marquardt(
    linearise: Callable, cost_of: Callable, z0, x0, *, active, max_steps: int,
    ftol: float, xtol: float, gtol: float | Float[Array, ""] = 0.0,
    floor: float | Float[Array, ""] = 0.0,
    progress: Callable | None = None, progress_args=(), lam0: float = 1e-3, window: int = 15,
    crawl: float | Float[Array, ""] = 3e-3, lower=None, upper=None, cap=None,
    ordered: bool = True,
) -> LMResult:
    """Minimise 1/2 |residuals|^2 over (z, x), z within [`lower`, `upper`]: `least_squares`
    with `SchurLevenbergMarquardt(rtol=ftol, atol=xtol, gtol, floor, crawl, window,
    initial_damping=lam0)` on the `Problem` of the other arguments (`lower`, `upper`, `cap`
    default to none; `ordered` says whether `progress` is an ordered callback)."""
    lower = jnp.full_like(z0, -jnp.inf) if lower is None else jnp.asarray(lower, z0.dtype)
    upper = jnp.full_like(z0, jnp.inf) if upper is None else jnp.asarray(upper, z0.dtype)
    cap = jnp.full_like(z0, jnp.inf) if cap is None else jnp.asarray(cap, z0.dtype)
    solver = SchurLevenbergMarquardt(rtol=ftol, atol=xtol, gtol=gtol, floor=floor, crawl=crawl,
                                     window=window, initial_damping=lam0)
    problem = Problem(linearise, cost_of, active, lower, upper, cap, progress,
                      tuple(progress_args), ordered)
    return least_squares(solver, problem, (z0, x0), max_steps=max_steps)
