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
4. **Candidates** (`selection`). Each effect of the library (`sysid_jax._model.effects`)
   is screened by its score statistic at the model's fit (`sysid_jax._estimate.score_test`:
   one linearisation of the shooting fit, milliseconds); the best `screen_top` are refitted
   on the fitting part (a refit that does not converge is retried once, with a warm-up and
   more steps) and their held-out gap measured. The others are reported with their score.
5. **Evidence.** An effect is *real* when (a) the held-out mean squared error falls, per
   prediction window, by more than chance allows: a one-sided test that the mean log ratio of
   the windows' errors (before / after) exceeds zero, with a Newey-West standard error
   (neighbouring windows overlap), at level `alpha` Bonferroni-divided by the number of
   candidates; (b) the held-out mean squared error falls by at least `min_reduction`; and (c)
   one of its parameters differs from zero by more than `min_param_z` standard deviations (the
   shooting fit's HAC covariance). Held-out improvement guards against overfitting better than an
   in-sample likelihood ratio, whose chi-square calibration fails for serially correlated
   quantisation residuals. (d) The fit converged, and (e) the estimate is physical: a delay,
   a friction or a deadzone below zero is not selected, and the report says what it suggests
   (`evidence.BOUNDS`).
6. **Groups.** Effects that pass but whose held-out errors are not significantly worse than the
   best one's (paired test, z < `group_z`, or less than 5 % worse) are reported with it as a
   group the data cannot tell apart, not as a confident single answer. Within a group the
   effect with the fewest parameters is the one selected (parsimony).
7. **Forward selection.** The best effect joins the model; every other is screened again on
   top of it, until none passes (at most `max_effects` rounds). After each
   addition, **backward elimination**: every earlier effect is refitted out of the model, and
   dropped when its removal no longer makes the held-out errors worse beyond chance.
8. **Discovery** (`discover`). When the verdict's model still leaves a held-out error above
   the noise floor, a residual torque is searched for in a dictionary of features
   (`sysid_jax._model.dictionary`): screened by score, the best refitted by shooting and kept
   only by the same held-out test (`Diagnosis.unexplained`).
9. **Where.** The nominal model's k-step errors on all the data (`sysid_jax._where`), by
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

from .._model.effects import COULOMB_EPS, EFFECTS, Effect, get_effect, with_values
from .._model.model import FurutaParams, Model
from .._model.residual import ResidualTorque
from .._model.trajectory import Trajectory
from .._signals.quantise import encoder_step, quantise
from .._signals.velocity import velocity as estimate
from .._simulate.predict import Windows, cut_windows, kstep_errors, predict
from .._simulate.segments import Segment, simulate_segment, substeps_for
from .discover import Unexplained, discover
from .evidence import JOINTS, MAX_DELAY, Base, Bench, Criteria, Refit, shift
from .selection import CandidateTest, Round, Selection, forward_select
from .validate import fit_percent
from .where import locate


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
    - `unexplained`: what the verdict leaves (`gap_share`, the share of the nominal held-out
      gap above the noise floor) and what the dictionary search found in it (`discovered`:
      joint, features, description, reduction, terms), `discover.Unexplained.to_json`.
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
    unexplained: dict
    split: dict
    settings: dict
    seconds: float
    _series: dict = eqx.field(repr=False)

    def to_json(self) -> dict:
        return {
            "verdict": self.verdict, "conclusion": self.conclusion, "effects": self.effects,
            "groups": self.groups, "rounds": self.rounds, "where": self.where,
            "nominal": self.nominal, "final": self.final, "unexplained": self.unexplained,
            "split": self.split,
            "settings": self.settings, "seconds": self.seconds,
        }


# ------------------------------------------------------------------ the steps' records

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
    screen_top: int = 3,
    discover_top: int = 3,
    segment: float | str = "auto",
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
    - `screen_top`: how many candidates, by score, are refitted in the first round (one fewer
      in later rounds, at least one).
    - `discover_top`: how many feature families, by score, are refitted per discovery pass.
    - `segment`: the shooting fits' segment length [s], or "auto" (`fit_shooting`'s: the
      nominal fit is the command line's `fit --method shooting`).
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
    refit = Refit(split.fit, inputs.candidates, segment)
    say("fitting the nominal model (multiple shooting) ...")
    nominal = _fit_nominal(refit, bench, inputs.candidates, start)
    criteria = Criteria(
        alpha=alpha, z_critical=float(norm.ppf(1 - alpha / len(inputs.candidates))),
        min_reduction=min_reduction, min_param_z=min_param_z, group_z=group_z,
        floor=_noise_floor(nominal.fit.model, split.held, bench.windows, bench.zoh, horizon,
                           observe, bench.margin))
    selection = forward_select(nominal, inputs.candidates, refit, bench, criteria,
                               max_effects, screen_top, say)
    # The dictionary search fits the union with a residual torque besides: its own compiled
    # solver, built only when the search runs (the residual makes every step of a fit
    # about half again as costly).
    searcher = Refit(split.fit, inputs.candidates + (ResidualTorque(),), segment)
    unexplained = discover(selection.final, nominal, searcher, bench, criteria, say,
                           top=discover_top)
    where = _localise(inputs.trajs, bench, nominal.fit.model)
    return _diagnosis(inputs, split, bench, criteria, nominal, selection, unexplained, where,
                      segment=segment, start_given=start is not None, t_start=t_start,
                      screen_top=screen_top, discover_top=discover_top)


def _fit_nominal(refit: Refit, bench: Bench, cands: Sequence[Effect],
                 start: Model | FurutaParams | None) -> Base:
    """The nominal model, fitted as the union model with every candidate held at zero."""
    nominal_start = None if start is None else _union(
        start.params if isinstance(start, Model) else start, cands)
    fit = refit([], nominal_start)
    if not fit.converged:
        # stacklevel 3: the caller of `diagnose`.
        warnings.warn(f"the nominal fit did not converge: {fit.message}", stacklevel=3)
    return Base(fit, bench.errors(fit.model), [])


def _localise(trajs: list[Trajectory], bench: Bench, model: Model) -> _Where:
    """Localise on every experiment, fitting part included: "where" describes the nominal
    model's failure, and three times the samples sharpen the state bins."""
    windows = cut_windows(trajs, horizon=bench.horizon, observe=bench.observe,
                          margin=bench.margin)
    errors = kstep_errors(model, windows, zoh=bench.zoh)
    return _Where(windows, errors, locate(errors, windows))


# ---------------------------------------------------------------------- the JSON


def _diagnosis(inputs: _Inputs, split: _Split, bench: Bench, criteria: Criteria,
               nominal: Base, selection: Selection, unexplained: Unexplained, where: _Where,
               *, segment: float | str, start_given: bool, t_start: float, screen_top: int,
               discover_top: int) -> Diagnosis:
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
    final_out["parameter_shift_from_nominal"] = shift(final.fit, nominal.fit)
    final_out["reduction"] = criteria.reduction(m_nom, float(np.mean(final.err**2)))
    final_out["mse_reduction"] = float(1 - np.mean(final.err**2) / m_nom)
    nominal_out["noise_floor_kstep_rms_rad"] = float(np.sqrt(criteria.floor))
    final_out["over_noise_floor"] = float(np.mean(final.err**2)) / max(criteria.floor,
                                                                        1e-300)
    nominal_out["over_noise_floor"] = m_nom / max(criteria.floor, 1e-300)
    conclusion = (_conclude(verdict, groups, rounds[0], final_out, nominal_out)
                  + _repairs_note(selection, criteria) + _hold_note(effects, bench.dt, bench.zoh))
    return Diagnosis(
        verdict=verdict, effects=effects, rounds=rounds, groups=groups, where=where.report,
        nominal=nominal_out, final=final_out, conclusion=conclusion,
        unexplained=unexplained.to_json(criteria), split=split.info,
        settings={"horizon_s": bench.horizon, "observe_s": bench.observe,
                  "alpha": criteria.alpha, "min_reduction": criteria.min_reduction,
                  "min_param_z": criteria.min_param_z, "group_z": criteria.group_z,
                  "candidates": inputs.names, "segment_s": segment,
                  "start": "given" if start_given else "energy fit",
                  "coulomb_eps_rad_s": COULOMB_EPS, "screen_top": screen_top,
                  "discover_top": discover_top},
        seconds=time.perf_counter() - t_start,
        _series={"windows": bench.windows, "e_nominal": nominal.err, "e_final": final.err,
                 "all_windows": where.windows, "e_all": where.errors,
                 "discovered": unexplained.series},
    )


def _test_json(test: CandidateTest, rnd: Round, criteria: Criteria) -> dict:
    """A candidate's row of `Diagnosis.effects` / `rounds` (a candidate the screen left out
    has its score and no held-out figures)."""
    evidence = {"score": test.score, "refitted": test.refitted, "z": test.z,
                "z_critical": criteria.z_critical,
                "p_value": None if test.z is None else float(norm.sf(test.z)),
                "mse_reduction": test.mse_reduction if test.refitted else None,
                "param_z": test.param_z if test.refitted else None,
                "converged": None if not test.refitted else bool(test.fit.converged),
                "retried": test.retried, "bound": test.bound, "passes": test.passes}
    if test.name in rnd.versus_best:
        evidence["z_vs_best"], evidence["mse_vs_best"] = rnd.versus_best[test.name]
    row = {"name": test.name, "description": test.effect.description,
           "gap_before": test.gap_before, "gap_after": test.gap_after,
           "reduction": test.reduction if test.refitted else None, "params": test.params,
           "evidence": evidence, "parameter_shift": test.parameter_shift}
    if test.name in rnd.group:
        row["group"] = rnd.group
    if rnd.removals and rnd.selected is test:
        row["backward"] = [{"name": m.name, "dropped": m.dropped, "instead": m.instead,
                            "z": m.verdict.z, "mse_reduction": m.verdict.mse_reduction}
                           for m in rnd.removals]
    return row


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


def _free_run_fit(model: Model, held: list[Trajectory], bench: Bench) -> dict:
    """MATLAB-compare fit % of a free run over each held-out experiment, from the state
    fitted to its first `observe` seconds (pooled over experiments, per joint); None for
    both joints where the model amplifies errors by more than `FREE_RUN_GROWTH` e-folds
    along the data (an unstable system run open loop diverges whatever the model)."""
    from .._estimate.shooting.layout import growth_rates

    growth = max(_longest_unstable(g, np.asarray(tr.t))
                 for g, tr in zip(growth_rates([tr.to_lab() for tr in held], model, "savgol",
                                               None), held, strict=True))
    if growth > FREE_RUN_GROWTH:
        return {j: None for j in JOINTS} | {"not_meaningful": (
            f"the model amplifies an error by e^{growth:.0f} over one unbroken stretch of the "
            "held-out data (it is held near an unstable point): a free run diverges whatever "
            "the model")}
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
                   bench: Bench) -> dict:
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


