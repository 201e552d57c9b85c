"""Diagnose the sim-to-real gap: where the nominal model fails, which unmodelled effect causes
it, and how far the gap shrinks once that effect is in the model, judged on held-out data.

`diagnose` fits the union model by shooting (angles only), screens and refits the library's
effects and the dictionary's features, and returns a `Diagnosis` that keeps only what lowers the
held-out k-step errors beyond chance, physically (the steps: docs/design/judging.md).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import equinox as eqx
import numpy as np
from scipy.stats import norm

from .._model.advice import Setting
from .._model.effects import Effect
from .._model.experiments import experiments
from .._model.model import FurutaParams, Model
from .._model.residual import ResidualTorque
from .._model.settings import moved_to
from .._model.trajectory import Trajectory
from .._signals.quantise import encoder_step, quantise
from .._signals.velocity import velocity as estimate
from .._simulate.predict import Windows, cut_windows, kstep_errors, predict
from .._simulate.segments import Segment, simulate_segment, substeps_for
from .discover import Unexplained, discover
from .evidence import JOINTS, MAX_DELAY, Base, Bench, Criteria, Refit, shift
from .findings import Finding, continuous_input, repairs
from .search import EffectSearch
from .selection import Selection, forward_select
from .validate import fit_percent
from .where import locate


class ModelRecord(eqx.Module):
    """A model as the diagnosis judged it on the held-out part. Final.

    **Fields:**

    - `theta`: the six parameters; `delay` [s]; `effects`: `{name: {parameter: value}}` of the
      effects with a non-zero parameter.
    - `gap`: held-out k-step NRMSE per joint; `kstep_rms_rad`: held-out k-step RMS error per
      joint [rad]; `mse`: the held-out k-step mean squared error [rad^2].
    - `converged`: whether its fit converged.
    - `free_run_fit_percent`: free-run fit % per joint from the state fitted to the first
      `observe` seconds of each held-out experiment; None when a free run says nothing about
      the model, because it amplifies an error by `free_run_growth` e-folds (more than
      `FREE_RUN_GROWTH`) over one unbroken stretch of the held-out data.
    """

    theta: list
    delay: float
    effects: dict
    gap: dict
    kstep_rms_rad: dict
    mse: float
    converged: bool
    free_run_fit_percent: dict | None
    free_run_growth: float


class Diagnosis(eqx.Module):
    """Result of `diagnose`: what the search found, as data (plain Python / NumPy). Its JSON
    and its sentences are the report's (`to_json`, `conclusion`).

    **Fields:**

    - `verdict`: names of the selected effects, in the order they were added (empty when the
      nominal model explains the held-out data within noise).
    - `groups`: lists of effects the data cannot tell apart.
    - `selection`: the forward selection's rounds (every candidate tried, with its refit and
      held-out evidence) and its final model.
    - `criteria`: the evidence thresholds and the noise floor they judged against.
    - `before`, `after`: the nominal and the final model (`ModelRecord`); `parameter_shift`:
      the relative change of the six parameters from one to the other; `reduction`: the
      fraction of the nominal held-out gap above the noise floor that the final model
      removes; `mse_reduction`: the fraction of the held-out MSE it removes.
    - `discovery`: what the verdict leaves and what the dictionary search found in it.
    - `findings`: what else was found (`Finding`: a cause, its evidence, a setting to change).
    - `where`: the localisation report (`sysid_jax._judge.where.locate`).
    - `split`: how the data were split; `search`: the settings; `candidates`: the names
      tried; `start_given`: whether the nominal fit started from a given model.
    - `seconds`: how long the diagnosis took.

    The JSON-ready views (`effects`, `rounds`, `nominal`, `final`, `unexplained`,
    `settings`, `conclusion`) are those of `to_json()`.
    """

    verdict: list
    groups: list
    selection: Selection
    criteria: Criteria
    before: ModelRecord
    after: ModelRecord
    parameter_shift: dict
    reduction: float
    mse_reduction: float
    discovery: Unexplained
    findings: tuple
    where: dict
    split: dict
    search: EffectSearch
    candidates: tuple
    start_given: bool
    seconds: float
    _series: dict = eqx.field(repr=False)

    def to_json(self, advice: Callable[[Sequence[Setting]], str] | None = None) -> dict:
        """The report: every record shaped into JSON-ready fields, its sentences included
        (`sysid_jax._report.diagnosis_json`). `advice` says a group of suggested settings in
        words; default as Python arguments (`hold="continuous"` of `read_trajectory`)."""
        from .._report.diagnosis_json import diagnosis_json

        return diagnosis_json(self, advice)

    @property
    def conclusion(self) -> str:
        """The verdict in a sentence, with its uncertainty and what else was found."""
        return self.to_json()["conclusion"]

    @property
    def effects(self) -> list[dict]:
        """Every candidate of the first round, ranked by held-out gap reduction."""
        return self.to_json()["effects"]

    @property
    def rounds(self) -> list[list[dict]]:
        """The forward-selection rounds (candidates tried on top of the model so far)."""
        return self.to_json()["rounds"]

    @property
    def nominal(self) -> dict:
        return self.to_json()["nominal"]

    @property
    def final(self) -> dict:
        return self.to_json()["final"]

    @property
    def unexplained(self) -> dict:
        return self.to_json()["unexplained"]

    @property
    def settings(self) -> dict:
        return self.to_json()["settings"]


# ------------------------------------------------------------------ the steps' records

@dataclass(frozen=True)
class _Inputs:
    """The checked arguments of `diagnose`.

    **Fields:**

    - `trajs`: the experiments, in the lab convention.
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
class _Where:
    """The nominal model's k-step errors on all the data, and where they are large."""

    windows: Windows
    errors: np.ndarray
    report: dict


