"""Diagnose the sim-to-real gap: where the nominal model fails, which unmodelled effect causes
it, and how far the gap shrinks once that effect is in the model, judged on held-out data.

Procedure (`diagnose`):

1. **Split.** Several experiments: every third one (at least one) is held out. One experiment:
   its last `holdout` fraction (default 1/3) is held out. The diagnosis never sees which
   effect, if any, the data has.
2. **Nominal fit.** Multiple shooting (`fit_shooting`) on the fitting part, angles only,
   from `start` (default: the energy fit). Every fit is of the *union model*
   (`sysid_jax._model.Model` with all candidate effects): the candidates not under test are
   held at zero, so one compiled solver serves them all.
3. **Gap.** k-step-ahead prediction errors on the held-out part (`sysid_jax._predict`:
   0.2 s horizon, state estimated from the 50 ms before each prediction). Reported per joint
   as NRMSE (RMS error / spread of the angle).
   The *gap* is the k-step MSE above the noise floor, which is measured by letting the model
   simulate the held-out experiments itself, quantising like the data and predicting those
   (`_noise_floor`); "reduction" is the fraction of that gap an effect removes.
4. **Candidates.** Each effect of the library (`sysid_jax._effects`) extends the model; the
   extended model is refitted on the fitting part and its held-out gap measured.
5. **Evidence.** An effect is *real* when (a) the held-out mean squared error falls, per
   prediction window, by more than chance allows: a one-sided test that the mean log ratio of
   the windows' errors (before / after) exceeds zero, with a Newey-West standard error
   (neighbouring windows overlap), at level `alpha` Bonferroni-divided by the number of
   candidates; (b) the held-out mean squared error falls by at least `min_reduction`; and (c)
   one of its parameters differs from zero by more than `min_param_z` standard deviations (the
   shooting fit's HAC covariance). Held-out improvement guards against overfitting better than an
   in-sample likelihood ratio, whose chi-square calibration fails for serially correlated
   quantisation residuals.
6. **Groups.** Effects that pass but whose held-out errors are not significantly worse than the
   best one's (paired test, z < `group_z`, or less than 5 % worse) are reported with it as a
   group the data cannot tell apart, not as a confident single answer. Within a group the
   effect with the fewest parameters is the one selected (parsimony).
7. **Forward selection.** The best effect joins the model; the next best few (`retry`) are
   tried again on top, until no further one passes (at most `max_effects`).
8. **Where.** The nominal model's k-step errors on all the data (`sysid_jax._where`), by
   joint, time window, state region and frequency band.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import equinox as eqx
import numpy as np
from scipy.stats import norm

from .._estimate.covariance import newey_west
from .._estimate.shooting import ShootingFit, fit_shooting
from .._model.effects import COULOMB_EPS, EFFECTS, Effect, get_effect, with_values
from .._model.model import PARAM_NAMES, FurutaParams, Model
from .._model.trajectory import Trajectory
from .._signals.quantise import encoder_step, quantise
from .._signals.velocity import velocity as estimate
from .._simulate.predict import Windows, cut_windows, kstep_errors, nrmse, predict
from .._simulate.segments import Segment, simulate_segment, substeps_for
from .validate import fit_percent
from .where import locate

JOINTS = ("arm", "pendulum")


class Diagnosis(eqx.Module):
    """Result of `diagnose` (plain Python / NumPy; `to_json()` for the report).

    **Fields:**

    - `verdict`: names of the selected effects, in the order they were added (empty when the
      nominal model explains the held-out data within noise).
    - `effects`: every candidate of the first round, ranked by held-out gap reduction, each a
      dict (`name`, `gap_before`, `gap_after`, `reduction`, `params`, `evidence`, `selected`,
      `group`, `parameter_shift`).
    - `rounds`: the forward-selection rounds (candidates tried on top of the model so far).
    - `groups`: lists of effects the data cannot tell apart.
    - `where`: the localisation report (`sysid_jax._where.locate`).
    - `nominal`, `final`: the nominal and the final model (`theta`, the six parameters;
      `delay` [s]; `effects`, `{name: {parameter: value}}` of the effects with a non-zero
      parameter; held-out gap as k-step NRMSE per joint; free-run fit % per joint from the
      state fitted to the first `observe` seconds of each held-out experiment).
    - `conclusion`: the verdict in a sentence, with its uncertainty.
    - `split`, `settings`, `seconds`.
    """

    verdict: list
    effects: list
    rounds: list
    groups: list
    where: dict
    nominal: dict
    final: dict
    conclusion: str
    split: dict
    settings: dict
    seconds: float
    _series: dict = eqx.field(repr=False)

    def to_json(self) -> dict:
        return {
            "verdict": self.verdict, "conclusion": self.conclusion, "effects": self.effects,
            "groups": self.groups, "rounds": self.rounds, "where": self.where,
            "nominal": self.nominal, "final": self.final, "split": self.split,
            "settings": self.settings, "seconds": self.seconds,
        }


# ------------------------------------------------------------------ the steps' records

# Largest input delay the fits support [s]; sets the windows' input margin.
_MAX_DELAY = 0.05


@dataclass(frozen=True)
class _Inputs:
    """The checked arguments of `diagnose`.

    **Fields:**

    - `trajs`: the experiments.
    - `candidates`: the candidate effects at zero parameters; together the union model.
    """

    trajs: list[Trajectory]
    candidates: tuple[Effect, ...]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.candidates]


@dataclass(frozen=True)
class _Split:
    """The fitting part, the held-out part, and how they were split (`info`, for the JSON)."""

    fit: list[Trajectory]
    held: list[Trajectory]
    info: dict


@dataclass(frozen=True)
class _Bench:
    """The held-out prediction windows and how a model is scored on them.

    **Fields:**

    - `windows`: k-step prediction windows on the held-out part.
    - `zoh`: whether the input is held between samples.
    - `dt`: sample interval [s]; `margin`: input samples kept before each window.
    - `horizon`, `observe`: prediction horizon and state-estimation window [s].
    """

    windows: Windows
    zoh: bool
    dt: float
    margin: int
    horizon: float
    observe: float

    def errors(self, model: Model) -> np.ndarray:
        """k-step errors [rad] of `model` on the windows, (windows, horizon, 2)."""
        return kstep_errors(model, self.windows, zoh=self.zoh)

    def nrmse(self, err: np.ndarray) -> dict[str, float]:
        """Per-joint NRMSE of the errors `err`."""
        return dict(zip(JOINTS, map(float, nrmse(err, self.windows))))


@dataclass(frozen=True)
class _Criteria:
    """The evidence thresholds (module doc, step 5) and the noise floor they judge against.

    `z_critical` is the one-sided normal quantile of `alpha` over the number of candidates;
    `floor` the k-step MSE [rad^2] a perfect model would leave (`_noise_floor`).
    """

    alpha: float
    z_critical: float
    min_reduction: float
    min_param_z: float
    group_z: float
    floor: float

    def reduction(self, before: float, after: float) -> float:
        """Fraction of the gap (the k-step MSE above the noise floor) that is removed."""
        excess = before - self.floor
        if excess <= 0.05 * self.floor:  # nothing above noise to explain
            return 0.0
        return float(1.0 - max(after - self.floor, 0.0) / excess)


@dataclass(frozen=True)
class _Refit:
    """Shooting fits of the union model on the fitting part (one compiled solver for all)."""

    data: list[Trajectory]
    effects: tuple[Effect, ...]
    segment: float

    def __call__(self, active: list[str], start: Model | None, **options) -> ShootingFit:
        return fit_shooting(self.data, active=active, start=start, effects=self.effects,
                            segment=self.segment, max_delay=_MAX_DELAY, throw=False, **options)


@dataclass(frozen=True)
class _Base:
    """A model the candidates are tried on top of: its fit, its held-out k-step errors [rad]
    and the names it estimates besides the six parameters."""

    fit: ShootingFit
    err: np.ndarray
    active: list[str]


@dataclass(frozen=True)
class _CandidateTest:
    """One candidate effect refitted on top of a base model, scored on the held-out windows.

    **Fields:**

    - `effect`: the candidate; `fit`: the refit (the base's quantities and the candidate's).
    - `err`: the refit's k-step errors [rad], (windows, horizon, 2); `mse`: their mean square
      per window [rad^2].
    - `gap_before`, `gap_after`: held-out NRMSE per joint of the base and of the refit.
    - `reduction`: fraction of the gap above the noise floor removed; `mse_reduction`:
      fraction of the held-out MSE removed.
    - `z`: HAC z score of the mean per-window log ratio of the MSEs (base / refit).
    - `param_z`: the largest |value| / std of the candidate's parameters; `params`:
      `{parameter: {"value", "std"}}`.
    - `parameter_shift`: relative change of the six parameters from the base fit.
    - `passes`: whether all evidence conditions hold.
    """

    effect: Effect
    fit: ShootingFit
    err: np.ndarray
    mse: np.ndarray
    gap_before: dict
    gap_after: dict
    reduction: float
    mse_reduction: float
    z: float
    param_z: float
    params: dict
    parameter_shift: dict
    passes: bool

    @property
    def name(self) -> str:
        return self.effect.name


@dataclass(frozen=True)
class _Round:
    """One forward-selection round.

    **Fields:**

    - `tests`: the candidates tried, best first (by gap reduction, then MSE reduction).
    - `selected`: the one added to the model; None when no candidate passes.
    - `group`: names the data cannot tell apart, the selected one first (empty when none
      passes; just the selected one when it stands alone).
    - `versus_best`: `{name: (z, relative MSE excess)}` of the passing candidates after the
      top one, against it.
    """

    tests: list[_CandidateTest]
    selected: _CandidateTest | None
    group: list[str]
    versus_best: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class _Selection:
    """The forward selection: its rounds and the final model (the nominal one if none)."""

    rounds: list[_Round]
    final: _Base

    @property
    def verdict(self) -> list[str]:
        return [r.selected.name for r in self.rounds if r.selected is not None]

    @property
    def groups(self) -> list[list[str]]:
        return [r.group for r in self.rounds if len(r.group) > 1]


@dataclass(frozen=True)
class _Where:
    """The nominal model's k-step errors on all the data, and where they are large."""

    windows: Windows
    errors: np.ndarray
    report: dict


