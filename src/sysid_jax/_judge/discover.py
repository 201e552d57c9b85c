"""Discovery: a residual torque from the feature dictionary, for the gap no library effect
explains (`diagnose`'s last step).

`discover` screens the dictionary's families (each feature divided by its RMS on the fitting
data) by their score statistic at the final model's fit, refits the best by shooting on top of
it and keeps one only by the library candidates' held-out test (at most `SLOTS` features).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._estimate.shooting import ShootingFit
from .._estimate.shooting.score import score_residual_slots
from .._model.dictionary import Family, dictionary
from .._model.model import Model, mass_and_forces
from .._model.residual import SLOTS, ResidualTorque, feature_values, slot_names, with_features
from .._model.trajectory import Trajectory
from .._signals.velocity import savgol_derivative
from .._signals.velocity import velocity as estimate
from .evidence import MAX_DELAY, Base, Bench, Criteria, Refit, Verdict, compare


def _samples(trajs: Sequence[Trajectory]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles, filtered velocities and input of every sample of `trajs` (in the lab
    convention, as `sysid_jax._model.experiments.experiments` gives them), stacked."""
    q, qd, v = [], [], []
    for tr in trajs:
        t, qq = np.asarray(tr.t, dtype=float), np.asarray(tr.q, dtype=float)
        q.append(qq)
        qd.append(estimate(t, qq, "savgol"))
        v.append(np.asarray(tr.v, dtype=float))
    return np.concatenate(q), np.concatenate(qd), np.concatenate(v)


def families_for(trajs: Sequence[Trajectory]) -> list[Family]:
    """The dictionary for these data (lab convention), each feature divided by its RMS on
    them (a feature that is zero on them, a saturation level above the input, say, is left
    out)."""
    q, qd, v = _samples(trajs)
    out = []
    for fam in dictionary(float(np.max(np.abs(v)))):
        feats = []
        for f in fam.features:
            spec = jnp.asarray([dataclasses.replace(f, norm=1.0).row()])
            val = np.asarray(feature_values(spec, jnp.asarray(q), jnp.asarray(qd),
                                            jnp.asarray(v)))[:, 0]
            rms = float(np.sqrt(np.mean(val**2)))
            feats.append(dataclasses.replace(f, norm=rms))
        if all(f.norm > 1e-12 for f in feats):
            out.append(dataclasses.replace(fam, features=tuple(feats)))
    return out


def with_residual(model: Model, features, keep: int = 0) -> Model:
    """`model` with its `ResidualTorque` (one is appended when it has none) holding
    `features`: the first `keep` slots keep their coefficients (features found before), the
    others start at zero."""
    def place(e):
        new = with_features(e, list(features))
        for i in range(keep):
            name = f"c{i + 1}"
            new = eqx.tree_at(lambda r, n=name: getattr(r, n), new, getattr(e, name))
        return new

    effects = model.effects
    if not any(isinstance(e, ResidualTorque) for e in effects):
        if keep:
            raise ValueError("`keep` needs a model with a ResidualTorque to keep from.")
        effects = (*effects, ResidualTorque())
    return Model(model.params, model.delay,
                 tuple(place(e) if isinstance(e, ResidualTorque) else e for e in effects))


