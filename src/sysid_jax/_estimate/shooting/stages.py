"""The stages of one shooting fit: warm-up, linked solve, restarts, the prediction-error
fallback, and the held-out check.

A warm-up on short unlinked segments; the linked solve, restarted from freshly fitted states with
a growing pull towards its start; the same segments unlinked where linking never reaches a
stationary point; a result that predicts the held-out windows worse than its start fails.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ..._model.model import FurutaParams, Model
from ..._model.trajectory import Trajectory
from ..._signals.quantise import encoder_step
from .. import lm as lm
from ..covariance import pinv_scaled
from ..unknowns import DELAY, Unknowns, make_unknowns
from . import problem
from .layout import Layout, cut, growth_rates, segment_layout
from .result import RESULTS
from .settings import MultipleShooting
from .sharding import spread
from .start import simulable

#: A result is stationary when a Gauss-Newton step would still lower the cost by at most this
#: share of one angle residual's variance (the parameters are then within about a tenth of a
#: standard deviation of the stationary point).
STATIONARY = 0.01
#: Directions whose relative singular value (of the column-scaled information) is below
#: 1 / WEAK are undetermined (`fit_shooting`'s default `weak_threshold`): they do not count
#: against stationarity.
WEAK = 1e6
#: Angle residuals [rad] below which the data are fitted beyond any sensor's resolution (a
#: simulation's exact angles, left with the integrator's error): converged.
FLOOR = 1e-9
#: The restarts' pull towards their start, relative to the largest diagonal entry of the
#: information there; each further restart multiplies it by `PULL_GROWTH`.
PULL, PULL_GROWTH = 1e-6, 1e3
#: A base parameter stays within exp(+-LOG_BOX) of its start (inside the unknowns' own
#: clip, so that its gradient never vanishes) and changes by at most a factor
#: exp(LOG_STEP) in one step.
LOG_BOX, LOG_STEP = 20.0, 1.0
#: A base parameter that ends more than a factor exp(RUNAWAY) from its start is tried again
#: from its start (`runaways`).
RUNAWAY = 3.0
#: Horizon and state window [s] of the held-out check (the diagnosis's).
HORIZON, OBSERVE = 0.2, 0.05
#: A result whose held-out score exceeds its start's by this factor, with a per-window z
#: above `WORSE_Z`, is worse than its start.
WORSE_FACTOR, WORSE_Z = 1.05, 2.0


@dataclass(frozen=True)
class Plan:
    """What every stage of one fit shares: the data, the unknowns, the simulation, the
    solver settings (`solver`, checked against the data and the start) and the devices'
    mesh the segments are split over (`sharding.segment_mesh`; None: one device)."""

    trajs: list[Trajectory]
    solver: MultipleShooting
    names: tuple[str, ...]
    free: list[str]
    on: np.ndarray
    dt: float
    seg_s: float | None
    adaptive: bool
    margin: int
    zoh: bool
    delayed: bool
    substeps: int
    held: tuple
    prior: tuple[np.ndarray, float] | None
    sink: Callable[[str], None] | None
    mesh: Mesh | None = None


@dataclass(frozen=True)
class Stage:
    """One Levenberg-Marquardt solve: its segments, unknowns, layout and outcome."""

    seg: problem.Segments
    unk: Unknowns
    layout: Layout
    out: lm.LMResult
    gz: np.ndarray
    n_res: int
    where: list
    w: np.ndarray
    X0: np.ndarray  # (S, 4) the segments' initial states from the data, on the host
    n_real: int
    cost: float  # at the result: the data's and the prior's, without a restart's pull
    free: np.ndarray  # per unknown, 1 where estimated and not pressed against a bound
    prior_mean: np.ndarray
    prior_weight: np.ndarray

    @property
    def status(self) -> lm.RESULTS:
        return self.out.result

    @property
    def steps(self) -> int:
        return int(self.out.steps)

    @property
    def model(self) -> Model:
        return self.unk.to_model(self.out.z)

    @property
    def sigma2(self) -> float:
        """The residual variance at the result (data and prior)."""
        return 2.0 * self.cost / max(self.n_res, 1) if np.isfinite(self.cost) else np.inf

    @functools.cached_property
    def linearisation(self) -> problem.Linearisation:
        """The Gauss-Newton linearisation at the result (`problem.final`)."""
        return problem.final(self.seg, self.unk, self.out.z, self.out.x)

    @functools.cached_property
    def stationarity(self) -> float:
        """The cost a Gauss-Newton step would remove, in units of one residual's variance,
        over the directions the data determine (the parameters' part through the
        pseudo-inverse of their marginal information with the prior, as the covariance
        has it): an undetermined direction that drifts without changing the cost does not
        make a point less stationary. Unknowns held, or pressed against their bounds, are
        left out."""
        if not np.isfinite(self.cost):
            return np.inf
        lin = self.linearisation
        free = np.flatnonzero(self.free)
        F = np.asarray(lin.F)[np.ix_(free, free)] + np.diag(self.prior_weight[free])
        g = np.asarray(lin.g)[free] + (self.prior_weight * (np.asarray(self.out.z)
                                                            - self.prior_mean))[free]
        dec = float(lin.states_decrement)
        if free.size and np.all(np.isfinite(F)) and np.all(np.isfinite(g)):
            inv = pinv_scaled(F, WEAK)[0]
            dec += 0.5 * float(g @ inv @ g)
        elif free.size:
            return np.inf
        return dec / max(self.sigma2, 1e-300)

    @property
    def stationary(self) -> bool:
        """Stationary for the fit's own cost (a restart's solve converges for its cost with
        the pull, which the result does not keep)."""
        return self.stationarity <= STATIONARY or self.sigma2 <= FLOOR**2


_STAGE_NAMES = {0: "warm-up", 1: "linked", 2: "restart", 3: "prediction error"}


def progress_sink(progress) -> Callable[[str], None] | None:
    if progress is True:
        return lambda line: print(line, file=sys.stderr, flush=True)
    return progress or None


def noise_variance(plan: Plan) -> float:
    """The angles' noise variance the prior is weighed against: the encoder's quantisation
    (step^2 / 12), else 1 mrad^2."""
    steps = [encoder_step(np.asarray(tr.q)) for tr in plan.trajs]
    step = max(steps) if steps else 0.0
    return step**2 / 12.0 if step > 0 else 1e-6


def _bounds(plan: Plan, unk: Unknowns) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z's box and step cap: the delay within [0, max_delay]; a base parameter within
    exp(+-`LOG_BOX`) of its start, by at most a factor exp(`LOG_STEP`) per step."""
    log = np.asarray(unk.log, dtype=bool)
    lower = np.where(log, -LOG_BOX, -np.inf)
    upper = np.where(log, LOG_BOX, np.inf)
    cap = np.where(log, LOG_STEP, np.inf)
    if DELAY in unk.names:
        k = unk.names.index(DELAY)
        d0 = float(unk.start.delay)
        lower[k] = (0.0 - d0) / plan.dt
        upper[k] = (plan.solver.max_delay - d0) / plan.dt
    return lower, upper, cap


