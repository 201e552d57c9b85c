"""Screen quantities a shooting fit held fixed, from one linearisation at its optimum (the
score, or Lagrange-multiplier, test).

`score_tests` gives each candidate's g_c^T [F^-1]_cc g_c / 2 in units of the residual variance,
from the fit's own compiled linearisation (`problem.final`): no refit, no recompilation. It only
ranks candidates: serially correlated residuals leave it uncalibrated as a test.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from ..._jit.persistent import persistent_jit
from ..._model.experiments import experiments
from ..._model.model import Model
from ..._model.residual import ResidualTorque
from ..._model.trajectory import Trajectory
from ..._signals.velocity import AbstractVelocitySetting, as_setting
from ..._simulate.segments import substeps_for
from .. import lm
from ..unknowns import Unknowns, leaf_names, make_unknowns
from .layout import cut
from .problem import XSCALE, Segments, final, segments
from .result import ShootingFit


@dataclass(frozen=True)
class _At:
    """The fit's segments and unknowns, ready to linearise at its optimum."""

    seg: Segments
    unk: Unknowns
    x: jnp.ndarray
    n_ang: int


def _at(fit: ShootingFit, data, model: Model, max_delay, continuity_weight, velocity) -> _At:
    """The fit's own segments (`fit.layout`) of `data`, with every quantity of `model` free
    and the delay's margin of `max_delay`."""
    trajs = experiments(data)
    if fit.layout is None:
        raise ValueError("`fit` carries no segment layout; pass a fit made by `fit_shooting`.")
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    margin = int(np.ceil(max_delay / dt)) + 2
    c = cut(trajs, fit.layout, margin, as_setting(velocity))
    states = np.asarray(fit.segment_states)
    if states.shape[0] != c.n_real:
        raise ValueError(f"`fit` has {states.shape[0]} segments, these data give "
                         f"{c.n_real}: pass the data the fit was run with.")
    states = np.concatenate([states, c.X0[c.n_real:]])  # the rows that pad to a bucket
    seg = segments(c, np.asarray(fit.layout.linked, dtype=float), margin=margin,
                   zoh=trajs[0].hold == "zoh", delayed=True, substeps=substeps_for(dt, True),
                   continuity_weight=continuity_weight)
    unk = make_unknowns(model, leaf_names(model), dt)
    return _At(seg, unk, jnp.asarray((states - c.X0) / XSCALE[None, :]), c.n_ang)


def _statistic(F: np.ndarray, g: np.ndarray, k: int, sigma2: float) -> float:
    """g_c^T [F^-1]_cc g_c / sigma2 for the last `k` rows of F (the rest estimated)."""
    if k == 0:
        return 0.0
    # Scaled to unit diagonal: the six parameters' and an effect's units differ widely.
    d = np.sqrt(np.maximum(np.diag(F), 1e-300))
    inv = np.linalg.pinv(F / np.outer(d, d), rcond=1e-10) / np.outer(d, d)
    gc = g[-k:]
    return float(gc @ inv[-k:, -k:] @ gc / max(sigma2, 1e-300))


def score_tests(fit: ShootingFit, data: Trajectory | Sequence[Trajectory],
                candidates: Mapping[str, Sequence[str]], *, model: Model | None = None,
                max_delay: float, continuity_weight: float = 10.0,
                velocity: AbstractVelocitySetting | str = "savgol") -> dict[str, float]:
    """The score statistic of each candidate at `fit`'s optimum (docs/design/estimation.md).

    **Arguments:**

    - `fit`: a shooting fit of `data` (with the union of every candidate's quantities in its
      model, those not estimated held).
    - `candidates`: `{label: names}`, the quantities (`fit.names`) each candidate frees.
    - `model`: the model to linearise at, default `fit.model`; it must have the same
      structure (a `ResidualTorque` with other features, say).
    - `max_delay`, `continuity_weight`, `velocity`: as the fit was run (its segments are
      the fit's own, `fit.layout`).

    **Returns:** `{label: statistic}` (about chi-square with len(names) degrees of freedom
    under no effect, were the residuals independent).
    """
    at = _at(fit, data, fit.model if model is None else model, max_delay,
             continuity_weight, velocity)
    lin = final(at.seg, at.unk, jnp.zeros(at.unk.size), at.x)
    cost, F, g = lin.cost, lin.F, lin.g
    F, g = np.asarray(F), np.asarray(g)
    sigma2 = 2.0 * float(cost) / max(2 * at.n_ang, 1)
    names = list(at.unk.names)
    base = [names.index(n) for n in fit.estimated]
    out = {}
    for label, free in candidates.items():
        idx = base + [k for k in (names.index(n) for n in free) if k not in base]
        out[label] = _statistic(F[np.ix_(idx, idx)], g[idx], len(idx) - len(base), sigma2)
    return out