def _repairs_note(selection: Selection, criteria: Criteria) -> str:
    """Sentences on what the selection could not judge or would not select: refits that did
    not converge after their retry, estimates outside their physical bounds, effects the
    backward step dropped."""
    notes, seen = [], set()
    for rnd in selection.rounds:
        for c in rnd.tests:
            if not c.refitted or c.name in seen:
                continue
            if not c.fit.converged:
                seen.add(c.name)
                notes.append(f" The refit with {c.name} did not converge, even retried "
                             f"({c.fit.message.split(':')[0]}): its evidence is not judged.")
            elif c.bound is not None and c.verdict.beyond_chance(criteria):
                seen.add(c.name)
                notes.append(f" {c.name} would improve the held-out error, but {c.bound}.")
        for m in rnd.removals:
            if m.dropped and m.instead:
                notes.append(f" {m.instead} took the place of {m.name}, which contains it, "
                             f"once {rnd.selected.name} was in the model (the larger effect "
                             "no longer makes the held-out error smaller beyond chance).")
            elif m.dropped:
                notes.append(f" {m.name} was dropped again once {rnd.selected.name} was in "
                             "the model (its removal no longer makes the held-out error worse "
                             "beyond chance).")
    return "".join(notes)


#: A held-out k-step error within this factor of the noise floor is within noise.
WITHIN_NOISE = 1.25