# ------------------------------------------------------------------------- the steps


def _check_inputs(data, candidates, holdout: float, start) -> _Inputs:
    trajs = [data] if isinstance(data, Trajectory) and not data.batch_shape else (
        data.unpad() if isinstance(data, Trajectory) else list(data))
    if not trajs:
        raise ValueError("`data` holds no experiments.")
    if not 0 < holdout < 1:
        raise ValueError(f"`holdout` must be between 0 and 1, got {holdout}.")
    # At zero whatever an instance carries: the nominal model is the union at zero, and each
    # candidate's fit starts from there.
    cands = [with_values(e, [0.0] * len(e.param_names)) for e in
             map(get_effect, candidates if candidates is not None else EFFECTS)]
    if not cands:
        raise ValueError("`candidates` is empty: give at least one effect to test.")
    names = [c.name for c in cands]
    if len(set(names)) != len(names):
        raise ValueError(f"`candidates` names repeat: {names}.")
    if start is not None and not isinstance(start, (Model, FurutaParams)):
        raise TypeError(f"`start` must be a Model, FurutaParams or None, got "
                        f"{type(start).__name__}.")
    return _Inputs(trajs, tuple(cands))


def _split(trajs: list[Trajectory], holdout: float) -> _Split:
    if len(trajs) >= 2:
        held_idx = list(range(2, len(trajs), 3)) or [len(trajs) - 1]
        fit = [tr for i, tr in enumerate(trajs) if i not in held_idx]
        held = [trajs[i] for i in held_idx]
        return _Split(fit, held, {"by": "experiment", "held_out": held_idx})
    tr = trajs[0]
    n = tr.n_samples
    cut = int(round((1 - holdout) * n))
    take = lambda a, b: Trajectory(tr.t[a:b], tr.q[a:b], tr.v[a:b],  # noqa: E731
                                   None if tr.qd is None else tr.qd[a:b], None, tr.hold,
                                   tr.convention)
    return _Split([take(0, cut)], [take(cut, n)], {
        "by": "time", "held_out_from_s": float(np.asarray(tr.t[cut])),
        "fraction": holdout})