def score_residual_slots(fit: ShootingFit, data: Trajectory | Sequence[Trajectory],
                         model: Model, specs: Float[np.ndarray, "batches slots 6"],
                         groups: Sequence[Sequence[Sequence[str]]], *,
                         max_delay: float, continuity_weight: float = 10.0,
                         velocity: AbstractVelocitySetting | str = "savgol"
                         ) -> list[list[float]]:
    """The score statistics of many feature choices of `model`'s `ResidualTorque`, at
    `fit`'s optimum, from one linearisation.

    The coefficients of the slots being tried are zero at the optimum, so the fit's own
    Jacobian is the same for every choice: it is computed once, and each choice (`specs[b]`,
    a `spec` for the residual) adds only its slots' columns, a forward pass with one tangent
    per slot. The statistic is then `score_tests`' for each group.

    **Arguments:**

    - `fit`, `data`, `max_delay`, ...: as `score_tests`; `model`: `fit.model` with a
      `ResidualTorque` whose kept slots (estimated in `fit`) are filled.
    - `specs`: one residual `spec` per choice; the kept slots' rows equal `model`'s.
    - `groups`: per choice, the coefficient names (`c1`, ...) each candidate frees.

    **Returns:** per choice, the statistic of each of its groups.
    """
    at = _at(fit, data, model, max_delay, continuity_weight, velocity)
    names = list(at.unk.names)
    residual_at = next(i for i, e in enumerate(model.effects) if isinstance(e, ResidualTorque))
    slots = list(model.effects[residual_at].param_names)
    # Every slot's column, kept or not, so that one compiled program serves every pass.
    # The fit's own linearisation (the program every fit ends with), then the slots'.
    lin = final(at.seg, at.unk, jnp.zeros(at.unk.size), at.x)
    cost, r, c, A, B, continuity = lin.cost, lin.r, lin.c, lin.A, lin.B, lin.continuity
    F, g = _slot_information(at.seg, at.unk, at.x, (r, c, A, B, *continuity),
                             jnp.asarray(specs, dtype=float),
                             tuple(names.index(n) for n in slots), residual_at)
    F, g = np.asarray(F), np.asarray(g)
    sigma2 = 2.0 * float(cost) / max(2 * at.n_ang, 1)
    base = [names.index(n) for n in fit.estimated]
    out = []
    for b, gs in enumerate(groups):
        row = []
        for names_c in gs:
            tried = [len(names) + slots.index(n) for n in names_c if n not in fit.estimated]
            idx = base + tried
            row.append(_statistic(F[b][np.ix_(idx, idx)], g[b][idx], len(tried), sigma2))
        out.append(row)
    return out


@persistent_jit
def _slot_information(seg: Segments, unk: Unknowns, x, jac, specs, cols: tuple[int, ...],
                      residual_at: int):
    """(F, g) per spec: the marginal information and gradient of every unknown (their
    residuals and Jacobians `jac`, `lm.assemble`'s arguments), then of the residual's slots
    `cols` again with its spec set to each of `specs` in turn (the unknowns' own columns do
    not depend on the spec where the slots' coefficients are zero)."""
    r, c, A, B, Cz, Cx, cn = jac

    def one(spec):
        u = eqx.tree_at(lambda u: u.start.effects[residual_at].spec, unk, spec)
        A_c, Cz_c = seg.columns(u, x, cols)
        blocks = lm.assemble(r, c, jnp.concatenate([A, A_c], axis=-1), B,
                             jnp.concatenate([Cz, Cz_c], axis=-1), Cx, cn)
        F, Yz = lm.marginal_information(blocks)
        return F, blocks.gz - jnp.einsum("sxp,sx->p", Yz, blocks.gx)

    # In batches: each choice's Jacobian rows are as large as the data.
    return jax.lax.map(one, specs, batch_size=8)


__all__ = ["score_tests", "score_residual_slots"]