#: Choices of features in a screen of the whole dictionary with every slot free (the
#: families packed two features a choice).
_FIRST_PASS_BATCHES = -(-sum(len(f.features) for f in dictionary(1.0)) // SLOTS)


def screen(fit: ShootingFit, trajs: Sequence[Trajectory], families: Sequence[Family], *,
           kept: Sequence = (), max_delay: float) -> list[tuple[Family, float]]:
    """Every family's score statistic on top of `fit` (whose residual torque holds `kept`),
    best first, by its excess over its degrees of freedom in their own units. The families
    are packed into the free slots, a choice of features per batch, and scored from one
    linearisation (`score_residual_slots`)."""
    free = SLOTS - len(kept)
    # First fit, largest families first: as few choices as the slots allow.
    batches: list[list[Family]] = []
    for fam in sorted(families, key=lambda f: -len(f.features)):
        room = [b for b in batches if sum(len(f.features) for f in b) + len(fam.features) <= free]
        if room:
            room[0].append(fam)
        else:
            batches.append([fam])
    if not batches:
        return []
    specs, groups = [], []
    for batch in batches:
        feats = list(kept) + [f for fam in batch for f in fam.features]
        specs.append(np.asarray(with_features(ResidualTorque(), feats).spec))
        names, at, labels = slot_names(feats), len(kept), []
        for fam in batch:
            labels.append(names[at: at + len(fam.features)])
            at += len(fam.features)
        groups.append(labels)
    # Padded (empty choices, scored and dropped) to the batches of a first pass over the
    # whole dictionary, so that every pass runs one compiled program.
    pad = max(_FIRST_PASS_BATCHES, len(specs)) - len(specs)
    specs += [specs[-1]] * pad
    groups += [[]] * pad
    model = with_residual(fit.model, list(kept), keep=len(kept))
    scores = score_residual_slots(fit, trajs, model, np.stack(specs), groups,
                                  max_delay=max_delay)
    scored = [(fam, s) for batch, row in zip(batches, scores[:len(batches)], strict=True)
              for fam, s in zip(batch, row, strict=True)]
    k = lambda fam: len(fam.features)  # noqa: E731
    return sorted(scored, key=lambda fs: -(fs[1] - k(fs[0])) / np.sqrt(2 * k(fs[0])))


def terms_of(fit: ShootingFit, family: Family, at: int) -> list[dict]:
    """The family's terms in a fit whose residual torque holds it from slot `at`: the
    coefficient per unit of the feature (V-equivalent) and its HAC std."""
    residual = next(e for e in fit.model.effects if isinstance(e, ResidualTorque))
    std = dict(zip(fit.names, np.asarray(fit.std_hac), strict=True))
    out = []
    for i, f in enumerate(family.features):
        name = f"c{at + i + 1}"
        s = float(std[name])
        out.append({"name": f.name, "coefficient": float(getattr(residual, name)) / f.norm,
                    "std": s / f.norm if np.isfinite(s) else None})
    return out


def series(final: Model, found: Model, family: Family, at: int,
           trajs: Sequence[Trajectory]) -> dict:
    """For the figure: the family's torque and the final model's torque residual (from
    filtered accelerations) on its joint, against its first variable, over the samples of
    `trajs` (lab convention)."""
    joint = 0 if family.joint == "arm" else 1
    q, qd, v = _samples(trajs)
    qdd = np.concatenate([savgol_derivative(np.asarray(tr.t, dtype=float),
                                            np.asarray(tr.q, dtype=float), 0.03,
                                            deriv=2) for tr in trajs])
    residual = next(e for e in found.effects if isinstance(e, ResidualTorque))
    c = jnp.stack([getattr(residual, n) for n in residual.param_names])
    vals = np.asarray(feature_values(residual.spec, jnp.asarray(q), jnp.asarray(qd),
                                     jnp.asarray(v)))
    mine = list(range(at, at + len(family.features)))
    torque = vals[:, mine] @ np.asarray(c)[mine]
    need = _torque_residual(final, q, qd, qdd, v)[:, joint]
    x_name = family.variables[0]
    x = {"q1": q[:, 0], "q2": q[:, 1], "q1d": qd[:, 0], "q2d": qd[:, 1], "v": v}[x_name]
    return {"x": x, "x_name": x_name, "torque": torque, "residual": need,
            "joint": family.joint}


@eqx.filter_jit
def _required(model: Model, q, qd, qdd, v):
    def one(q, qd, qdd, v):
        u, t1, t2, extra = model.effect_terms(q, qd, v)
        M, f = mass_and_forces(model.params, q, qd, u, t1, t2, extra)
        return M @ qdd - f

    return jax.vmap(one)(q, qd, qdd, v)


def _torque_residual(model: Model, q, qd, qdd, v) -> np.ndarray:
    """(n, 2) M qdd - f: the torque (V-equivalent) the model lacks at each sample (the input
    is taken undelayed: a figure's approximation)."""
    return np.asarray(_required(model, *(jnp.asarray(a) for a in (q, qd, qdd, v))))


@dataclass(frozen=True)
class Found:
    """A family refitted on top of a model and judged on the held-out windows.

    **Fields:** `family`; `at` (its first slot); `score` (its screening statistic); `fit`
    (the refit); `retried`; `verdict` (against the model it extends); `terms` (`terms_of`);
    `param_z` (the largest |coefficient| / std); `passes`.
    """

    family: Family
    at: int
    score: float
    fit: ShootingFit
    retried: bool
    verdict: Verdict
    terms: list[dict]
    param_z: float
    passes: bool


@dataclass(frozen=True)
class Unexplained:
    """What the verdict leaves, and what the dictionary search found in it.

    **Fields:**

    - `gap_share`: the share of the nominal held-out gap above the noise floor that the
      verdict's model leaves.
    - `over_floor`: the verdict's held-out k-step MSE over the noise floor.
    - `searched`: whether the search ran (not when the remaining gap is within noise).
    - `found`: the families kept, in order; `tried`: every family refitted.
    - `final`: the model with them (the verdict's when none).
    - `series`: per kept family, the figure's arrays (`series`).
    """

    gap_share: float
    over_floor: float
    searched: bool
    found: list[Found]
    tried: list[Found]
    final: Base
    series: list[dict]


def _judge(fam: Family, score: float, base: Base, kept: list, refit: Refit, bench: Bench,
           criteria: Criteria) -> Found:
    feats = kept + list(fam.features)
    start = with_residual(base.fit.model, feats, keep=len(kept))
    active = base.active + slot_names(feats)[len(kept):]
    fit, retried = refit.retried(active, start, base.fit)
    verdict = compare(fit.model, base, bench, criteria)
    terms = terms_of(fit, fam, len(kept))
    pz = max(((abs(t["coefficient"]) / t["std"]) if t["std"] else 0.0) for t in terms)
    passes = bool(fit.converged and verdict.beyond_chance(criteria)
                  and pz >= criteria.min_param_z)
    return Found(fam, len(kept), score, fit, retried, verdict, terms, float(pz), passes)


def discover(final: Base, nominal: Base, refit: Refit, bench: Bench, criteria: Criteria,
             say: Callable[[str], None], *, top: int = 3, max_found: int = 2,
             min_over_floor: float = 1.25, enough: float = 0.8) -> Unexplained:
    """The dictionary search on top of the verdict's model `final` (docs/design/judging.md).

    - `top`: families refitted in the first pass (the best by score); later passes refit
      one fewer (at least one), as forward selection does in its later rounds.
    - `max_found`: most families kept (passes of the search).
    - `min_over_floor`: the search runs only when the verdict leaves a held-out k-step MSE
      at least this many times the noise floor.
    - `enough`: a family that passes and removes this share of the remaining gap ends its
      pass (the families after it by score are not refitted).
    """
    floor = criteria.floor
    m_nom, m_fin = float(nominal.mse.mean()), float(final.mse.mean())
    gap_share = (0.0 if m_nom - floor <= 0.05 * floor
                 else float(min(max(m_fin - floor, 0.0) / (m_nom - floor), 1.0)))
    over = m_fin / floor
    if over < min_over_floor:
        say(f"discovery: the verdict leaves {over:.2f} x the noise floor; not searched")
        return Unexplained(gap_share, over, False, [], [], final, [])
    families = families_for(refit.data)
    base, kept, found, tried = final, [], [], []
    for k in range(max_found):
        # Another pass looks for another mechanism: the families of a kind already found (the
        # neighbouring saturation levels, say) would only refine it.
        pool = [f for f in families if len(f.features) <= SLOTS - len(kept)
                and (f.joint, f.kind) not in {(x.family.joint, x.family.kind) for x in found}]
        if not pool:
            break
        ranked = screen(base.fit, refit.data, pool, kept=kept, max_delay=MAX_DELAY)
        n_top = top if k == 0 else max(top - 1, 1)
        say("discovery: screened " + f"{len(pool)} feature families; best "
            + ", ".join(f"{f.label} {s:.0f}" for f, s in ranked[:n_top]))
        chosen = [(f, s) for f, s in ranked[:n_top] if s > 2 * len(f.features)]
        results = []
        for i, (fam, s) in enumerate(chosen):
            say(f"  family {i + 1} of {len(chosen)}: {fam.label}")
            results.append(_judge(fam, s, base, kept, refit, bench, criteria))
            if results[-1].passes and results[-1].verdict.reduction >= enough:
                break  # the next by score could remove at most the little that is left
        tried += results
        passing = [r for r in results if r.passes]
        if not passing:
            break
        best = max(passing, key=lambda r: (r.verdict.reduction, r.verdict.mse_reduction))
        found.append(best)
        kept += list(best.family.features)
        base = Base(best.fit, best.verdict.err,
                    base.active + slot_names(kept)[best.at:])
        if float(base.mse.mean()) / floor < min_over_floor:
            break  # what is left is within noise: the test that started the search
    plots = [series(final.fit.model, f.fit.model, f.family, f.at, refit.data) for f in found]
    return Unexplained(gap_share, over, True, found, tried, base, plots)


__all__ = ["families_for", "with_residual", "screen", "terms_of", "series", "discover",
           "Unexplained", "Found"]
