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

import equinox as eqx
import numpy as np
from scipy.stats import norm

from .._estimate.covariance import newey_west
from .._estimate.shooting import fit_shooting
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


def _split(trajs: list[Trajectory], holdout: float) -> tuple[list, list, dict]:
    if len(trajs) >= 2:
        held_idx = list(range(2, len(trajs), 3)) or [len(trajs) - 1]
        fit = [tr for i, tr in enumerate(trajs) if i not in held_idx]
        held = [trajs[i] for i in held_idx]
        return fit, held, {"by": "experiment", "held_out": held_idx}
    tr = trajs[0]
    n = tr.n_samples
    cut = int(round((1 - holdout) * n))
    take = lambda a, b: Trajectory(tr.t[a:b], tr.q[a:b], tr.v[a:b],  # noqa: E731
                                   None if tr.qd is None else tr.qd[a:b], None, tr.hold,
                                   tr.convention)
    return [take(0, cut)], [take(cut, n)], {
        "by": "time", "held_out_from_s": float(np.asarray(tr.t[cut])),
        "fraction": holdout}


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
        tr = tr.to_seed()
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
    effects = tuple(cands)  # the union model: one compiled solver serves every candidate
    fit_data, held, split = _split(trajs, holdout)
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    max_delay = 0.05
    margin = int(np.ceil(max_delay / dt)) + 2
    # Predictions every quarter horizon: more windows, more power; the overlap is accounted for
    # by the Newey-West standard error.
    windows = cut_windows(held, horizon=horizon, observe=observe, margin=margin,
                          step=horizon / 4)
    zoh = trajs[0].hold == "zoh"
    if windows.t.shape[0] < 8:
        raise ValueError(
            f"the held-out data gives only {windows.t.shape[0]} prediction windows; the evidence "
            "test needs at least 8: give a longer record or several experiments."
        )
    fit_kw = dict(effects=effects, segment=segment, max_delay=max_delay, throw=False)

    say("fitting the nominal model (multiple shooting) ...")
    nominal_start = None if start is None else _union(
        start.params if isinstance(start, Model) else start, cands)
    nominal = fit_shooting(fit_data, active=[], start=nominal_start, **fit_kw)
    if not nominal.converged:
        warnings.warn(f"the nominal fit did not converge: {nominal.message}", stacklevel=2)

    def evaluate(fit) -> np.ndarray:
        return kstep_errors(fit.model, windows, zoh=zoh)

    e_nom = evaluate(nominal)
    z_crit = float(norm.ppf(1 - alpha / len(cands)))
    floor = _noise_floor(nominal.model, held, windows, zoh, horizon, observe, margin)
    m_nom = float(np.mean(e_nom**2))

    def gap_reduction(before: float, after: float) -> float:
        """Fraction of the gap (the k-step MSE above the noise floor) that is removed."""
        excess = before - floor
        if excess <= 0.05 * floor:  # nothing above noise to explain
            return 0.0
        return float(1.0 - max(after - floor, 0.0) / excess)

    def try_round(base_fit, base_err, base_active: list[str], pool: list[Effect]) -> list[dict]:
        rows = []
        m_base = np.mean(base_err**2, axis=(1, 2))
        for eff in pool:
            say(f"  trying {eff.name} ...")
            active = base_active + _active_names(eff)
            # From the model so far: its delay and effect values (the candidate's at zero).
            fit = fit_shooting(fit_data, active=active, start=base_fit.model, warmup=None,
                               **fit_kw)
            err = evaluate(fit)
            m = np.mean(err**2, axis=(1, 2))
            mse_reduction = 1.0 - m.sum() / m_base.sum()
            reduction = gap_reduction(float(m_base.mean()), float(m.mean()))
            # Per-window log ratio: the windows' errors differ by orders of magnitude (a swing
            # through upright against a slow stretch), the ratio much less, so the test is
            # not carried by a few windows.
            z = _hac_z(np.log(m_base / m))
            params = _effect_params(fit, eff)
            # At least one of the effect's parameters clearly non-zero (a spring's rest angle,
            # say, may well be zero while its stiffness is not).
            pz = max((abs(p["value"]) / p["std"] if p["std"] else 0.0) for p in params.values())
            passes = bool(fit.converged and z > z_crit and mse_reduction >= min_reduction
                          and pz >= min_param_z)
            rows.append({
                "name": eff.name,
                "description": eff.description,
                "gap_before": dict(zip(JOINTS, map(float, nrmse(base_err, windows)))),
                "gap_after": dict(zip(JOINTS, map(float, nrmse(err, windows)))),
                "reduction": float(reduction),
                "params": params,
                "evidence": {"z": z, "z_critical": z_crit, "p_value": float(norm.sf(z)),
                             "mse_reduction": float(mse_reduction), "param_z": float(pz),
                             "converged": bool(fit.converged), "passes": passes},
                "parameter_shift": _shift(fit, base_fit),
                "_fit": fit, "_err": err, "_m": m,
            })
        return sorted(rows, key=lambda r: (-r["reduction"], -r["evidence"]["mse_reduction"]))

    base_fit, base_err, active, selected = nominal, e_nom, [], []
    rounds, groups, first_round = [], [], None
    pool = list(cands)
    for r in range(max_effects):
        say(f"round {r + 1}: {len(pool)} candidate(s) on top of "
            f"{'the nominal model' if not selected else ' + '.join(selected)}")
        rows = try_round(base_fit, base_err, active, pool)
        if first_round is None:
            first_round = rows
        passing = [row for row in rows if row["evidence"]["passes"]]
        best = passing[0] if passing else None
        if best is not None:
            top = best
            group = [top]
            for other in passing[1:]:
                z_bo = _hac_z(np.log(other["_m"] / top["_m"]))
                worse = float(other["_m"].sum() / top["_m"].sum() - 1.0)
                other["evidence"]["z_vs_best"] = z_bo
                other["evidence"]["mse_vs_best"] = worse
                # Not significantly worse, or worse by a practically nil margin (a consistent
                # but microscopic difference is "significant" over many windows).
                if z_bo < group_z or worse < 0.05:
                    group.append(other)
            # Within a group the data cannot tell apart, the simplest effect (fewest
            # parameters) is the answer: an arm spring's constant term is an input offset, so
            # the spring always fits an offset at least as well, with one parameter more.
            n_par = {c.name: max(len(_active_names(c)), 1) for c in cands}
            best = min(group, key=lambda r: (n_par[r["name"]], -r["reduction"]))
            names_in = [best["name"]] + [r["name"] for r in group if r is not best]
            for r in group:
                r["group"] = names_in
            if len(names_in) > 1:
                groups.append(names_in)
        rounds.append([{k: v for k, v in row.items() if not k.startswith("_")} for row in rows])
        if best is None:
            break
        selected.append(best["name"])
        active = active + _active_names(next(c for c in cands if c.name == best["name"]))
        base_fit, base_err = best["_fit"], best["_err"]
        # Effects that did nothing on their own rarely start mattering on top of another; the
        # best few are tried again (`retry`), which halves the cost of a round.
        ranked = [row["name"] for row in rows if row["name"] != best["name"]]
        keep = set(ranked if retry is None else ranked[:retry])
        pool = [c for c in pool if c.name in keep]
        if not pool:
            break

    sel = set(selected)
    effects_out = []
    for row in first_round:
        out = {k: v for k, v in row.items() if not k.startswith("_")}
        out["selected"] = row["name"] in sel
        out.setdefault("group", next((g for g in groups if row["name"] in g), [row["name"]]))
        effects_out.append(out)


    # Localise on every experiment, fitting part included: "where" describes the nominal model's
    # failure, and three times the samples sharpen the state bins.
    all_windows = cut_windows(trajs, horizon=horizon, observe=observe, margin=margin)
    e_all = kstep_errors(nominal.model, all_windows, zoh=zoh)
    where = locate(e_all, all_windows)

    def free_run_fit(model: Model) -> dict:
        """MATLAB-compare fit % of a free run over each held-out experiment, from the state
        fitted to its first `observe` seconds (pooled over experiments, per joint)."""

        ys, yh = [], []
        for tr in held:
            n_obs = windows.observe
            length = tr.n_samples
            whole = cut_windows([tr], horizon=(length - n_obs - 2) * dt, observe=observe,
                                step=length * dt, margin=margin)
            pred = predict(model, whole, zoh=zoh)[0]
            ys.append(whole.q[0, n_obs + 1:])
            yh.append(pred[n_obs + 1:])
        return dict(zip(JOINTS, map(float, fit_percent(np.concatenate(ys), np.concatenate(yh)))))

    def model_summary(model: Model, err, converged: bool) -> dict:
        return {
            "free_run_fit_percent": free_run_fit(model),
            "theta": list(map(float, np.asarray(model.params.to_vector()))),
            "delay": float(model.delay),
            "effects": {name: values for name, values in model.effect_values().items()
                        if any(v != 0.0 for v in values.values())},
            "gap": dict(zip(JOINTS, map(float, nrmse(err, windows)))),
            "kstep_rms_rad": dict(zip(JOINTS, map(float, np.sqrt(np.mean(err**2, (0, 1)))))),
            "converged": bool(converged),
        }

    nominal_out = model_summary(nominal.model, e_nom, nominal.converged)
    final_out = model_summary(base_fit.model, base_err, base_fit.converged)
    final_out["parameter_shift_from_nominal"] = _shift(base_fit, nominal)
    final_out["reduction"] = gap_reduction(m_nom, float(np.mean(base_err**2)))
    final_out["mse_reduction"] = float(1 - np.mean(base_err**2) / m_nom)
    nominal_out["noise_floor_kstep_rms_rad"] = float(np.sqrt(floor))
    conclusion = _conclude(selected, groups, first_round, final_out)
    return Diagnosis(
        verdict=selected, effects=effects_out, rounds=rounds, groups=groups, where=where,
        nominal=nominal_out, final=final_out, conclusion=conclusion, split=split,
        settings={"horizon_s": horizon, "observe_s": observe, "alpha": alpha,
                  "min_reduction": min_reduction, "min_param_z": min_param_z,
                  "group_z": group_z, "candidates": names, "segment_s": segment,
                  "start": "energy fit" if start is None else "given",
                  "coulomb_eps_rad_s": COULOMB_EPS},
        seconds=time.perf_counter() - t_start,
        _series={"windows": windows, "e_nominal": e_nom, "e_final": base_err,
                 "all_windows": all_windows, "e_all": e_all},
    )


def _conclude(selected, groups, first_round, final) -> str:
    if not selected:
        best = first_round[0]
        return (f"No candidate effect explains the held-out data better than chance: the best, "
                f"{best['name']}, reduces the gap by {100 * best['reduction']:.0f} % "
                f"(z = {best['evidence']['z']:.1f}, needs {best['evidence']['z_critical']:.1f}). "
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