def prior_terms(plan: Plan, unk: Unknowns, sigma2: float) -> tuple[np.ndarray, np.ndarray]:
    """The prior's (mean, weight) in z: for each free base parameter, log(center / start)
    and sigma2 / spread^2 (the data's cost is in rad^2, not in units of its noise)."""
    mean = np.zeros(unk.size)
    weight = np.zeros(unk.size)
    if plan.prior is None:
        return mean, weight
    center, spread = plan.prior
    theta = np.asarray(unk.start.params.to_vector(), dtype=float)
    for k, name in enumerate(unk.names):
        if k < 6 and name in plan.names[:6]:
            i = plan.names.index(name)
            mean[k] = np.log(center[i] / theta[i])
            weight[k] = sigma2 / spread**2
    return mean, weight


def _segments(plan: Plan, layout: Layout) -> tuple:
    """The data of `layout`'s segments (`layout.Cut`) and their compiled problem."""
    mesh = plan.mesh
    c = cut(plan.trajs, layout, plan.margin, plan.solver.velocity,
            multiple=1 if mesh is None else mesh.size)
    seg = problem.segments(c, np.asarray(layout.linked, dtype=float), margin=plan.margin,
                           zoh=plan.zoh, delayed=plan.delayed, substeps=plan.substeps,
                           continuity_weight=plan.solver.continuity_weight, mesh=mesh)
    return c, seg