def _bench(trajs: list[Trajectory], held: list[Trajectory], horizon: float,
           observe: float) -> _Bench:
    """The held-out prediction windows; at least 8 of them, for the evidence test."""
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    margin = int(np.ceil(_MAX_DELAY / dt)) + 2
    # Predictions every quarter horizon: more windows, more power; the overlap is accounted for
    # by the Newey-West standard error.
    windows = cut_windows(held, horizon=horizon, observe=observe, margin=margin,
                          step=horizon / 4)
    if windows.t.shape[0] < 8:
        raise ValueError(
            f"the held-out data gives only {windows.t.shape[0]} prediction windows; the evidence "
            "test needs at least 8: give a longer record or several experiments."
        )
    return _Bench(windows, trajs[0].hold == "zoh", dt, margin, horizon, observe)


@eqx.filter_jit
def _simulate(model, x0, data, kw):
    return simulate_segment(model, x0, data, **kw)


def _noise_floor(model: Model, held, windows: Windows, zoh, horizon, observe, margin) -> float:
    """k-step MSE [rad^2] that a perfect model would leave: the model simulates the held-out
    experiments itself (same input, a start from the data), its angles are quantised with the
    data's encoder step and a random offset, and the same predictor is scored on them."""
    import jax.numpy as jnp


    rng = np.random.default_rng(0)
    delayed = float(model.delay) != 0.0
    kw = dict(margin=margin, zoh=zoh, substeps=substeps_for(windows.dt, delayed),
              delayed=delayed)
    synthetic = []
    for tr in held:
        tr = tr.to_lab()
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        step = encoder_step(q)
        x0 = np.concatenate([q[0], estimate(t[:200], q[:200], "savgol")[0]])
        data = Segment(jnp.asarray(t), jnp.asarray(np.concatenate([np.full(margin, v[0]), v])),
                       jnp.asarray(windows.dt))
        qs = np.asarray(_simulate(model, jnp.asarray(x0), data, kw))[:, :2]
        if step > 0:
            off = rng.uniform(0, step, 2)
            qs = quantise(qs, step, offset=off)
        synthetic.append(Trajectory(t, qs, v, hold=tr.hold))
    w = cut_windows(synthetic, horizon=horizon, observe=observe, margin=margin)
    return float(np.mean(kstep_errors(model, w, zoh=zoh) ** 2))


