"""Selection of library effects (docs/design/judging.md, diagnose steps 4-7): screened by the score
test, the promising refitted and judged on the held-out windows, grouped where the data cannot
tell them apart, added one by one with a backward look after each addition.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .._estimate.shooting import ShootingFit
from .._estimate.shooting.score import score_tests
from .._model.effects import Effect, with_values
from .._model.model import Model
from .evidence import (
    MAX_DELAY,
    Base,
    Bench,
    Criteria,
    Refit,
    Verdict,
    active_names,
    compare,
    effect_params,
    hac_z,
    out_of_bounds,
    param_z,
    shift,
)
from .findings import Finding


@dataclass(frozen=True)
class CandidateTest:
    """One candidate effect on top of a base model.

    **Fields:**

    - `effect`: the candidate; `score`: its score statistic at the base fit (`score_tests`).
    - `fit`: the refit (the base's quantities and the candidate's); None when the screen did
      not put it among the ones refitted. `retried`: whether the refit needed a second try.
    - `verdict`: the refit against the base on the held-out windows (None when not refitted).
    - `gap_before`, `gap_after`: held-out NRMSE per joint of the base and of the refit.
    - `params`: `{parameter: {"value", "std"}}`; `param_z`: the largest |value| / std.
    - `bound`: the "out_of_bounds" `Finding` of an estimate outside its physical bound, with
      what it suggests (None when within).
    - `parameter_shift`: relative change of the six parameters from the base fit.
    - `passes`: whether all evidence conditions hold.
    """

    effect: Effect
    score: float
    fit: ShootingFit | None = None
    retried: bool = False
    verdict: Verdict | None = None
    gap_before: dict = field(default_factory=dict)
    gap_after: dict | None = None
    params: dict = field(default_factory=dict)
    param_z: float = 0.0
    bound: Finding | None = None
    parameter_shift: dict | None = None
    passes: bool = False

    @property
    def name(self) -> str:
        return self.effect.name

    @property
    def refitted(self) -> bool:
        return self.fit is not None

    @property
    def mse(self) -> np.ndarray:
        return self.verdict.mse

    @property
    def reduction(self) -> float:
        return self.verdict.reduction if self.verdict is not None else 0.0

    @property
    def mse_reduction(self) -> float:
        return self.verdict.mse_reduction if self.verdict is not None else 0.0

    @property
    def z(self) -> float | None:
        return self.verdict.z if self.verdict is not None else None

    def rank_key(self) -> tuple:
        """Refitted ones first, by gap reduction, then MSE reduction; then by score."""
        return (not self.refitted, -self.reduction, -self.mse_reduction, -self.score)


@dataclass(frozen=True)
class Removal:
    """A backward step: an earlier effect refitted out of the model, judged by whether the
    model without it is worse beyond chance (`hurts`); dropped when it is not."""

    name: str
    verdict: Verdict  # the model with it against the model without it
    fit: ShootingFit
    err: np.ndarray
    dropped: bool
    instead: str | None = None  # a simplification: the simpler effect tried in its place


@dataclass(frozen=True)
class Round:
    """One forward-selection round.

    **Fields:**

    - `tests`: the candidates, best first (`CandidateTest.rank_key`).
    - `selected`: the one added to the model; None when no candidate passes.
    - `group`: names the data cannot tell apart, the selected one first (empty when none
      passes; just the selected one when it stands alone).
    - `versus_best`: `{name: (z, relative MSE excess)}` of the passing candidates after the
      top one, against it.
    - `removals`: the backward steps after the addition.
    """

    tests: list[CandidateTest]
    selected: CandidateTest | None
    group: list[str]
    versus_best: dict[str, tuple[float, float]]
    removals: list[Removal] = field(default_factory=list)


@dataclass(frozen=True)
class Selection:
    """The forward selection: its rounds and the final model (the nominal one if none)."""

    rounds: list[Round]
    final: Base

    @property
    def verdict(self) -> list[str]:
        """The effects in the final model, in the order they were added (a simplified one
        under the simpler effect's name)."""
        out = []
        for r in self.rounds:
            if r.selected is not None:
                out.append(r.selected.name)
            for m in r.removals:
                if m.dropped and m.name in out:
                    out[out.index(m.name)] = m.instead
        return [n for n in out if n is not None]

    @property
    def groups(self) -> list[list[str]]:
        return [r.group for r in self.rounds if len(r.group) > 1 and r.group[0] in self.verdict]


def _test(effect: Effect, score: float, base: Base, refit: Refit, bench: Bench,
          criteria: Criteria) -> CandidateTest:
    """`effect` added to `base`, refitted (retried once when it does not converge) and judged
    on the held-out windows."""
    # From the model so far: its delay and effect values (the candidate's at zero).
    fit, retried = refit.retried(base.active + active_names(effect), base.fit.model, base.fit)
    verdict = compare(fit.model, base, bench, criteria)
    params = effect_params(fit, effect)
    pz = param_z(params)
    bound = out_of_bounds(effect, params)
    # At least one of the effect's parameters clearly non-zero (a spring's rest angle, say,
    # may well be zero while its stiffness is not), and within its physical bounds.
    passes = bool(fit.converged and verdict.beyond_chance(criteria)
                  and pz >= criteria.min_param_z and bound is None)
    return CandidateTest(
        effect=effect, score=score, fit=fit, retried=retried, verdict=verdict,
        gap_before=bench.nrmse(base.err), gap_after=bench.nrmse(verdict.err), params=params,
        param_z=float(pz), bound=bound, parameter_shift=shift(fit, base.fit), passes=passes)


def test_candidates(base: Base, pool: Sequence[Effect], refit: Refit, bench: Bench,
                    criteria: Criteria, top: int, say: Callable[[str], None]
                    ) -> list[CandidateTest]:
    """Every effect of `pool` screened on top of `base`; the `top` best by score (at least
    the best one) refitted and judged; best first."""
    scores = score_tests(base.fit, refit.data, {e.name: active_names(e) for e in pool},
                         max_delay=MAX_DELAY)
    ranked = sorted(pool, key=lambda e: -scores[e.name])
    # A score below its degrees of freedom is what a candidate that does nothing gets.
    chosen = [e for i, e in enumerate(ranked)
              if i == 0 or (i < top and scores[e.name] > 2 * max(len(active_names(e)), 1))]
    say(f"  screened {len(pool)} candidate(s) by their score at the fit: "
        + ", ".join(f"{e.name} {scores[e.name]:.0f}" for e in ranked))
    tests, start = [], time.perf_counter()
    for i, effect in enumerate(chosen):
        took = time.perf_counter() - start
        left = f", about {took / i * (len(chosen) - i):.0f} s left in this round" if i else ""
        say(f"  candidate {i + 1} of {len(chosen)}: {effect.name} ({took:.0f} s so far{left})")
        tests.append(_test(effect, scores[effect.name], base, refit, bench, criteria))
    gap = bench.nrmse(base.err)
    tests += [CandidateTest(effect=e, score=scores[e.name], gap_before=gap)
              for e in ranked if e not in chosen]
    return sorted(tests, key=CandidateTest.rank_key)


def select(tests: list[CandidateTest], group_z: float) -> Round:
    """The round's answer: the passing candidates the data cannot tell apart from the best
    one form a group, and the simplest of the group is selected."""
    passing = [c for c in tests if c.passes]
    if not passing:
        return Round(tests, None, [], {})
    group, versus = _group(passing[0], passing[1:], group_z)
    # Within a group the data cannot tell apart, the simplest effect (fewest
    # parameters) is the answer: an arm spring's constant term is an input offset, so
    # the spring always fits an offset at least as well, with one parameter more.
    best = min(group, key=lambda c: (max(len(active_names(c.effect)), 1), -c.reduction))
    names = [best.name] + [c.name for c in group if c is not best]
    return Round(tests, best, names, versus)


def _group(top: CandidateTest, others: list[CandidateTest], group_z: float
           ) -> tuple[list[CandidateTest], dict[str, tuple[float, float]]]:
    """`top` with those of `others` not clearly worse on the held-out windows (paired
    test), and each other's (z, relative MSE excess) against `top`."""
    group, versus = [top], {}
    for other in others:
        z_bo = hac_z(np.log(other.mse / top.mse))
        worse = float(other.mse.sum() / top.mse.sum() - 1.0)
        versus[other.name] = (z_bo, worse)
        # Not significantly worse, or worse by a practically nil margin (a consistent
        # but microscopic difference is "significant" over many windows).
        if z_bo < group_z or worse < 0.05:
            group.append(other)
    return group, versus


def _without(model: Model, effect: Effect) -> Model:
    """`model` with `effect`'s parameters (or the delay) back at zero."""
    if effect.shifts_input:
        return Model(model.params, 0.0, model.effects)
    return Model(model.params, model.delay, tuple(
        with_values(e, [0.0] * len(e.param_names)) if e.name == effect.name else e
        for e in model.effects))


def backward(base: Base, selected: list[Effect], refit: Refit, bench: Bench,
             criteria: Criteria, say: Callable[[str], None]) -> tuple[Base, list[Removal]]:
    """After an addition: each earlier effect refitted out of the model in turn; one whose
    removal does not make the held-out errors worse beyond chance (the test it passed to
    get in, now for the model with it against the model without it) is dropped."""
    removals = []
    for effect in selected[:-1]:
        names = active_names(effect)
        active = [n for n in base.active if n not in names]
        say(f"  backward: is {effect.name} still needed?")
        fit, _ = refit.retried(active, _without(base.fit.model, effect), base.fit)
        err = bench.errors(fit.model)
        smaller = Base(fit, err, active)
        verdict = compare(base.fit.model, smaller, bench, criteria)
        dropped = bool(fit.converged and not verdict.beyond_chance(criteria))
        removals.append(Removal(effect.name, verdict, fit, err, dropped))
        if dropped:
            base = smaller
    return base, removals


#: Effects that contain a simpler one: an arm spring -k q1 + k q1_0 at k = 0 is an input
#: offset (on the arm, a constant torque is a constant voltage).
NESTED = {"arm_spring": "input_offset"}


def simplify(base: Base, inside: list[Effect], cands: Sequence[Effect], refit: Refit,
             bench: Bench, criteria: Criteria, say: Callable[[str], None]
             ) -> tuple[Base, list[Effect], list[Removal]]:
    """Each effect of the model that contains a simpler candidate (`NESTED`) is refitted as
    that one instead; when the model with the larger effect is not better beyond chance, the
    simpler one takes its place. (A spring picked first for the constant torque of an input
    offset, say, while another missing effect made a stiffness look useful.)"""
    swaps = []
    by_name = {c.name: c for c in cands}
    for effect in list(inside):
        simpler = by_name.get(NESTED.get(effect.name, ""))
        if simpler is None or simpler in inside:
            continue
        names = active_names(effect)
        active = [n for n in base.active if n not in names] + active_names(simpler)
        say(f"  simpler: {simpler.name} instead of {effect.name}?")
        fit, _ = refit.retried(active, _without(base.fit.model, effect), base.fit)
        err = bench.errors(fit.model)
        other = Base(fit, err, active)
        verdict = compare(base.fit.model, other, bench, criteria)
        swapped = bool(fit.converged and not verdict.beyond_chance(criteria)
                       and param_z(effect_params(fit, simpler)) >= criteria.min_param_z)
        swaps.append(Removal(effect.name, verdict, fit, err, swapped, simpler.name))
        if swapped:
            base = other
            inside = [simpler if e is effect else e for e in inside]
    return base, inside, swaps


def forward_select(nominal: Base, cands: Sequence[Effect], refit: Refit, bench: Bench,
                   criteria: Criteria, max_effects: int, top: int,
                   say: Callable[[str], None]) -> Selection:
    """Rounds of candidate tests, each adding its selected effect to the model (then a
    backward look), until none passes (at most `max_effects` rounds)."""
    base, pool, rounds, inside = nominal, list(cands), [], []
    for r in range(max_effects):
        say(f"round {r + 1}: {len(pool)} candidate(s) on top of "
            f"{'the nominal model' if not inside else ' + '.join(e.name for e in inside)}")
        tests = test_candidates(base, pool, refit, bench, criteria, top if r == 0 else
                                max(top - 1, 1), say)
        rnd = select(tests, criteria.group_z)
        best = rnd.selected
        if best is None:
            rounds.append(rnd)
            break
        base = Base(best.fit, best.verdict.err, base.active + active_names(best.effect))
        inside.append(best.effect)
        base, removals = backward(base, inside, refit, bench, criteria, say)
        gone = {m.name for m in removals if m.dropped}
        inside = [e for e in inside if e.name not in gone]
        base, inside, swaps = simplify(base, inside, cands, refit, bench, criteria, say)
        rounds.append(Round(rnd.tests, rnd.selected, rnd.group, rnd.versus_best,
                            removals + swaps))
        # Every effect not in the model is screened again on top of it (a dropped one may come
        # back): screening costs one linearisation, and an effect that did nothing on its
        # own can matter on top of another (a deadzone under Coulomb friction).
        pool = [c for c in cands if c not in inside]
        if not pool:
            break
    return Selection(rounds, base)


__all__ = ["CandidateTest", "Round", "Selection", "Removal", "test_candidates", "select",
           "backward", "simplify", "forward_select", "NESTED"]
