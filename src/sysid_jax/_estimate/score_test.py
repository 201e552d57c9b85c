"""Screen quantities a shooting fit held fixed, from one linearisation at its optimum (the
score, or Lagrange-multiplier, test).

At the fit's optimum the cost's gradient with respect to what it estimated vanishes; its
gradient g with respect to a held quantity c (an effect parameter at zero, a dictionary
feature's coefficient) says how much freeing c would lower the cost. To second order
(Gauss-Newton, segment states profiled out) the fall of the cost is

    g_c^T [F^-1]_cc g_c / 2,

where F is the marginal information of the estimated quantities and c together. In units of the
residual variance (sigma^2 = 2 cost / residuals) this is about chi-square with dim(c) degrees
of freedom when c does nothing. It is computed by the same compiled linearisation the fit
ended with (`shooting._final`), on the same segments and angles: no velocities or
accelerations from differentiated data, no refit, and a change of a `ResidualTorque`'s
features is a change of data, not of structure, so nothing recompiles.

The residuals are serially correlated (quantisation, segment defects), so the statistic is
not calibrated as a test; the diagnosis uses it only to *rank* candidates and refits the best
by trajectory, where the held-out test decides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from .._model.model import Model
from .._model.trajectory import Trajectory
from .shooting import _XSCALE, ShootingFit, _experiments, _final, _plan, _prepare, _segments
from .unknowns import make_unknowns


def score_tests(fit: ShootingFit, data: Trajectory | Sequence[Trajectory],
                candidates: Mapping[str, Sequence[str]], *, model: Model | None = None,
                segment: float, max_delay: float, continuity_weight: float = 10.0,
                velocity: str = "savgol") -> dict[str, float]:
    """The score statistic of each candidate at `fit`'s optimum (module doc).

    **Arguments:**

    - `fit`: a shooting fit of `data` (with the union of every candidate's quantities in its
      model, those not estimated held).
    - `candidates`: `{label: names}`, the quantities (`fit.names`) each candidate frees.
    - `model`: the model to linearise at, default `fit.model`; it must have the same
      structure (a `ResidualTorque` with other features, say).
    - `segment`, `max_delay`, `continuity_weight`, `velocity`: as the fit was run.

    **Returns:** `{label: statistic}` (about chi-square with len(names) degrees of freedom
    under no effect, were the residuals independent).
    """
    trajs = _experiments(data)
    model = fit.model if model is None else model
    plan = _plan(trajs, model, fixed=(), estimate_delay=True, active=None, segment=segment,
                 max_delay=max_delay, substeps=None, continuity_weight=continuity_weight,
                 velocity=velocity, velocity_options=None, rtol=1e-8, atol=1e-6,
                 max_steps=1, progress=None)
    cut = _prepare(plan.trajs, plan.seg_len, plan.margin, plan.velocity, None)
    states = np.asarray(fit.segment_states)
    if states.shape != cut.X0.shape:
        raise ValueError(f"`fit` has {states.shape[0]} segments, these data and settings give "
                         f"{cut.X0.shape[0]}: pass the data and `segment` the fit was run with.")
    seg = _segments(cut, margin=plan.margin, zoh=plan.zoh, delayed=plan.delayed,
                    substeps=plan.substeps, continuity_weight=plan.continuity_weight)
    unk = make_unknowns(model, plan.free, plan.dt)
    x = jnp.asarray((states - cut.X0) / _XSCALE[None, :])
    cost, *_, F, _, g = _final(seg, unk, jnp.zeros(unk.size), x)
    F, g = np.asarray(F), np.asarray(g)
    sigma2 = 2.0 * float(cost) / max(2 * cut.n_ang, 1)
    names = list(unk.names)
    base = [names.index(n) for n in fit.estimated]
    out = {}
    for label, free in candidates.items():
        c = [names.index(n) for n in free]
        idx = base + [k for k in c if k not in base]
        sub = F[np.ix_(idx, idx)]
        # Scaled to unit diagonal: the six parameters' and an effect's units differ widely.
        d = np.sqrt(np.maximum(np.diag(sub), 1e-300))
        inv = np.linalg.pinv(sub / np.outer(d, d), rcond=1e-10) / np.outer(d, d)
        k = len(base)
        gc = g[idx[k:]]
        out[label] = float(gc @ inv[k:, k:] @ gc / max(sigma2, 1e-300))
    return out


__all__ = ["score_tests"]