def _shift(fit, reference) -> dict:
    """Relative change of each of the six parameters from `reference` to `fit`."""
    return {n: float(a / b - 1) for n, a, b in
            zip(PARAM_NAMES, np.asarray(fit.params.to_vector()),
                np.asarray(reference.params.to_vector()), strict=True)}


def _hac_z(d: np.ndarray, lags: int = 4) -> float:
    """Mean of `d` over its Newey-West standard error (Bartlett weights)."""
    d = np.asarray(d, dtype=float)
    n = d.size
    var = float(newey_west((d - d.mean())[None, :, None], lags)[0, 0]) / n
    se = np.sqrt(max(var, 1e-300) / n)
    return float(d.mean() / se)


def _active_names(effect: Effect) -> list[str]:
    return ["input_delay"] if effect.shifts_input else list(effect.param_names)


def _effect_params(fit, effect: Effect) -> dict:
    """`{parameter: {"value", "std"}}` of `effect` in a fit of the union model (the delay for
    the input-delay marker); std is the HAC one, None where undetermined."""
    model = fit.model
    # fit.names: the six parameters, "input_delay", then each effect's parameters in
    # model.effects order; keyed by (effect, parameter) since two effects may share a name.
    keys = [("input_delay", "input_delay")] + [(e.name, n) for e in model.effects
                                               for n in e.param_names]
    if [k[1] for k in keys] != list(fit.names[6:]):
        raise ValueError(f"the fit's `names` {list(fit.names[6:])} do not follow its model's "
                         f"effects {[k[1] for k in keys]}.")
    std = dict(zip(keys, np.asarray(fit.std_hac)[6:], strict=True))
    if effect.shifts_input:
        values = {"input_delay": float(model.delay)}
    else:
        values = next(e for e in model.effects if e.name == effect.name).values()
    out = {}
    for n, value in values.items():
        s = float(std[("input_delay" if effect.shifts_input else effect.name, n)])
        out[n] = {"value": value, "std": s if np.isfinite(s) else None}
    return out


