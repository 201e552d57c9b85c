"""Trajectory matching by multiple shooting: fit simulated angles to measured angles.

Each experiment is cut into segments with their own initial state (q, qd) (`layout`: their
lengths follow the model's local instability), simulated by `sysid_jax._simulate.segments`
and compared with the measured angles; continuity defects link consecutive segments
(`problem`). Levenberg-Marquardt (`sysid_jax._estimate.lm`) eliminates the segment states
with a Schur complement. The stages (`stages`): a warm-up on short unlinked segments, the
linked solve with restarts, and where linking never reaches a stationary point, the
prediction-error objective on the same segments unlinked. The fit keeps windows of the data
out and predicts them 0.2 s ahead from its start and from its result.

A result is a success when it is a stationary point of the cost (a Gauss-Newton step would
lower it by at most 1 % of one residual's variance), physical, and predicts the held-out
windows no worse than its start. The input delay is kept within [0, `max_delay`].
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from ..._model.effects import Effect, get_effect
from ..._model.model import PARAM_NAMES, FurutaParams, Model
from ..._model.trajectory import Trajectory
from ..._simulate.segments import substeps_for
from ..covariance import marginal_covariance, white
from ..result import refuse_unphysical
from ..unknowns import DELAY, leaf_names
from . import problem
from .result import (
    CONVERGED,
    DIVERGED,
    MAX_STEPS,
    MESSAGES,
    NONFINITE,
    SHOOTING_NAMES,
    STAGNATED,
    WORSE,
    ConvergenceError,
    ShootingFit,
    why,
)
from .stages import (
    Plan,
    Stage,
    choose_start,
    held_out_scores,
    linked_layout,
    noise_variance,
    progress_sink,
    restarted,
    run_stage,
    runaways,
    warm_up,
    worse_than_start,
)
from .start import as_start, candidates

#: The segment length [s] "auto" starts from (shorter where the model amplifies errors fast),
#: and the fewest samples a segment has at low rates.
SEGMENT, SEGMENT_SAMPLES = 0.25, 16
#: The segment length [s] "auto" tries once more with when the fit on its first segments
#: fails: a far start (a step that spins the arm up in a few samples and leaves the pendulum
#: swinging) can have a cost that shorter segments make convex enough to descend.
SHORTER = 0.1
#: A result this many times above or below the stated reference (prior or start) is named.
FAR = 3.0
#: A base parameter further than a factor exp(DIVERGE) from the start has run away (a
#: damping only upwards: zero is a physical value of it).
DIVERGE = 10.0
#: The share of each experiment the fit keeps out by default.
HOLDOUT = 0.15


def experiments(data) -> list[Trajectory]:
    """The experiments of `data` (one `Trajectory`, a batched one, or a list), checked, in the
    lab convention."""
    if isinstance(data, Trajectory):
        trajs = data.unpad() if data.batch_shape else [data]
    else:
        trajs = list(data)
    if not trajs:
        raise ValueError("`data` holds no experiments.")
    for i, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise TypeError(f"experiment {i} of `data` is a {type(tr).__name__}, not a Trajectory.")
        if tr.batch_shape:
            raise ValueError(f"experiment {i} of `data` is batched; pass a list of single ones.")
        if tr.n_samples < 10:
            raise ValueError(f"experiment {i} has {tr.n_samples} samples; the fit needs >= 10.")
    holds = {tr.hold for tr in trajs}
    if len(holds) != 1:
        raise ValueError(f"all experiments must share one `hold`, got {sorted(holds)}.")
    return [tr.to_lab() for tr in trajs]


def _checked(segment, max_steps, objective, holdout, prior_spread) -> None:
    if segment is not None and segment != "auto" and not (
            isinstance(segment, int | float) and segment > 0):
        raise ValueError(
            f"`segment` must be a positive length in seconds, 'auto' or None, got {segment!r}.")
    if not max_steps >= 1:
        raise ValueError(f"`max_steps` must be at least 1, got {max_steps}.")
    if objective not in ("auto", "linked", "prediction"):
        raise ValueError(f"`objective` must be 'auto', 'linked' or 'prediction', got "
                         f"{objective!r}.")
    if not 0 <= holdout < 0.5:
        raise ValueError(f"`holdout` must be in [0, 0.5), got {holdout}.")
    if not prior_spread > 0:
        raise ValueError(f"`prior_spread` must be positive, got {prior_spread}.")


def _plan(trajs, model: Model, *, fixed, estimate_delay, active, segment, max_delay,
          substeps, continuity_weight, velocity, velocity_options, rtol, atol, max_steps,
          progress, holdout, prior, prior_spread) -> Plan:
    """The names checked against the start `model`, and the settings every stage shares."""
    from .layout import held_windows

    names = leaf_names(model)
    unknown = [f for f in fixed if f not in names]
    if unknown:
        raise ValueError(f"`fixed` names {unknown} are not among {names}.")
    if abs(float(model.delay)) > max_delay:
        raise ValueError(f"the delay {float(model.delay)} s exceeds `max_delay`={max_delay}.")
    if active is not None:
        stray = [a for a in active if a not in names[6:]]
        if stray:
            raise ValueError(f"`active` names {stray} are not among {names[6:]}.")
    free = [n for n in names if n not in fixed and (n != DELAY or estimate_delay)]
    on = np.array([1.0 if (names.index(n) < 6 or active is None or n in active) else 0.0
                   for n in free])
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    adaptive = segment == "auto"
    seg_s = max(SEGMENT, SEGMENT_SAMPLES * dt) if adaptive else segment
    delayed = bool(estimate_delay or float(model.delay) != 0.0)
    center = None
    if prior is not None:
        center = (np.asarray(as_start(prior).params.to_vector(), dtype=float), prior_spread)
        if not np.all(center[0] > 0):
            raise ValueError("`prior` must have positive parameters (lab convention): a "
                             "log-normal prior is centred on them.")
    return Plan(
        trajs=trajs, names=names, free=free, on=on, dt=dt, seg_s=seg_s, adaptive=adaptive,
        margin=int(np.ceil(max_delay / dt)) + 2 if delayed else 0,
        zoh=trajs[0].hold == "zoh", delayed=delayed,
        substeps=substeps or substeps_for(dt, delayed), max_delay=max_delay,
        continuity_weight=continuity_weight, velocity=velocity,
        velocity_options=velocity_options, rtol=rtol, atol=atol, max_steps=max_steps,
        held=held_windows(trajs, dt, holdout=holdout, seconds=0.25) if seg_s else (),
        prior=center, sink=progress_sink(progress))


def fit_shooting(
    data: Trajectory | Sequence[Trajectory],
    *,
    start: FurutaParams | Model | None = None,
    segment: float | str | None = "auto",
    fixed: Sequence[str] = (),
    delay: float | None = None,
    estimate_delay: bool = False,
    max_delay: float = 0.05,
    continuity_weight: float = 10.0,
    velocity: str = "savgol",
    velocity_options: dict | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-6,
    max_steps: int = 100,
    progress: bool | Callable[[str], None] = False,
    throw: bool = True,
    weak_threshold: float = 1e6,
    hac_lags: int = 20,
    warmup: tuple[float, int] | None = (0.1, 25),
    effects: Sequence[str | Effect] = (),
    active: Sequence[str] | None = None,
    restarts: int = 2,
    substeps: int | None = None,
    allow_unphysical: bool = False,
    objective: str = "auto",
    holdout: float = HOLDOUT,
    prior: FurutaParams | Model | None = None,
    prior_spread: float = 0.5,
) -> ShootingFit:
    """Identify the parameters (and delay, and effects) by multiple shooting on the angles.

    Needs `jax.config.update("jax_enable_x64", True)` for the accuracy quoted in the tests.

    **Arguments:**

    - `data`: one `Trajectory`, a batched one, or a list of experiments of one rig (fitted
      jointly: shared parameters, own segment states). Velocities are not needed; `qd`, when
      present, only initialises the segment states.
    - `start`: starting point: `FurutaParams`, a `Model` (its delay and effect values start
      those too), or a fit result (a `ShootingFit` of the same data: its segments and their
      states too, without a warm-up); default the better of the energy fit and a regression
      of the equations of motion (`start` module).
    - `segment`: segment length [s]; "auto" (at most 0.25 s and at least 16 samples, shorter
      where the model amplifies errors by more than e: the pendulum near upright; tried once
      more on segments of 0.1 s when the fit on those fails, a note says so, except with
      `active`, whose searches compare fits on the same segments); None fits
      each experiment by single shooting.
    - `fixed`: names (from `names`) held at their start values.
    - `delay`, `estimate_delay`, `max_delay`: input delay [s] (default: the start's, else 0),
      whether to estimate it (within [0, `max_delay`]), and the largest delay supported [s].
    - `continuity_weight`: penalty weight of the continuity defects (relative to one segment's
      worth of angle residuals; larger enforces continuity more tightly).
    - `velocity`, `velocity_options`: estimator for the initial segment velocities.
    - `rtol`, `atol`: the solver has stalled when an accepted step lowers the cost by less
      than `rtol` relative and moves no parameter by more than `atol` relative (the delay by
      `atol` samples, an effect parameter by `atol` of its scale) away from a stationary
      point.
    - `max_steps`: Levenberg-Marquardt steps per stage.
    - `progress`: True prints one labelled line per step on stderr; or a callable taking the
      line.
    - `throw`: raise `ConvergenceError` when the fit fails (else return the result code).
    - `allow_unphysical`: keep a result no real rig can have (`sysid_jax.check_physical`)
      instead of raising `UnphysicalFitError`; labelled (`fit.physical` False). Implied by
      `throw=False`.
    - `weak_threshold`: relative singular value (of the column-scaled marginal information)
      below which a direction counts as undetermined (infinite standard deviation, a warning).
    - `hac_lags`: bandwidth [samples] of the Newey-West correction in `covariance_hac`.
    - `warmup`: (segment length [s], segments per experiment) of a first fit on short
      unlinked segments that brings a poor start near the optimum; None to skip.
    - `effects`: unmodelled effects to extend the model with (`Effect`s or names); their
      parameters are estimated too. "input_delay" means `estimate_delay=True`.
    - `active`: names of the effect parameters (and "input_delay") to estimate; the others
      are held at their start values. Unlike `fixed`, changing `active` reuses the compiled
      solver, which is what a search over candidate effects wants. Default: all.
    - `restarts`: how often a solve that stops away from a stationary point is restarted.
    - `substeps`: solver steps per sample interval (default `substeps_for(dt)`).
    - `objective`: "linked" (multiple shooting), "prediction" (unlinked segments, each from
      its own fitted state: a multi-step prediction error) or "auto" (linked, and the
      prediction error where linking does not reach a stationary point; `fit.objective`
      says which).
    - `holdout`: the share of each experiment kept out of the fit, in windows of 0.25 s,
      that the result must predict no worse than its start (0: none).
    - `prior`, `prior_spread`: a log-normal prior on the six parameters, centred on `prior`
      (`FurutaParams`, a `Model` or a fit) with a standard deviation of `prior_spread` in
      log units; the covariance includes its information.

    **Returns:** a `ShootingFit`.
    """
    trajs = experiments(data)
    effects = tuple(get_effect(e) for e in effects)
    if any(e.shifts_input for e in effects):
        estimate_delay = True
    _checked(segment, max_steps, objective, holdout, prior_spread)
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    found = candidates(start, trajs, effects, delay, dt)
    plan = _plan(trajs, next(iter(found.values())), fixed=fixed,
                 estimate_delay=estimate_delay, active=active, segment=segment,
                 max_delay=max_delay, substeps=substeps,
                 continuity_weight=continuity_weight, velocity=velocity,
                 velocity_options=velocity_options, rtol=rtol, atol=atol, max_steps=max_steps,
                 progress=progress, holdout=holdout, prior=prior, prior_spread=prior_spread)
    # One layout for the fit: segments as short as the most unstable candidate needs.
    layout = linked_layout(plan, list(found.values()))
    first, source = choose_start(plan, found, layout)
    sigma2 = noise_variance(plan)
    earlier = _continued(start, trajs)
    if earlier is not None:  # on the earlier fit's segments, from its states: no warm-up
        model, source = first, "given, with its segment states"
        plan = dataclasses.replace(plan, held=earlier.layout.held)
    else:
        model, warm = warm_up(plan, first, warmup, sigma2, layout)
        if warm is not None and np.isfinite(warm.sigma2):
            sigma2 = max(sigma2, warm.sigma2)  # the prior weighed against what the data leave
    stage, steps, used, notes = _solve(plan, model, first, objective, restarts, sigma2,
                                       layout, earlier)
    shorter = max(SHORTER, SEGMENT_SAMPLES * plan.dt)
    # Not in a search over `active` effects: its fits must share their segments (and their
    # compiled solver) for their costs to compare.
    if (plan.adaptive and earlier is None and active is None and plan.seg_s > 1.5 * shorter
            and not (stage.stationary and not ran_away(stage.model, first))):
        short = dataclasses.replace(plan, seg_s=shorter)
        again = _solve(short, first, first, objective, restarts, sigma2,
                       linked_layout(short, list(found.values())))
        if again[0].stationary and not ran_away(again[0].model, first):
            why_not = ("it ran away" if stage.stationary else
                       "it stopped away from a stationary point")
            stage, steps, used = again[0], steps + again[1], again[2]
            notes = [f"on segments of {plan.seg_s:g} s the fit failed ({why_not}); segments "
                     f"of {shorter:g} s were used", *again[3]]
    fit = _result(plan, stage, steps, used, notes, source, first,
                  weak_threshold=weak_threshold, hac_lags=hac_lags)
    _warn_far(fit, plan, start if prior is None else prior, "prior" if prior is not None
              else "start")
    if throw and not fit.converged:
        raise ConvergenceError(
            f"the shooting fit did not converge: {fit.message} Try a better `start`, shorter "
            "`segment`s, more `max_steps`, a `prior`, or a model with the effect these segments "
            "show (`diagnose`).", fit)
    return refuse_unphysical(fit, allow_unphysical or not throw)


def _continued(start, trajs) -> ShootingFit | None:
    """`start` when it is a shooting fit of these data (its segments fit them), else None."""
    if not isinstance(start, ShootingFit) or start.layout is None:
        return None
    layout = start.layout
    if max(layout.exp) >= len(trajs) or any(
            s0 + m >= trajs[e].n_samples for e, s0, m in zip(layout.exp, layout.start,
                                                              layout.length, strict=True)):
        return None
    return start


def _solve(plan: Plan, model: Model, first: Model, objective: str, restarts: int,
           sigma2: float, layout, earlier: ShootingFit | None = None
           ) -> tuple[Stage, int, str, list[str]]:
    """The linked solve on `layout` with its restarts, or the prediction-error one (module
    doc); the stage kept, the steps taken, the objective used and notes on the way there.
    With an `earlier` fit, on its segments and from its states."""
    layout = layout if earlier is None else earlier.layout
    states = None if earlier is None else np.asarray(earlier.segment_states)
    if objective == "prediction":
        layout = layout.unlinked()
    kind = 3 if objective == "prediction" else 1
    stage = run_stage(plan, model, layout, kind, plan.rtol, plan.atol, sigma2, states=states)
    if stage.status == NONFINITE and model is not first:
        # The warm-up's parameters cannot simulate the long segments: start from the start.
        stage = run_stage(plan, first, layout, kind, plan.rtol, plan.atol, sigma2)
    stage, steps = restarted(plan, layout, stage, first, restarts, sigma2, kind=max(kind, 2))
    if not stage.stationary and model is not first:
        # The warm-up's point led astray (a pendulum held upright can drift into a sluggish
        # basin on short segments): the same solve from the start itself.
        other = run_stage(plan, first, layout, kind, plan.rtol, plan.atol, sigma2,
                          states=states)
        other, more = restarted(plan, layout, other, first, restarts, sigma2,
                                kind=max(kind, 2))
        steps += more
        if other.stationary or other.cost < stage.cost:
            stage = other
    again = runaways(plan, layout, stage, first, sigma2, max(kind, 2))
    if again is not stage:
        stage, steps = again, steps + again.steps
    used = "prediction error" if objective == "prediction" else "linked"
    notes = []
    if objective == "auto" and not stage.stationary and any(layout.linked):
        # From the warm-up's point (itself a prediction-error fit, on short segments), not
        # from where linking stalled.
        pem = run_stage(plan, model, layout.unlinked(), 3, plan.rtol, plan.atol, sigma2)
        pem, more = restarted(plan, layout.unlinked(), pem, first, min(restarts, 1), sigma2,
                              kind=3)
        why_linked = MESSAGES[_code(stage)]
        if pem.stationary:
            notes.append(f"linking did not reach a stationary point ({why_linked}); the "
                         "prediction-error objective (unlinked segments, each from its own "
                         "fitted state) was used instead")
            return pem, more, "prediction error", notes
        notes.append(f"the prediction-error objective (unlinked segments) did not reach a "
                     f"stationary point either ({MESSAGES[_code(pem)]})")
    return stage, steps, used, notes


def _code(stage: Stage) -> int:
    if stage.stationary:
        return CONVERGED
    return {1: MAX_STEPS, 2: STAGNATED, 3: NONFINITE}.get(stage.status, STAGNATED)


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


def _result(plan: Plan, stage: Stage, steps: int, objective: str, notes: list[str],
            source: str, first: Model, *, weak_threshold: float, hac_lags: int
            ) -> ShootingFit:
    """The `ShootingFit` of the kept solve: covariances, residual statistics, held-out
    check, outcome and message."""
    from .stages import _prior

    seg, unk, out = stage.seg, stage.unk, stage.out
    lin = stage.linearisation
    cost, r, c, A, B, F, Yz = lin.cost, lin.r, lin.c, lin.A, lin.B, lin.F, lin.Yz
    _, weight = _prior(plan, unk, stage.sigma2 if plan.prior is not None else 1.0)
    r_ang = np.asarray(r)
    defect = np.asarray(c)
    on_free = [k for k, o in enumerate(plan.on) if o]
    n_ang = int(np.sum(stage.w))
    cov, cov_hac, weak, barely = marginal_covariance(
        np.asarray(F), np.asarray(Yz), np.asarray(A), np.asarray(B), r_ang,
        active=on_free, dtheta=np.asarray(unk.physical_step(out.z)), free_names=unk.names,
        all_names=plan.names, n_ang=2 * n_ang, n_exp=len(plan.trajs),
        threshold=weak_threshold, hac_lags=hac_lags, series=_series(stage),
        relative=np.asarray(unk.log, dtype=bool), prior=weight,
    )
    std_kind = "iid" if white([r_ang[s, k] for s, k in _series(stage)], hac_lags) else "hac"
    if weak:
        warnings.warn(
            "the data cannot determine these parameter combinations (their standard deviations "
            f"are reported as infinite): {'; '.join(weak)}.", stacklevel=3)
    if barely:
        warnings.warn(
            f"the data barely determine {', '.join(barely)}: each one's whole effect on the "
            "angles is below the noise the fit leaves (its residuals' RMS), so small "
            "systematic errors shift it by its own size; its standard deviation is widened to "
            "a factor e (and the "
            "others' by what leans on it).", stacklevel=3)
    model = stage.model
    held = held_out_scores(plan, {"start": first, "result": model})
    status = _code(stage)
    ratio, away = _away(model, first)
    if not np.all(np.abs(away) <= DIVERGE):
        status = DIVERGED
    elif status == CONVERGED and worse_than_start(held):
        status = WORSE
    pressed = _pressed_delay(plan, stage)
    if pressed:
        notes = [*notes, pressed]
    for note in notes:  # what a user of the result must know, said once
        warnings.warn(note[0].upper() + note[1:] + ".", stacklevel=3)
    message = MESSAGES[status]
    if status not in (CONVERGED, WORSE, DIVERGED):
        n = stage.n_real
        message = why(message, r_ang[:n], stage.w[:n], stage.where, unk.names, unk.log, out.z,
                      steps)
    elif status == DIVERGED:
        k = int(np.argmax(np.abs(away)))
        message = f"{message} ({PARAM_NAMES[k]} ended at {ratio[k]:.3g} times its start)"
    elif status == WORSE:
        message = (f"{message}: 0.2 s ahead, the result scores {held['result']['score']:.3g} "
                   f"and its start {held['start']['score']:.3g} (sum of squared NRMSE over the "
                   f"two angles, {held['windows']} windows)")
    layout = stage.layout
    return ShootingFit(
        model=model,
        covariance=jnp.asarray(cov),
        covariance_hac=jnp.asarray(cov_hac),
        segment_states=jnp.asarray((np.asarray(seg.X0) + np.asarray(out.x)
                                    * problem.XSCALE[None, :])[:stage.n_real]),
        cost=jnp.asarray(cost),
        residual_rms=jnp.asarray(np.sqrt(np.sum(r_ang**2) / max(2 * n_ang, 1))),
        continuity_rms=jnp.asarray(np.sqrt(np.mean(defect**2)) if defect.size else 0.0),
        n_steps=steps, result=status, message=message,
        estimated=tuple(unk.names[k] for k in on_free), weak=tuple(weak), barely=tuple(barely),
        segment_samples=int(max(layout.length)), names=plan.names, objective=objective,
        stationarity=stage.stationarity, held_out=held, start=source,
        prior=None if plan.prior is None else {
            "center": dict(zip(PARAM_NAMES, map(float, plan.prior[0]), strict=True)),
            "spread": float(plan.prior[1])},
        notes=tuple(notes), layout=layout, std_kind=std_kind)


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


def _warn_far(fit: ShootingFit, plan: Plan, reference, what: str) -> None:
    """A warning naming the parameters more than `FAR` times from the stated reference."""
    if reference is None:
        return
    ref = np.asarray(as_start(reference).params.to_vector(), dtype=float)
    theta = np.asarray(fit.theta, dtype=float)
    ratio = theta / np.where(ref != 0, ref, np.nan)
    far = [f"{n} {x:.3g} times the {what}'s" for n, x in zip(PARAM_NAMES, ratio, strict=True)
           if np.isfinite(x) and (x > FAR or x < 1 / FAR)]
    if far:
        warnings.warn(f"the result is far from its {what}: {', '.join(far)}.", stacklevel=3)


__all__ = ["ShootingFit", "ConvergenceError", "fit_shooting", "SHOOTING_NAMES", "experiments"]