# ------------------------------------------------------------------------- the steps


def _check_inputs(data, search: EffectSearch, start) -> _Inputs:
    if not isinstance(search, EffectSearch):
        raise TypeError(f"`search` must be an EffectSearch, got {type(search).__name__}.")
    trajs = experiments(data)
    if start is not None and not isinstance(start, (Model, FurutaParams)):
        raise TypeError(f"`start` must be a Model, FurutaParams or None, got "
                        f"{type(start).__name__}.")
    return _Inputs(trajs, search.effects())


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
           observe: float) -> Bench:
    """The held-out prediction windows; at least 8 of them, for the evidence test."""
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    margin = int(np.ceil(MAX_DELAY / dt)) + 2
    # Predictions every quarter horizon: more windows, more power; the overlap is accounted for
    # by the Newey-West standard error.
    windows = cut_windows(held, horizon=horizon, observe=observe, margin=margin,
                          step=horizon / 4)
    if windows.t.shape[0] < 8:
        raise ValueError(
            f"the held-out data gives only {windows.t.shape[0]} prediction windows; the evidence "
            "test needs at least 8: give a longer record or several experiments."
        )
    return Bench(windows, trajs[0].hold == "zoh", dt, margin, horizon, observe)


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
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        step = encoder_step(q)
        x0 = np.concatenate([q[0], estimate(t[:200], q[:200], "savgol")[0]])
        data = Segment(jnp.asarray(t), jnp.asarray(np.concatenate([np.full(margin, v[0]), v])),
                       jnp.asarray(windows.dt))
        qs = np.asarray(_simulate(model, jnp.asarray(x0), data, kw))[:, :2]
        if step > 0:
            off = rng.uniform(0, step, 2)
            qs = quantise(qs, step, offset=off)
        else:  # not on an encoder's grid: the data's own white noise, from second differences
            qs = qs + rng.standard_normal(qs.shape) * white_noise(q)
        synthetic.append(Trajectory(t, qs, v, hold=tr.hold))
    w = cut_windows(synthetic, horizon=horizon, observe=observe, margin=margin)
    return float(np.mean(kstep_errors(model, w, zoh=zoh) ** 2))


def white_noise(q: np.ndarray) -> np.ndarray:
    """Per angle, the standard deviation of white measurement noise in `q` (time, 2): the
    robust (median absolute) spread of second differences, which a smooth motion sampled
    fast leaves to the noise, over sqrt(6)."""
    d2 = np.diff(np.asarray(q, dtype=float), n=2, axis=0)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return 1.4826 * mad / np.sqrt(6.0)