def _union(params: FurutaParams, cands: Sequence[Effect]) -> Model:
    """The nominal model inside the union of the candidates (at zero): no delay."""
    return Model(params, 0.0, tuple(c for c in cands if not c.shifts_input))


def diagnose(
    data: Trajectory | Sequence[Trajectory],
    *,
    candidates: Sequence[str | Effect] | None = None,
    holdout: float = 1 / 3,
    horizon: float = 0.2,
    observe: float = 0.05,
    alpha: float = 0.05,
    min_reduction: float = 0.1,
    min_param_z: float = 3.0,
    group_z: float = 2.0,
    max_effects: int = 3,
    retry: int = 3,
    segment: float = 0.25,
    start: Model | FurutaParams | None = None,
    progress: Callable[[str], None] | None = None,
) -> Diagnosis:
    """Find which unmodelled effect, if any, separates the nominal model from the data.

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `data`: one `Trajectory` or a list of experiments of one rig (angles and input; velocities
      are not used).
    - `candidates`: effects to consider (names or `Effect` instances); default all built-in
      ones (`sysid_jax._effects.EFFECTS`).
    - `holdout`: fraction held out in time when there is one experiment.
    - `horizon`, `observe`: k-step prediction horizon and state-estimation window [s].
    - `alpha`, `min_reduction`, `min_param_z`, `group_z`: the evidence thresholds (module doc).
    - `max_effects`: most effects forward selection adds.
    - `retry`: how many of the previous round's best remaining candidates (by held-out
      reduction) are tried again on top of a selected effect; None tries all of them.
    - `segment`: the shooting fits' segment length [s].
    - `start`: starting parameters of the nominal fit (a `Model`, e.g. a fit's, or
      `FurutaParams`); default the energy fit's. Only the six parameters are taken: the
      nominal model has no delay and no effects, whatever `start` carries.
    - `progress`: called with a line of text at each step (e.g. `print`).

    **Returns:** a `Diagnosis`.
    """
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    inputs = _check_inputs(data, candidates, holdout, start)
    split = _split(inputs.trajs, holdout)
    bench = _bench(inputs.trajs, split.held, horizon, observe)
    refit = _Refit(split.fit, inputs.candidates, segment)
    say("fitting the nominal model (multiple shooting) ...")
    nominal = _fit_nominal(refit, bench, inputs.candidates, start)
    criteria = _Criteria(
        alpha=alpha, z_critical=float(norm.ppf(1 - alpha / len(inputs.candidates))),
        min_reduction=min_reduction, min_param_z=min_param_z, group_z=group_z,
        floor=_noise_floor(nominal.fit.model, split.held, bench.windows, bench.zoh, horizon,
                           observe, bench.margin))
    selection = _forward_select(nominal, inputs.candidates, refit, bench, criteria,
                                max_effects, retry, say)
    where = _localise(inputs.trajs, bench, nominal.fit.model)
    return _diagnosis(inputs, split, bench, criteria, nominal, selection, where,
                      segment=segment, start_given=start is not None, t_start=t_start)


def _fit_nominal(refit: _Refit, bench: _Bench, cands: Sequence[Effect],
                 start: Model | FurutaParams | None) -> _Base:
    """The nominal model, fitted as the union model with every candidate held at zero."""
    nominal_start = None if start is None else _union(
        start.params if isinstance(start, Model) else start, cands)
    fit = refit([], nominal_start)
    if not fit.converged:
        # stacklevel 3: the caller of `diagnose`.
        warnings.warn(f"the nominal fit did not converge: {fit.message}", stacklevel=3)
    return _Base(fit, bench.errors(fit.model), [])