def run_stage(plan: Plan, model: Model, layout: Layout, stage: int, ftol: float, xtol: float,
              sigma2: float, crawl: float = 3e-3, pull: float = 0.0,
              states: np.ndarray | None = None) -> Stage:
    """One solve of `layout`'s segments from `model`, states first fitted to the data (or
    from `states`, (segments, 4), those of an earlier fit on the same layout)."""
    c, seg = _segments(plan, layout)
    unk = make_unknowns(model, plan.free, plan.dt)
    if states is not None:
        states = np.concatenate([np.asarray(states), c.X0[len(states):]])  # empty rows
        x0 = (states - c.X0) / problem.XSCALE[None, :]
        x0 = jnp.asarray(x0) if plan.mesh is None else spread(plan.mesh, x0)
    else:
        observe = min(int(c.t.shape[1]) - 1, max(8, int(round(0.05 / plan.dt))))
        x0 = problem.refine_states(seg, unk, jnp.zeros(unk.size), observe)
    lower, upper, cap = _bounds(plan, unk)
    mean, weight = prior_terms(plan, unk, sigma2)
    n_res = 2 * c.n_ang
    sink = plan.sink
    if sink is not None:
        def emit(st, step, cost, lam, ok):
            sink(f"shooting [{_STAGE_NAMES[st]}] step {step:3d}  cost {cost:.6e}  "
                 f"damping {lam:.1e}{'' if ok else '  (rejected)'}")
        problem.SINK[0] = emit
    try:
        out, _, gz, cost = problem.solve(
            seg, unk, x0, jnp.asarray(plan.on), jnp.asarray(stage), jnp.asarray(crawl),
            jnp.asarray(mean), jnp.asarray(weight), jnp.asarray(pull), jnp.asarray(lower),
            jnp.asarray(upper), jnp.asarray(cap), jnp.asarray(STATIONARY * 2.0 / max(n_res, 1)),
            jnp.asarray(0.5 * n_res * FLOOR**2), plan.solver.max_steps,
            ftol, xtol, sink is not None)
        out, gz, cost = jax.block_until_ready((out, gz, cost))
    finally:
        problem.SINK[0] = None
    free = np.asarray(plan.on) * (1.0 - np.asarray(lm.pressed(out.z, jnp.asarray(gz),
                                                               jnp.asarray(lower),
                                                               jnp.asarray(upper))))
    return Stage(seg, unk, layout, out, np.asarray(gz), n_res, c.where, c.w, c.X0,
                 c.n_real, float(cost), free, mean, weight)


def choose_start(plan: Plan, found: dict[str, Model], layout: Layout
                 ) -> tuple[Model, str]:
    """The candidate start with the lowest data cost on the linked segments of `layout` (the
    fit's own), each segment's state first fitted to its angles (the cost the fit then
    lowers); one candidate is returned as it is."""
    if len(found) == 1:
        (name, model), = found.items()
        return model, name
    costs = linked_costs(plan, layout, found)
    name = min(costs, key=costs.get)
    return found[name], name


def linked_costs(plan: Plan, layout: Layout, models: dict[str, Model]) -> dict[str, float]:
    """Each model's data cost on the linked segments of `layout`, each segment's state first
    fitted to its angles (inf where it cannot be simulated)."""
    c, seg = _segments(plan, layout)
    observe = min(int(c.t.shape[1]) - 1, max(8, int(round(0.05 / plan.dt))))
    costs = {}
    for name, model in models.items():
        unk = make_unknowns(model, plan.free, plan.dt)
        x = problem.refine_states(seg, unk, jnp.zeros(unk.size), observe)
        cost = float(problem.cost_at(seg, unk, x))
        costs[name] = cost if np.isfinite(cost) else np.inf
    return costs


def linked_layout(plan: Plan, models: list[Model], *, max_seconds: float | None = None,
                  linked: bool = True, sparse: int | None = None) -> Layout:
    """The segments of `plan`'s data; with adaptive lengths (`segment="auto"`), the growth
    rate is the largest of `models`' at each sample (the shortest segments any of them
    needs)."""
    growth = None
    if plan.adaptive:
        rates = [growth_rates(plan.trajs, m, plan.solver.velocity) for m in models]
        growth = [np.max(np.stack(per), axis=0) for per in zip(*rates, strict=True)]
    seconds = plan.seg_s if max_seconds is None else max_seconds
    return segment_layout(plan.trajs, plan.dt, max_seconds=seconds, growth=growth,
                          held=plan.held, linked=linked, sparse=sparse)