def _times(x: float) -> str:
    """A ratio for a sentence: 1.3, 42, 30,000."""
    return f"{x:,.0f}" if x >= 100 else f"{x:.2g}"


def _conclude(selected, groups, first_round, final, nominal) -> str:
    if not selected:
        best = first_round[0]
        z = best["evidence"]["z"]
        head = ("No candidate effect explains the held-out data better than chance: the best, "
                f"{best['name']}, reduces the gap by {100 * (best['reduction'] or 0):.0f} % "
                + (f"(z = {z:.3f}, needs {best['evidence']['z_critical']:.3f}). " if z is not None
                   else "(not refitted). "))
        over = nominal["over_noise_floor"]
        if over <= WITHIN_NOISE:
            return head + ("The nominal model explains the data within noise (its held-out "
                           f"k-step error is {over:.2f} times the noise floor), as far as these "
                           "candidates go.")
        return head + (f"The nominal model leaves a held-out k-step error {_times(over)} times "
                       "the noise floor: something these candidates do not model separates it "
                       "from the data (see `unexplained`).")
    parts = []
    for name in selected:
        g = next((g for g in groups if name in g), None)
        parts.append(name if g is None else f"{name} (which this data cannot tell apart from "
                     f"{' or '.join(x for x in g if x != name)})")
    gap = final["gap"]
    red = final["reduction"]
    tail = ("" if red >= 0.5 else
            " Most of the gap remains: it has a cause these candidates do not model.")
    if red >= 0.5 and final["over_noise_floor"] > WITHIN_NOISE:
        tail = (f" What remains is {_times(final['over_noise_floor'])} times the noise floor "
                "(see `unexplained`).")
    return (f"Best supported: {' + '.join(parts)}. Adding it shrinks the held-out k-step error "
            f"by {100 * red:.0f} % (NRMSE arm {gap['arm']:.2e}, pendulum {gap['pendulum']:.2e} "
            f"after).{tail}")


__all__ = ["Diagnosis", "diagnose", "Windows"]