def _union(params: FurutaParams, cands: Sequence[Effect]) -> Model:
    """The nominal model inside the union of the candidates (at zero): no delay."""
    return Model(params, 0.0, tuple(c for c in cands if not c.shifts_input))


@moved_to(EffectSearch, "search")
def diagnose(
    data: Trajectory | Sequence[Trajectory],
    start: Model | FurutaParams | None = None,
    *,
    search: EffectSearch = EffectSearch(),  # noqa: B008 (immutable)
    progress: Callable[[str], None] | None = None,
) -> Diagnosis:
    """Find which unmodelled effect, if any, separates the nominal model from the data.

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `data`: one `Trajectory` or a list of experiments of one rig (angles and input; velocities
      are not used).
    - `start`: starting parameters of the nominal fit (a `Model`, e.g. a fit's, or
      `FurutaParams`); default the energy fit's. Only the six parameters are taken: the
      nominal model has no delay and no effects, whatever `start` carries.
    - `search`: the candidates, the split, the horizon and the evidence thresholds
      (`EffectSearch`).
    - `progress`: called with a line of text at each step (e.g. `print`).

    **Returns:** a `Diagnosis`.
    """
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    inputs = _check_inputs(data, search, start)
    split = _split(inputs.trajs, search.holdout)
    bench = _bench(inputs.trajs, split.held, search.horizon, search.observe)
    refit = Refit(split.fit, inputs.candidates, search.segment)
    say("fitting the nominal model (multiple shooting) ...")
    nominal = _fit_nominal(refit, bench, inputs.candidates, start)
    criteria = Criteria(
        alpha=search.alpha,
        z_critical=float(norm.ppf(1 - search.alpha / len(inputs.candidates))),
        min_reduction=search.min_reduction, min_param_z=search.min_param_z,
        group_z=search.group_z,
        floor=_noise_floor(nominal.fit.model, split.held, bench.windows, bench.zoh,
                           search.horizon, search.observe, bench.margin))
    selection = forward_select(nominal, inputs.candidates, refit, bench, criteria,
                               search.max_effects, search.screen_top, say)
    # The dictionary search fits the union with a residual torque besides: its own compiled
    # solver, built only when the search runs (the residual makes every step of a fit
    # about half again as costly).
    searcher = Refit(split.fit, inputs.candidates + (ResidualTorque(),), search.segment)
    unexplained = discover(selection.final, nominal, searcher, bench, criteria, say,
                           top=search.discover_top)
    where = _localise(inputs.trajs, bench, nominal.fit.model)
    return _diagnosis(inputs, split, bench, criteria, nominal, selection, unexplained, where,
                      search=search, start_given=start is not None, t_start=t_start)


def _fit_nominal(refit: Refit, bench: Bench, cands: Sequence[Effect],
                 start: Model | FurutaParams | None) -> Base:
    """The nominal model, fitted as the union model with every candidate held at zero."""
    nominal_start = None if start is None else _union(
        start.params if isinstance(start, Model) else start, cands)
    fit = refit([], nominal_start)
    if not fit.converged:
        # stacklevel 4: the caller of `diagnose` (through `moved_to`'s wrapper).
        warnings.warn(f"the nominal fit did not converge: {fit.message}", stacklevel=4)
    return Base(fit, bench.errors(fit.model), [])


def _localise(trajs: list[Trajectory], bench: Bench, model: Model) -> _Where:
    """Localise on every experiment, fitting part included: "where" describes the nominal
    model's failure, and three times the samples sharpen the state bins."""
    windows = cut_windows(trajs, horizon=bench.horizon, observe=bench.observe,
                          margin=bench.margin)
    errors = kstep_errors(model, windows, zoh=bench.zoh)
    return _Where(windows, errors, locate(errors, windows))


