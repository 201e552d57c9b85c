"""The diagnosis in sentences: its conclusion and what each finding means. A suggested setting
is said by an `advice` function of a group of settings: in Python words by default
(`sysid_jax._model.advice.python_words`), as flags by the command line
(`sysid_jax.cli.flags.flag_words`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from .._judge.findings import Finding
from .._model.advice import Setting, python_words

#: A held-out k-step error within this factor of the noise floor is within noise.
WITHIN_NOISE = 1.25

Advice = Callable[[Sequence[Setting]], str]


def bound_text(finding: Finding, advice: Advice = python_words) -> str:
    """An "out_of_bounds" finding as the candidate's `bound`: the estimate and what it
    suggests."""
    ev = finding.evidence
    return f"{ev['parameter']} = {ev['value']:.3g} < 0: {ev['reason'].render(advice)}"


def finding_text(finding: Finding, advice: Advice = python_words) -> str:
    """A finding in a sentence (with a leading space, to follow another)."""
    ev, name = finding.evidence, finding.effect
    if finding.cause == "not_converged":
        return (f" The refit with {name} did not converge, even retried ({ev['message']}): its "
                "evidence is not judged.")
    if finding.cause == "out_of_bounds":
        return f" {name} would improve the held-out error, but {bound_text(finding, advice)}."
    if finding.cause == "replaced":
        return (f" {ev['instead']} took the place of {name}, which contains it, once "
                f"{ev['after']} was in the model (the larger effect no longer makes the "
                "held-out error smaller beyond chance).")
    if finding.cause == "dropped":
        return (f" {name} was dropped again once {ev['after']} was in the model (its removal "
                "no longer makes the held-out error worse beyond chance).")
    delay, dt = ev["delay"], ev["dt"]  # "continuous_input"
    return (f" The input delay estimate, {1e3 * delay:.3g} ms, is about minus half a sample "
            f"({-0.5e3 * dt:.3g} ms): no rig has a negative delay, but an input that is "
            "continuous between samples, read as held, looks like one. If the input was not "
            "held (a simulation, an analogue drive), read the files with "
            f"{advice((finding.setting,))}.")


def _times(x: float) -> str:
    """A ratio for a sentence: 1.3, 42, 30,000."""
    return f"{x:,.0f}" if x >= 100 else f"{x:.2g}"


def conclude(selected: list, groups: list, first_round: list[dict], final: dict,
             nominal: dict) -> str:
    """The verdict in a sentence, with its uncertainty, from the report's rows: the first
    round's candidates, best first, and the final and nominal models' summaries."""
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


def not_meaningful(growth: float) -> str:
    """Why a free run's fit % is not reported."""
    return (f"the model amplifies an error by e^{growth:.0f} over one unbroken stretch of the "
            "held-out data (it is held near an unstable point): a free run diverges whatever "
            "the model")


__all__ = ["WITHIN_NOISE", "Advice", "bound_text", "finding_text", "conclude",
           "not_meaningful"]