def _test_candidate(effect: Effect, base: _Base, m_base: np.ndarray, refit: _Refit,
                    bench: _Bench, criteria: _Criteria) -> _CandidateTest:
    """`effect` added to `base`, refitted and judged on the held-out windows."""
    # From the model so far: its delay and effect values (the candidate's at zero).
    fit = refit(base.active + _active_names(effect), base.fit.model, warmup=None)
    err = bench.errors(fit.model)
    m = np.mean(err**2, axis=(1, 2))
    mse_reduction = 1.0 - m.sum() / m_base.sum()
    reduction = criteria.reduction(float(m_base.mean()), float(m.mean()))
    # Per-window log ratio: the windows' errors differ by orders of magnitude (a swing
    # through upright against a slow stretch), the ratio much less, so the test is
    # not carried by a few windows.
    z = _hac_z(np.log(m_base / m))
    params = _effect_params(fit, effect)
    # At least one of the effect's parameters clearly non-zero (a spring's rest angle,
    # say, may well be zero while its stiffness is not).
    pz = max((abs(p["value"]) / p["std"] if p["std"] else 0.0) for p in params.values())
    passes = bool(fit.converged and z > criteria.z_critical
                  and mse_reduction >= criteria.min_reduction and pz >= criteria.min_param_z)
    return _CandidateTest(
        effect=effect, fit=fit, err=err, mse=m, gap_before=bench.nrmse(base.err),
        gap_after=bench.nrmse(err), reduction=float(reduction),
        mse_reduction=float(mse_reduction), z=z, param_z=float(pz), params=params,
        parameter_shift=_shift(fit, base.fit), passes=passes)


def _test_candidates(base: _Base, pool: Sequence[Effect], refit: _Refit, bench: _Bench,
                     criteria: _Criteria, say: Callable[[str], None]) -> list[_CandidateTest]:
    """Every effect of `pool` tried on top of `base`, best first."""
    m_base = np.mean(base.err**2, axis=(1, 2))
    tests = []
    start = time.perf_counter()
    for i, effect in enumerate(pool):
        took = time.perf_counter() - start
        left = f", about {took / i * (len(pool) - i):.0f} s left in this round" if i else ""
        say(f"  candidate {i + 1} of {len(pool)}: {effect.name} ({took:.0f} s so far{left})")
        tests.append(_test_candidate(effect, base, m_base, refit, bench, criteria))
    return sorted(tests, key=lambda c: (-c.reduction, -c.mse_reduction))


def _select(tests: list[_CandidateTest], group_z: float) -> _Round:
    """The round's answer: the passing candidates the data cannot tell apart from the best
    one form a group, and the simplest of the group is selected."""
    passing = [c for c in tests if c.passes]
    if not passing:
        return _Round(tests, None, [], {})
    group, versus = _group(passing[0], passing[1:], group_z)
    # Within a group the data cannot tell apart, the simplest effect (fewest
    # parameters) is the answer: an arm spring's constant term is an input offset, so
    # the spring always fits an offset at least as well, with one parameter more.
    best = min(group, key=lambda c: (max(len(_active_names(c.effect)), 1), -c.reduction))
    names = [best.name] + [c.name for c in group if c is not best]
    return _Round(tests, best, names, versus)


def _group(top: _CandidateTest, others: list[_CandidateTest], group_z: float
           ) -> tuple[list[_CandidateTest], dict[str, tuple[float, float]]]:
    """`top` with those of `others` not clearly worse on the held-out windows (paired
    test), and each other's (z, relative MSE excess) against `top`."""
    group, versus = [top], {}
    for other in others:
        z_bo = _hac_z(np.log(other.mse / top.mse))
        worse = float(other.mse.sum() / top.mse.sum() - 1.0)
        versus[other.name] = (z_bo, worse)
        # Not significantly worse, or worse by a practically nil margin (a consistent
        # but microscopic difference is "significant" over many windows).
        if z_bo < group_z or worse < 0.05:
            group.append(other)
    return group, versus


