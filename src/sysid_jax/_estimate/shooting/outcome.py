"""The `ShootingFit` of the kept stage: its covariances, residual statistics, held-out check,
outcome and message, and the warnings a user of the result must see once."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np

from ..._model.model import PARAM_NAMES, Model
from ..covariance import marginal_covariance, white
from ..unknowns import DELAY
from . import problem
from .layout import bucket
from .result import RESULTS, ShootingFit, why
from .stages import Plan, Stage, code, held_out_scores, prior_terms, worse_than_start
from .start import as_start

#: A result this many times above or below the stated reference (prior or start) is named.
FAR = 3.0
#: A base parameter further than a factor exp(DIVERGE) from the start has run away (a
#: damping only upwards: zero is a physical value of it).
DIVERGE = 10.0
#: The frame a warning names, from `fit_result`: the caller of `fit_shooting` (through the
#: entry point and its `moved_to` wrapper).
STACKLEVEL = 4


def _pressed_delay(plan: Plan, stage: Stage) -> str | None:
    """A sentence when the delay ends on zero with the data pushing it below."""
    unk = stage.unk
    if DELAY not in unk.names or not plan.on[unk.names.index(DELAY)]:
        return None
    k = unk.names.index(DELAY)
    delay = float(stage.model.delay)
    if delay > 1e-3 * plan.dt or not stage.gz[k] > 0:
        return None
    return ("the input delay presses against zero (the data would take a negative one, and "
            "no rig answers before it is commanded): an input that is continuous between "
            "samples but read as held (hold='continuous'), or an input column logged a sample "
            "late, looks like this")


def fit_result(plan: Plan, stage: Stage, steps: int, objective: str, notes: list[str],
               source: str, first: Model) -> ShootingFit:
    """The `ShootingFit` of the kept solve: covariances, residual statistics, held-out
    check, outcome and message."""
    unk, out, lin = stage.unk, stage.out, stage.linearisation
    # The defects of the layout's segments and of the rows that pad them to a `bucket`, not
    # of those that pad them to a multiple of the devices (the RMS is one device's).
    r_ang, defect = np.asarray(lin.r), np.asarray(lin.c)[:bucket(stage.n_real) - 1]
    on_free = [k for k, o in enumerate(plan.on) if o]
    n_ang = int(np.sum(stage.w))
    cov, cov_hac, weak, barely = _covariances(plan, stage, on_free, n_ang)
    std_kind = ("iid" if white([r_ang[s, k] for s, k in _series(stage)], plan.solver.hac_lags)
                else "hac")
    _warn_undetermined(weak, barely)
    model = stage.model
    held = held_out_scores(plan, {"start": first, "result": model})
    status, message = _outcome(stage, steps, first, held)
    pressed = _pressed_delay(plan, stage)
    if pressed:
        notes = [*notes, pressed]
    for note in notes:  # what a user of the result must know, said once
        warnings.warn(note[0].upper() + note[1:] + ".", stacklevel=STACKLEVEL)
    return ShootingFit(
        model=model,
        covariance=jnp.asarray(cov),
        covariance_hac=jnp.asarray(cov_hac),
        segment_states=jnp.asarray((stage.X0 + np.asarray(out.x)
                                    * problem.XSCALE[None, :])[:stage.n_real]),
        cost=jnp.asarray(lin.cost),
        residual_rms=jnp.asarray(np.sqrt(np.sum(r_ang**2) / max(2 * n_ang, 1))),
        continuity_rms=jnp.asarray(np.sqrt(np.mean(defect**2)) if defect.size else 0.0),
        n_steps=steps, result=status, message=message,
        estimated=tuple(unk.names[k] for k in on_free), weak=tuple(weak), barely=tuple(barely),
        segment_samples=int(max(stage.layout.length)), names=plan.names, objective=objective,
        stationarity=stage.stationarity, held_out=held, start=source,
        prior=None if plan.prior is None else {
            "center": dict(zip(PARAM_NAMES, map(float, plan.prior[0]), strict=True)),
            "spread": float(plan.prior[1])},
        notes=tuple(notes), layout=stage.layout, std_kind=std_kind)


def _covariances(plan: Plan, stage: Stage, on_free: list[int], n_ang: int):
    """`covariance.marginal_covariance` at the kept stage: (iid, HAC, weak, barely)."""
    unk, lin = stage.unk, stage.linearisation
    _, weight = prior_terms(plan, unk, stage.sigma2 if plan.prior is not None else 1.0)
    return marginal_covariance(
        np.asarray(lin.F), np.asarray(lin.Yz), np.asarray(lin.A), np.asarray(lin.B),
        np.asarray(lin.r), active=on_free, dtheta=np.asarray(unk.physical_step(stage.out.z)),
        free_names=unk.names, all_names=plan.names, n_ang=2 * n_ang, n_exp=len(plan.trajs),
        threshold=plan.solver.weak_threshold, hac_lags=plan.solver.hac_lags,
        series=_series(stage), relative=np.asarray(unk.log, dtype=bool), prior=weight,
    )


def _warn_undetermined(weak: list[str], barely: list[str]) -> None:
    if weak:
        warnings.warn(
            "the data cannot determine these parameter combinations (their standard deviations "
            f"are reported as infinite): {'; '.join(weak)}.", stacklevel=STACKLEVEL + 1)
    if barely:
        warnings.warn(
            f"the data barely determine {', '.join(barely)}: each one's whole effect on the "
            "angles is below the noise the fit leaves (its residuals' RMS), so small "
            "systematic errors shift it by its own size; its standard deviation is widened to "
            "a factor e (and the "
            "others' by what leans on it).", stacklevel=STACKLEVEL + 1)


def _outcome(stage: Stage, steps: int, first: Model, held: dict) -> tuple[RESULTS, str]:
    """The outcome and its message: the solve's, unless a parameter ran away or the result
    predicts the held-out windows worse than its start."""
    status = code(stage)
    ratio, away = _away(stage.model, first)
    if not np.all(np.abs(away) <= DIVERGE):
        status = RESULTS.diverged
    elif status == RESULTS.successful and worse_than_start(held):
        status = RESULTS.worse_than_start
    message = RESULTS[status]
    if status not in (RESULTS.successful, RESULTS.worse_than_start, RESULTS.diverged):
        n, unk = stage.n_real, stage.unk
        message = why(message, np.asarray(stage.linearisation.r)[:n], stage.w[:n],
                      stage.where, unk.names, unk.log, stage.out.z, steps)
    elif status == RESULTS.diverged:
        k = int(np.argmax(np.abs(away)))
        message = f"{message} ({PARAM_NAMES[k]} ended at {ratio[k]:.3g} times its start)"
    elif status == RESULTS.worse_than_start:
        message = (f"{message}: 0.2 s ahead, the result scores {held['result']['score']:.3g} "
                   f"and its start {held['start']['score']:.3g} (sum of squared NRMSE over the "
                   f"two angles, {held['windows']} windows)")
    return status, message


def _away(model: Model, first: Model) -> tuple[np.ndarray, np.ndarray]:
    """Each base parameter's ratio to its start, and its log (a damping's only upwards: zero
    is a physical value of it)."""
    ratio = (np.asarray(model.params.to_vector(), dtype=float)
             / np.asarray(first.params.to_vector(), dtype=float))
    away = np.log(np.where(ratio > 0, ratio, 1e-300))
    away[4:] = np.maximum(away[4:], 0.0)
    return ratio, away


def ran_away(model: Model, first: Model) -> bool:
    """Whether a base parameter of `model` is further than a factor exp(`DIVERGE`) from
    `first`'s."""
    return not np.all(np.abs(_away(model, first)[1]) <= DIVERGE)


def _series(stage: Stage) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per experiment, the (segment, sample) indices of its weighted angle residuals in time
    order (segments are laid out in time order within an experiment)."""
    exp = np.asarray(stage.layout.exp)
    out = []
    for e in np.unique(exp):
        segs = np.flatnonzero(exp == e)
        s, k = np.nonzero(stage.w[segs] > 0)
        out.append((segs[s], k))
    return out


def warn_far(fit: ShootingFit, plan: Plan, reference, what: str) -> None:
    """A warning naming the parameters more than `FAR` times from the stated reference."""
    if reference is None:
        return
    ref = np.asarray(as_start(reference).params.to_vector(), dtype=float)
    theta = np.asarray(fit.theta, dtype=float)
    ratio = theta / np.where(ref != 0, ref, np.nan)
    far = [f"{n} {x:.3g} times the {what}'s" for n, x in zip(PARAM_NAMES, ratio, strict=True)
           if np.isfinite(x) and (x > FAR or x < 1 / FAR)]
    if far:
        warnings.warn(f"the result is far from its {what}: {', '.join(far)}.",
                      stacklevel=STACKLEVEL)


__all__ = ["fit_result", "ran_away", "warn_far", "FAR", "DIVERGE"]
