"""The diagnosis's report: a `Diagnosis` shaped into JSON-ready dicts (`diagnosis_json`), the
one serialiser of `Diagnosis.to_json` and of the command line's `diagnosis.json`."""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

from .._judge.diagnose import Diagnosis, ModelRecord
from .._judge.discover import Found, Unexplained
from .._judge.evidence import JOINTS, Criteria
from .._judge.selection import CandidateTest, Round
from .._model.advice import python_words
from .._model.effects import COULOMB_EPS
from .diagnosis_text import Advice, bound_text, conclude, finding_text, not_meaningful

#: Guards a ratio to the noise floor against a floor of zero.
_TINY = 1e-300


def diagnosis_json(diag: Diagnosis, advice: Advice | None = None) -> dict:
    """The report of `diag`: `verdict`, `conclusion`, `effects` (the first round's candidates,
    ranked, each with `selected` and `group`), `groups`, `rounds`, `where`, `nominal`,
    `final`, `unexplained`, `split`, `settings` and `seconds`. `advice` says a suggested
    setting in words (default `python_words`, as Python says it)."""
    advice = advice or python_words
    criteria, search = diag.criteria, diag.search
    rounds = [[candidate_json(c, r, criteria, advice) for c in r.tests]
              for r in diag.selection.rounds]
    verdict, groups = diag.verdict, diag.groups
    effects = []
    for row in rounds[0]:
        out = dict(row)
        out["selected"] = row["name"] in verdict
        out.setdefault("group", next((g for g in groups if row["name"] in g), [row["name"]]))
        effects.append(out)
    floor = max(criteria.floor, _TINY)
    nominal = model_json(diag.before)
    final = model_json(diag.after)
    final["parameter_shift_from_nominal"] = diag.parameter_shift
    final["reduction"] = diag.reduction
    final["mse_reduction"] = diag.mse_reduction
    nominal["noise_floor_kstep_rms_rad"] = float(np.sqrt(criteria.floor))
    final["over_noise_floor"] = diag.after.mse / floor
    nominal["over_noise_floor"] = diag.before.mse / floor
    conclusion = (conclude(verdict, groups, rounds[0], final, nominal)
                  + "".join(finding_text(f, advice) for f in diag.findings))
    return {
        "verdict": verdict, "conclusion": conclusion, "effects": effects, "groups": groups,
        "rounds": rounds, "where": diag.where, "nominal": nominal, "final": final,
        "unexplained": unexplained_json(diag.discovery, criteria), "split": diag.split,
        "settings": {"horizon_s": search.horizon, "observe_s": search.observe,
                     "alpha": criteria.alpha, "min_reduction": criteria.min_reduction,
                     "min_param_z": criteria.min_param_z, "group_z": criteria.group_z,
                     "candidates": list(diag.candidates), "segment_s": search.segment,
                     "start": "given" if diag.start_given else "energy fit",
                     "coulomb_eps_rad_s": COULOMB_EPS, "screen_top": search.screen_top,
                     "discover_top": search.discover_top},
        "seconds": diag.seconds,
    }


def candidate_json(test: CandidateTest, rnd: Round, criteria: Criteria,
                   advice: Advice = python_words) -> dict:
    """A candidate's row of the report's `effects` / `rounds` (a candidate the screen left out
    has its score and no held-out figures)."""
    evidence = {"score": test.score, "refitted": test.refitted, "z": test.z,
                "z_critical": criteria.z_critical,
                "p_value": None if test.z is None else float(norm.sf(test.z)),
                "mse_reduction": test.mse_reduction if test.refitted else None,
                "param_z": test.param_z if test.refitted else None,
                "converged": None if not test.refitted else bool(test.fit.converged),
                "retried": test.retried,
                "bound": None if test.bound is None else bound_text(test.bound, advice),
                "passes": test.passes}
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


def model_json(record: ModelRecord) -> dict:
    """The report's `nominal` / `final`, before the entries that compare the two."""
    fit = record.free_run_fit_percent
    if fit is None:
        fit = {j: None for j in JOINTS} | {"not_meaningful": not_meaningful(
            record.free_run_growth)}
    return {"free_run_fit_percent": fit, "theta": record.theta, "delay": record.delay,
            "effects": record.effects, "gap": record.gap,
            "kstep_rms_rad": record.kstep_rms_rad, "converged": record.converged}


def found_json(found: Found, criteria: Criteria) -> dict:
    """A residual torque the dictionary search refitted: its joint, features, description,
    reduction, terms and evidence."""
    return {
        "joint": found.family.joint, "features": found.family.variables,
        "description": found.family.describe([t["coefficient"] for t in found.terms]),
        "reduction": found.verdict.reduction, "terms": found.terms,
        "evidence": {"score": found.score, "z": found.verdict.z,
                     "z_critical": criteria.z_critical,
                     "mse_reduction": found.verdict.mse_reduction,
                     "param_z": found.param_z, "converged": bool(found.fit.converged),
                     "retried": found.retried, "passes": found.passes},
    }


def unexplained_json(unexplained: Unexplained, criteria: Criteria) -> dict:
    """The report's `unexplained`: `gap_share`, `over_noise_floor`, `searched`, `discovered`
    (the kept residual torques) and `tried` (every one refitted, without its terms)."""
    return {"gap_share": unexplained.gap_share, "over_noise_floor": unexplained.over_floor,
            "searched": unexplained.searched,
            "discovered": [found_json(f, criteria) for f in unexplained.found],
            "tried": [{**{k: v for k, v in found_json(f, criteria).items() if k != "terms"},
                       "z": f.verdict.z, "passes": f.passes} for f in unexplained.tried]}


__all__ = ["diagnosis_json", "candidate_json", "model_json", "found_json", "unexplained_json"]