def _diagnosis(inputs: _Inputs, split: _Split, bench: Bench, criteria: Criteria,
               nominal: Base, selection: Selection, unexplained: Unexplained, where: _Where,
               *, search: EffectSearch, start_given: bool, t_start: float) -> Diagnosis:
    """The `Diagnosis` from every record of the steps (`t_start`: `time.perf_counter()` when
    `diagnose` began)."""
    final = selection.final
    m_nom, m_fin = float(np.mean(nominal.err**2)), float(np.mean(final.err**2))
    hold = continuous_input(selection.rounds[0].tests, bench.dt, bench.zoh)
    findings: list[Finding] = repairs(selection, criteria) + ([hold] if hold else [])
    return Diagnosis(
        verdict=selection.verdict, groups=selection.groups, selection=selection,
        criteria=criteria,
        before=_model_record(nominal.fit.model, nominal.err, nominal.fit.converged,
                             split.held, bench),
        after=_model_record(final.fit.model, final.err, final.fit.converged, split.held,
                            bench),
        parameter_shift=shift(final.fit, nominal.fit),
        reduction=criteria.reduction(m_nom, m_fin),
        mse_reduction=float(1 - np.mean(final.err**2) / m_nom),
        discovery=unexplained, findings=tuple(findings), where=where.report, split=split.info,
        search=search, candidates=tuple(inputs.names), start_given=start_given,
        seconds=time.perf_counter() - t_start,
        _series={"windows": bench.windows, "e_nominal": nominal.err, "e_final": final.err,
                 "all_windows": where.windows, "e_all": where.errors,
                 "discovered": unexplained.series},
    )


#: A free run that the model amplifies by more than this many e-folds along the data says
#: nothing about the model (a pendulum held upright by feedback): reported as None.
FREE_RUN_GROWTH = 5.0


def _longest_unstable(growth: np.ndarray, t: np.ndarray) -> float:
    """The e-folds gained over the longest unbroken stretch of positive growth. A pendulum
    that swings through the top gains a little on each pass and loses it on the way down; one
    held near upright gains all the way."""
    gain = growth[:-1] * np.diff(t)
    best = run = 0.0
    for x in gain:
        run = run + x if x > 0 else 0.0
        best = max(best, run)
    return best


def _free_run_fit(model: Model, held: list[Trajectory], bench: Bench
                  ) -> tuple[float, dict | None]:
    """The e-folds the model amplifies an error by over the longest unbroken unstable
    stretch of the held-out data, and the MATLAB-compare fit % of a free run over each
    held-out experiment, from the state fitted to its first `observe` seconds (pooled over
    experiments, per joint); None where the growth exceeds `FREE_RUN_GROWTH` (an unstable
    system run open loop diverges whatever the model)."""
    from .._estimate.shooting.layout import growth_rates

    growth = max(_longest_unstable(g, np.asarray(tr.t))
                 for g, tr in zip(growth_rates(held, model, "savgol", None), held,
                                  strict=True))
    if growth > FREE_RUN_GROWTH:
        return growth, None
    ys, yh = [], []
    n_obs, dt = bench.windows.observe, bench.dt
    for tr in held:
        length = tr.n_samples
        whole = cut_windows([tr], horizon=(length - n_obs - 2) * dt, observe=bench.observe,
                            step=length * dt, margin=bench.margin)
        pred = predict(model, whole, zoh=bench.zoh)[0]
        ys.append(whole.q[0, n_obs + 1:])
        yh.append(pred[n_obs + 1:])
    return growth, dict(zip(JOINTS, map(float, fit_percent(np.concatenate(ys),
                                                           np.concatenate(yh)))))


def _model_record(model: Model, err: np.ndarray, converged: bool, held: list[Trajectory],
                  bench: Bench) -> ModelRecord:
    """`Diagnosis.before` / `after`."""
    growth, fit = _free_run_fit(model, held, bench)
    return ModelRecord(
        theta=list(map(float, np.asarray(model.params.to_vector()))),
        delay=float(model.delay),
        effects={name: values for name, values in model.effect_values().items()
                 if any(v != 0.0 for v in values.values())},
        gap=bench.nrmse(err),
        kstep_rms_rad=dict(zip(JOINTS, map(float, np.sqrt(np.mean(err**2, (0, 1)))))),
        mse=float(np.mean(err**2)), converged=bool(converged), free_run_fit_percent=fit,
        free_run_growth=growth)


__all__ = ["Diagnosis", "ModelRecord", "EffectSearch", "diagnose", "Windows"]