def warm_up(plan: Plan, model: Model, sigma2: float, layout: Layout
            ) -> tuple[Model, Stage | None]:
    """The parameters after a fit on short, unlinked segments spread over the data (at most
    ~500 in all, at least 2 per experiment); `model` itself when there is none, when it fails,
    or when its result costs more than `model` on the linked segments of `layout` (a
    short-horizon fit of a pendulum held upright can drift into a sluggish basin). Its
    segments and their number: `plan.solver.warmup`."""
    warmup = plan.solver.warmup
    if warmup is None or plan.seg_s is None or not warmup[0] * 1.5 < plan.seg_s:
        return model, None
    per = max(2, min(int(warmup[1]), -(-500 // len(plan.trajs))))
    layout = linked_layout(plan, [model], max_seconds=warmup[0], linked=False, sparse=per)
    stage = run_stage(plan, model, layout, 0, 1e-4, 1e-3, sigma2)
    if stage.status == lm.RESULTS.nonfinite or not np.all(np.isfinite(np.asarray(stage.out.z))):
        return model, stage
    costs = linked_costs(plan, layout, {"start": model, "warm-up": stage.model})
    return (stage.model if costs["warm-up"] <= costs["start"] else model), stage


def restarted(plan: Plan, layout: Layout, stage: Stage, first: Model, restarts: int,
              sigma2: float, kind: int = 2) -> tuple[Stage, int]:
    """Up to `restarts` new solves while `stage` is not stationary; the last solve and the
    steps taken by all from `stage` on."""
    steps = stage.steps
    for k in range(restarts):
        if stage.stationary:
            break
        if stage.status != lm.RESULTS.nonfinite:
            # From where the solve stopped, inertias raised where its time constants fell
            # below what the fixed-step simulator resolves (10 samples; a real log whose
            # model lacks an effect can drive the arm inertia towards zero).
            m = stage.model
            theta = simulable(np.asarray(m.params.to_vector(), dtype=float), plan.dt)
            model = Model(FurutaParams.from_vector(theta), m.delay, m.effects)
        else:
            model = first
        # Each restart holds the directions the data barely determine near its start (a pull,
        # 1000 times stronger each time: such a crawl is an ill-posed valley). The last try
        # may crawl to the end of its budget; earlier ones stop crawling early.
        stage = run_stage(plan, model, layout, kind, plan.solver.rtol, plan.solver.atol, sigma2,
                          crawl=0.0 if k == restarts - 1 else 3e-3,
                          pull=PULL * PULL_GROWTH**k)
        steps += stage.steps
    return stage, steps


def runaways(plan: Plan, layout: Layout, stage: Stage, first: Model, sigma2: float,
             kind: int) -> Stage:
    """`stage`, or a solve from it with the base parameters that ran away (by more than a
    factor exp(`RUNAWAY`) from their start, as a barely determined damping can while the
    others are still far) put back at their start, whichever ends at the lower cost."""
    z = np.asarray(stage.out.z)
    log = np.asarray(stage.unk.log, dtype=bool)
    far = [k for k in range(z.size) if log[k] and abs(z[k]) > RUNAWAY]
    if not far or stage.status == lm.RESULTS.nonfinite:
        return stage
    theta = np.array(stage.model.params.to_vector(), dtype=float)
    start = np.asarray(first.params.to_vector(), dtype=float)
    for k in far:
        i = plan.names.index(stage.unk.names[k])
        theta[i] = start[i]
    m = stage.model
    again = run_stage(plan, Model(FurutaParams.from_vector(theta), m.delay, m.effects), layout,
                      kind, plan.solver.rtol, plan.solver.atol, sigma2)
    return again if again.cost < stage.cost else stage


def solve(plan: Plan, model: Model, first: Model, sigma2: float, layout: Layout,
          states: np.ndarray | None = None) -> tuple[Stage, int, str, list[str]]:
    """The linked solve on `layout` with its restarts, or the prediction-error one (module
    doc), by `plan.solver.objective`; the stage kept, the steps taken, the objective used and
    notes on the way there. With `states`, from an earlier fit's segment states on `layout`."""
    objective, restarts = plan.solver.objective, plan.solver.restarts
    rtol, atol = plan.solver.rtol, plan.solver.atol
    if objective == "prediction":
        layout = layout.unlinked()
    kind = 3 if objective == "prediction" else 1
    stage = run_stage(plan, model, layout, kind, rtol, atol, sigma2, states=states)
    if stage.status == lm.RESULTS.nonfinite and model is not first:
        # The warm-up's parameters cannot simulate the long segments: start from the start.
        stage = run_stage(plan, first, layout, kind, rtol, atol, sigma2)
    stage, steps = restarted(plan, layout, stage, first, restarts, sigma2, kind=max(kind, 2))
    if not stage.stationary and model is not first:
        # The warm-up's point led astray (a pendulum held upright can drift into a sluggish
        # basin on short segments): the same solve from the start itself.
        other = run_stage(plan, first, layout, kind, rtol, atol, sigma2, states=states)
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
        pem = run_stage(plan, model, layout.unlinked(), 3, rtol, atol, sigma2)
        pem, more = restarted(plan, layout.unlinked(), pem, first, min(restarts, 1), sigma2,
                              kind=3)
        why_linked = RESULTS[code(stage)]
        if pem.stationary:
            notes.append(f"linking did not reach a stationary point ({why_linked}); the "
                         "prediction-error objective (unlinked segments, each from its own "
                         "fitted state) was used instead")
            return pem, more, "prediction error", notes
        notes.append(f"the prediction-error objective (unlinked segments) did not reach a "
                     f"stationary point either ({RESULTS[code(pem)]})")
    return stage, steps, used, notes


def code(stage: Stage) -> RESULTS:
    """`stage`'s outcome as a `ShootingFit.result`: the solver's, but stagnation where the
    solver's test of stationarity passed and the fit's stricter one (`Stage.stationary`) did
    not."""
    if stage.stationary:
        return RESULTS.successful
    if stage.status == lm.RESULTS.successful:
        return RESULTS.stagnation
    return RESULTS.promote(stage.status)


def held_out_scores(plan: Plan, models: dict[str, Model]) -> dict:
    """The 0.2 s-ahead prediction of the held-out windows by each of `models`: per joint the
    NRMSE (RMS error over the spread of the angle), and `score`, their sum of squares."""
    from ..._simulate.predict import cut_windows, kstep_errors, nrmse

    if not plan.held:
        return {}
    pieces = []
    for e, s0, m in plan.held:
        tr = plan.trajs[e]
        sl = slice(s0, s0 + m)
        pieces.append(Trajectory(tr.t[sl], tr.q[sl], tr.v[sl], None, None, tr.hold,
                                 tr.convention))
    try:
        windows = cut_windows(pieces, horizon=HORIZON, observe=OBSERVE, step=HORIZON * 10,
                              margin=plan.margin)
    except ValueError:
        return {}
    out = {"windows": int(windows.t.shape[0])}
    y = windows.q[:, windows.observe + 1:, :]
    spread = np.maximum(np.var(y.reshape(-1, 2), axis=0), 1e-300)
    per = {}
    for name, model in models.items():
        err = kstep_errors(model, windows, zoh=plan.zoh)
        joint = nrmse(err, windows)
        ok = bool(np.all(np.isfinite(joint)))
        out[name] = {"arm": float(joint[0]) if ok else None,
                     "pendulum": float(joint[1]) if ok else None,
                     "score": float(np.sum(joint**2)) if ok else None}
        per[name] = np.sum(np.mean(err**2, axis=1) / spread, axis=1)  # per window
    if "start" in per and "result" in per and out["result"]["score"] is not None:
        d = np.log(np.maximum(per["result"], 1e-300) / np.maximum(per["start"], 1e-300))
        se = np.std(d, ddof=1) / np.sqrt(d.size) if d.size > 1 else np.inf
        out["z_worse"] = float(np.mean(d) / se) if se > 0 else 0.0
    return out


def worse_than_start(held: dict) -> bool:
    """Whether the result predicts the held-out windows worse than its start does: a score
    over `WORSE_FACTOR` times the start's, and per window worse beyond chance (the mean log
    ratio of the windows' errors over `WORSE_Z` standard errors); or not finite."""
    if not held:
        return False
    if held["result"]["score"] is None:
        return True
    start = held["start"]["score"]
    return (start is not None and held["result"]["score"] > WORSE_FACTOR * start
            and held.get("z_worse", 0.0) > WORSE_Z)


__all__ = ["Plan", "Stage", "run_stage", "choose_start", "runaways", "linked_layout",
           "warm_up", "restarted", "solve", "code", "held_out_scores", "worse_than_start",
           "noise_variance", "prior_terms", "progress_sink", "STATIONARY"]
