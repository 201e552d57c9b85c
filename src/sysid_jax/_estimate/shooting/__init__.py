"""Trajectory matching by multiple shooting: fit simulated angles to measured angles.

`fit_shooting` fits the model's quantities and each segment's initial state to the angles (never
velocities), continuity defects linking the segments; a success is a stationary point, physical,
and predicts held-out windows 0.2 s ahead no worse than its start. The delay stays in
[0, `max_delay`].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from ..._model.effects import Effect, get_effect
from ..._model.experiments import experiments
from ..._model.model import FurutaParams, Model
from ..._model.settings import moved_to
from ..._model.trajectory import Trajectory
from ..._simulate.segments import substeps_for
from ..result import refuse_unphysical
from ..unknowns import DELAY, leaf_names
from .layout import held_windows
from .outcome import fit_result, ran_away, warn_far
from .result import SHOOTING_NAMES, ConvergenceError, ShootingFit
from .settings import MultipleShooting
from .sharding import segment_mesh
from .stages import (
    Plan,
    choose_start,
    linked_layout,
    noise_variance,
    progress_sink,
    solve,
    warm_up,
)
from .start import as_start, candidates

#: The segment length [s] "auto" starts from (shorter where the model amplifies errors fast),
#: and the fewest samples a segment has at low rates.
SEGMENT, SEGMENT_SAMPLES = 0.25, 16
#: The segment length [s] "auto" tries once more with when the fit on its first segments
#: fails: a far start (a step that spins the arm up in a few samples and leaves the pendulum
#: swinging) can have a cost that shorter segments make convex enough to descend.
SHORTER = 0.1
#: The held-out windows' length [s].
WINDOW = 0.25


@moved_to(MultipleShooting, "solver", {"velocity_options": "velocity"})
def fit_shooting(
    data: Trajectory | Sequence[Trajectory],
    start: FurutaParams | Model | ShootingFit | None = None,
    *,
    solver: MultipleShooting = MultipleShooting(),  # noqa: B008 (immutable)
    effects: Sequence[str | Effect] = (),
    fixed: Sequence[str] = (),
    progress: bool | Callable[[str], None] = False,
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
    - `solver`: the settings (`MultipleShooting`: segments, tolerances, stages, objective,
      prior, delay, whether to raise, the devices the segments are split over).
    - `effects`: unmodelled effects to extend the model with (`Effect`s or names); their
      parameters are estimated too. "input_delay" means `estimate_delay=True`.
    - `fixed`: names (from `names`) held at their start values.
    - `progress`: True prints one labelled line per step on stderr; or a callable taking the
      line.

    **Returns:** a `ShootingFit`.

    **Raises:** `ConvergenceError` when the fit fails and `solver.throw`;
    `UnphysicalFitError` for a result no rig can have, unless `solver.allow_unphysical`.
    """
    if not isinstance(solver, MultipleShooting):
        raise TypeError(f"`solver` must be a sysid_jax.MultipleShooting, got "
                        f"{type(solver).__name__}.")
    trajs = experiments(data)
    effects = tuple(get_effect(e) for e in effects)
    if any(e.shifts_input for e in effects):
        solver = dataclasses.replace(solver, estimate_delay=True)
    found = candidates(start, trajs, effects, solver.delay, _interval(trajs))
    plan = _plan(trajs, next(iter(found.values())), solver, fixed, progress)
    # One layout for the fit: segments as short as the most unstable candidate needs.
    layout = linked_layout(plan, list(found.values()))
    first, source = choose_start(plan, found, layout)
    sigma2 = noise_variance(plan)
    earlier = _continued(start, trajs)
    if earlier is not None:  # on the earlier fit's segments, from its states: no warm-up
        model, source = first, "given, with its segment states"
        plan = dataclasses.replace(plan, held=earlier.layout.held)
        stage, steps, used, notes = solve(plan, model, first, sigma2, earlier.layout,
                                          np.asarray(earlier.segment_states))
    else:
        model, warm = warm_up(plan, first, sigma2, layout)
        if warm is not None and np.isfinite(warm.sigma2):
            sigma2 = max(sigma2, warm.sigma2)  # the prior weighed against what the data leave
        stage, steps, used, notes = solve(plan, model, first, sigma2, layout)
        stage, steps, used, notes = _shorter(plan, found, first, sigma2,
                                             (stage, steps, used, notes))
    fit = fit_result(plan, stage, steps, used, notes, source, first)
    prior = solver.prior
    warn_far(fit, plan, start if prior is None else prior,
             "prior" if prior is not None else "start")
    if solver.throw and not fit.converged:
        raise ConvergenceError(
            f"the shooting fit did not converge: {fit.message} Try a better `start`, shorter "
            "`segment`s, more `max_steps`, a `prior`, or a model with the effect these segments "
            "show (`diagnose`).", fit)
    return refuse_unphysical(fit, solver.allow_unphysical or not solver.throw)