def _forward_select(nominal: _Base, cands: Sequence[Effect], refit: _Refit, bench: _Bench,
                    criteria: _Criteria, max_effects: int, retry: int | None,
                    say: Callable[[str], None]) -> _Selection:
    """Rounds of candidate tests, each adding its selected effect to the model, until none
    passes (at most `max_effects` rounds)."""
    base, pool, rounds = nominal, list(cands), []
    for r in range(max_effects):
        selected = [x.selected.name for x in rounds]
        say(f"round {r + 1}: {len(pool)} candidate(s) on top of "
            f"{'the nominal model' if not selected else ' + '.join(selected)}")
        tests = _test_candidates(base, pool, refit, bench, criteria, say)
        rounds.append(_select(tests, criteria.group_z))
        best = rounds[-1].selected
        if best is None:
            break
        base = _Base(best.fit, best.err, base.active + _active_names(best.effect))
        # Effects that did nothing on their own rarely start mattering on top of another; the
        # best few are tried again (`retry`), which halves the cost of a round.
        ranked = [c.name for c in tests if c.name != best.name]
        keep = set(ranked if retry is None else ranked[:retry])
        pool = [c for c in pool if c.name in keep]
        if not pool:
            break
    return _Selection(rounds, base)


def _localise(trajs: list[Trajectory], bench: _Bench, model: Model) -> _Where:
    """Localise on every experiment, fitting part included: "where" describes the nominal
    model's failure, and three times the samples sharpen the state bins."""
    windows = cut_windows(trajs, horizon=bench.horizon, observe=bench.observe,
                          margin=bench.margin)
    errors = kstep_errors(model, windows, zoh=bench.zoh)
    return _Where(windows, errors, locate(errors, windows))


# ---------------------------------------------------------------------- the JSON


def _diagnosis(inputs: _Inputs, split: _Split, bench: _Bench, criteria: _Criteria,
               nominal: _Base, selection: _Selection, where: _Where, *, segment: float,
               start_given: bool, t_start: float) -> Diagnosis:
    """The `Diagnosis`: every record of the steps shaped into its JSON-ready fields
    (`t_start`: `time.perf_counter()` when `diagnose` began)."""
    rounds = [[_test_json(c, r, criteria) for c in r.tests] for r in selection.rounds]
    verdict, groups = selection.verdict, selection.groups
    effects = []
    for row in rounds[0]:
        out = dict(row)
        out["selected"] = row["name"] in verdict
        out.setdefault("group", next((g for g in groups if row["name"] in g), [row["name"]]))
        effects.append(out)
    final = selection.final
    nominal_out = _model_summary(nominal.fit.model, nominal.err, nominal.fit.converged,
                                 split.held, bench)
    final_out = _model_summary(final.fit.model, final.err, final.fit.converged, split.held,
                               bench)
    m_nom = float(np.mean(nominal.err**2))
    final_out["parameter_shift_from_nominal"] = _shift(final.fit, nominal.fit)
    final_out["reduction"] = criteria.reduction(m_nom, float(np.mean(final.err**2)))
    final_out["mse_reduction"] = float(1 - np.mean(final.err**2) / m_nom)
    nominal_out["noise_floor_kstep_rms_rad"] = float(np.sqrt(criteria.floor))
    conclusion = (_conclude(verdict, groups, rounds[0], final_out)
                  + _hold_note(effects, bench.dt, bench.zoh))
    return Diagnosis(
        verdict=verdict, effects=effects, rounds=rounds, groups=groups, where=where.report,
        nominal=nominal_out, final=final_out, conclusion=conclusion, split=split.info,
        settings={"horizon_s": bench.horizon, "observe_s": bench.observe,
                  "alpha": criteria.alpha, "min_reduction": criteria.min_reduction,
                  "min_param_z": criteria.min_param_z, "group_z": criteria.group_z,
                  "candidates": inputs.names, "segment_s": segment,
                  "start": "given" if start_given else "energy fit",
                  "coulomb_eps_rad_s": COULOMB_EPS},
        seconds=time.perf_counter() - t_start,
        _series={"windows": bench.windows, "e_nominal": nominal.err, "e_final": final.err,
                 "all_windows": where.windows, "e_all": where.errors},
    )


def _test_json(test: _CandidateTest, rnd: _Round, criteria: _Criteria) -> dict:
    """A candidate's row of `Diagnosis.effects` / `rounds`."""
    evidence = {"z": test.z, "z_critical": criteria.z_critical,
                "p_value": float(norm.sf(test.z)), "mse_reduction": test.mse_reduction,
                "param_z": test.param_z, "converged": bool(test.fit.converged),
                "passes": test.passes}
    if test.name in rnd.versus_best:
        evidence["z_vs_best"], evidence["mse_vs_best"] = rnd.versus_best[test.name]
    row = {"name": test.name, "description": test.effect.description,
           "gap_before": test.gap_before, "gap_after": test.gap_after,
           "reduction": test.reduction, "params": test.params, "evidence": evidence,
           "parameter_shift": test.parameter_shift}
    if test.name in rnd.group:
        row["group"] = rnd.group
    return row


def _free_run_fit(model: Model, held: list[Trajectory], bench: _Bench) -> dict:
    """MATLAB-compare fit % of a free run over each held-out experiment, from the state
    fitted to its first `observe` seconds (pooled over experiments, per joint)."""
    ys, yh = [], []
    n_obs, dt = bench.windows.observe, bench.dt
    for tr in held:
        length = tr.n_samples
        whole = cut_windows([tr], horizon=(length - n_obs - 2) * dt, observe=bench.observe,
                            step=length * dt, margin=bench.margin)
        pred = predict(model, whole, zoh=bench.zoh)[0]
        ys.append(whole.q[0, n_obs + 1:])
        yh.append(pred[n_obs + 1:])
    return dict(zip(JOINTS, map(float, fit_percent(np.concatenate(ys), np.concatenate(yh)))))


def _model_summary(model: Model, err: np.ndarray, converged: bool, held: list[Trajectory],
                   bench: _Bench) -> dict:
    """`Diagnosis.nominal` / `final`, before the entries that compare the two."""
    return {
        "free_run_fit_percent": _free_run_fit(model, held, bench),
        "theta": list(map(float, np.asarray(model.params.to_vector()))),
        "delay": float(model.delay),
        "effects": {name: values for name, values in model.effect_values().items()
                    if any(v != 0.0 for v in values.values())},
        "gap": bench.nrmse(err),
        "kstep_rms_rad": dict(zip(JOINTS, map(float, np.sqrt(np.mean(err**2, (0, 1)))))),
        "converged": bool(converged),
    }


def _hold_note(effects: list[dict], dt: float, zoh: bool) -> str:
    """A sentence when the input delay's estimate sits near minus half a sample: the mark of an
    input that was continuous (linear between samples) but is read as held."""
    row = next((e for e in effects if e["name"] == "input_delay"), None)
    if row is None or not zoh:
        return ""
    first = next(iter(row["params"].values()), None)  # {"value": ..., "std": ...}
    delay = None if first is None else first["value"]
    if delay is None or not -0.75 * dt <= delay <= -0.25 * dt:
        return ""
    return (f" The input delay estimate, {1e3 * delay:.3g} ms, is about minus half a sample "
            f"({-0.5e3 * dt:.3g} ms): no rig has a negative delay, but an input that is "
            "continuous between samples, read as held, looks like one. If the input was not "
            "held (a simulation, an analogue drive), read the files with --hold continuous.")


def _conclude(selected, groups, first_round, final) -> str:
    if not selected:
        best = first_round[0]
        return (f"No candidate effect explains the held-out data better than chance: the best, "
                f"{best['name']}, reduces the gap by {100 * best['reduction']:.0f} % "
                f"(z = {best['evidence']['z']:.3f}, needs {best['evidence']['z_critical']:.3f}). "
                "The nominal model explains the data within noise, as far as these candidates go.")
    parts = []
    for name in selected:
        g = next((g for g in groups if name in g), None)
        parts.append(name if g is None else f"{name} (which this data cannot tell apart from "
                     f"{' or '.join(x for x in g if x != name)})")
    gap = final["gap"]
    red = final["reduction"]
    tail = ("" if red >= 0.5 else
            " Most of the gap remains: it has a cause these candidates do not model.")
    return (f"Best supported: {' + '.join(parts)}. Adding it shrinks the held-out k-step error "
            f"by {100 * red:.0f} % (NRMSE arm {gap['arm']:.2e}, pendulum {gap['pendulum']:.2e} "
            f"after).{tail}")


__all__ = ["Diagnosis", "diagnose", "Windows"]