def _interval(trajs: list[Trajectory]) -> float:
    """The first experiment's mean sample interval [s]."""
    return float(np.mean(np.diff(np.asarray(trajs[0].t))))


def _plan(trajs: list[Trajectory], model: Model, solver: MultipleShooting,
          fixed: Sequence[str], progress) -> Plan:
    """The names checked against the start `model`, and the settings every stage shares."""
    names = leaf_names(model)
    unknown = [f for f in fixed if f not in names]
    if unknown:
        raise ValueError(f"`fixed` names {unknown} are not among {names}.")
    max_delay, active = solver.max_delay, solver.active
    if abs(float(model.delay)) > max_delay:
        raise ValueError(f"the delay {float(model.delay)} s exceeds `max_delay`={max_delay}.")
    if active is not None:
        stray = [a for a in active if a not in names[6:]]
        if stray:
            raise ValueError(f"`active` names {stray} are not among {names[6:]}.")
    free = [n for n in names if n not in fixed and (n != DELAY or solver.estimate_delay)]
    on = np.array([1.0 if (names.index(n) < 6 or active is None or n in active) else 0.0
                   for n in free])
    dt = _interval(trajs)
    adaptive = solver.segment == "auto"
    seg_s = max(SEGMENT, SEGMENT_SAMPLES * dt) if adaptive else solver.segment
    delayed = bool(solver.estimate_delay or float(model.delay) != 0.0)
    return Plan(
        trajs=trajs, solver=solver, names=names, free=free, on=on, dt=dt, seg_s=seg_s,
        adaptive=adaptive, margin=int(np.ceil(max_delay / dt)) + 2 if delayed else 0,
        zoh=trajs[0].hold == "zoh", delayed=delayed,
        substeps=solver.substeps or substeps_for(dt, delayed),
        held=held_windows(trajs, dt, holdout=solver.holdout, seconds=WINDOW) if seg_s else (),
        prior=_prior_center(solver), sink=progress_sink(progress),
        mesh=segment_mesh(solver.devices))


def _prior_center(solver: MultipleShooting) -> tuple[np.ndarray, float] | None:
    """The prior's centre (the six parameters) and spread, checked; None without one."""
    if solver.prior is None:
        return None
    center = np.asarray(as_start(solver.prior).params.to_vector(), dtype=float)
    if not np.all(center > 0):
        raise ValueError("`prior` must have positive parameters (lab convention): a "
                         "log-normal prior is centred on them.")
    return center, solver.prior_spread


def _shorter(plan: Plan, found: dict[str, Model], first: Model, sigma2: float, done):
    """`done` (`stages.solve`'s result), or the same solve on segments of `SHORTER` s where
    "auto" segments failed (ran away, or stopped away from a stationary point) and those
    do not. Not in a search over `active` effects: its fits must share their segments (and
    their compiled solver) for their costs to compare."""
    stage, steps, _, _ = done
    shorter = max(SHORTER, SEGMENT_SAMPLES * plan.dt)
    if not (plan.adaptive and plan.solver.active is None and plan.seg_s > 1.5 * shorter
            and not (stage.stationary and not ran_away(stage.model, first))):
        return done
    short = dataclasses.replace(plan, seg_s=shorter)
    again = solve(short, first, first, sigma2, linked_layout(short, list(found.values())))
    if not (again[0].stationary and not ran_away(again[0].model, first)):
        return done
    why_not = "it ran away" if stage.stationary else "it stopped away from a stationary point"
    notes = [f"on segments of {plan.seg_s:g} s the fit failed ({why_not}); segments of "
             f"{shorter:g} s were used", *again[3]]
    return again[0], steps + again[1], again[2], notes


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


__all__ = ["ShootingFit", "ConvergenceError", "MultipleShooting", "fit_shooting",
           "SHOOTING_NAMES"]
