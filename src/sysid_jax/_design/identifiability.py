"""What an experiment can determine, before or after it is recorded: each quantity's expected
standard deviation, the weakest combinations and the effect pairs it cannot tell apart.

`identifiability` returns an `Identifiability` from one angle Jacobian at the nominal model: the
standard deviations under the encoders' rounding (the white-noise Cramer-Rao bound beside them),
the weakest directions in log units, and each `Pair`'s distance in noise units.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._model.effects import EFFECTS, get_effect
from .._model.experiments import experiments
from .._model.model import PARAM_NAMES, FurutaParams, Model, as_model
from .._model.trajectory import Trajectory
from .._simulate.withheld import REFERENCE_MAGNITUDE
from .information import (
    COUNTS_PER_REV,
    angle_jacobian_jit,
    information,
    quantisation_sigma,
    quantised_covariance,
    setting,
    std_from,
    std_from_covariance,
    value_of,
)

DELAY = "input_delay"


class Pair(eqx.Module):
    """Two effects and the distance of their predictions [noise standard deviations]. Final."""

    first: str
    second: str
    distance: float


class Identifiability(eqx.Module):
    """What an experiment determines (docs/design/design-of-experiments.md). Final.

    **Fields:** `names`, `values`, `std` (physical units: a trajectory fit under the
    encoders' rounding, `information.quantised_covariance`), `std_white` (the Cramer-Rao
    bound under white noise of the same variance), `relative` (std / |value|) of the
    quantities asked for; `weakest`: (relative std, {name: weight}) of the least determined
    directions, weakest first; `detectability`: {effect: distance from the nominal model};
    `pairs`: every effect pair, closest first; `threshold`: below it a pair is inseparable;
    `sigma` [rad], `counts_per_rev`, `samples`, `seconds`: the noise and the record;
    `counts_source`: where `counts_per_rev` came from ("given", "read from the angles'
    step", or "assumed": the angles show no encoder grid, so 2048 is a guess and the std a
    lower bound at best). The noise is the encoders' rounding alone: errors of the model,
    which dominate on a real rig, are not in it.
    """

    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray
    std_white: np.ndarray
    relative: np.ndarray
    weakest: list[tuple[float, dict[str, float]]]
    detectability: dict[str, float]
    pairs: list[Pair]
    threshold: float
    sigma: float
    counts_per_rev: int
    samples: int
    seconds: float
    information: np.ndarray = eqx.field(repr=False)
    counts_source: str = "given"

    @property
    def inseparable(self) -> list[Pair]:
        """The pairs this experiment cannot tell apart (distance below `threshold`)."""
        return [p for p in self.pairs if p.distance < self.threshold]

    @property
    def worst(self) -> tuple[str, float]:
        """The quantity with the largest relative standard deviation, and that."""
        i = int(np.argmax(self.relative))
        return self.names[i], float(self.relative[i])

    @property
    def noise_assumption(self) -> str:
        """The noise the standard deviations assume, in one sentence."""
        where = {"given": "given", "read": "read from the angles' step",
                 "assumed": "not known: the angles show no encoder grid, so this is a guess; "
                 "give `counts_per_rev=`"}[self.counts_source]
        return (f"the rounding of {self.counts_per_rev} counts/rev ({where}), "
                f"{self.sigma * 1e3:.3g} mrad per angle; model errors, which dominate on a "
                "real rig, are not included, so these are lower bounds")

    def to_json(self) -> dict:
        num = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731
        return {
            "samples": self.samples, "seconds": self.seconds, "counts_per_rev": self.counts_per_rev,
            "counts_source": self.counts_source, "noise_std_rad": self.sigma,
            "noise": self.noise_assumption,
            "std": {n: num(s) for n, s in zip(self.names, self.std, strict=True)},
            "std_white_noise_bound": {n: num(s) for n, s in zip(self.names, self.std_white,
                                                                  strict=True)},
            "relative_std": {n: num(s) for n, s in zip(self.names, self.relative, strict=True)},
            "weakest": [{"relative_std": num(s), "direction": d} for s, d in self.weakest],
            "detectability": self.detectability,
            "pairs": [{"effects": [p.first, p.second], "distance": p.distance}
                      for p in self.pairs],
            "inseparable": [[p.first, p.second] for p in self.inseparable],
            "threshold": self.threshold,
        }

    def lines(self) -> list[str]:
        """The report, as printed by `sysid-jax identifiability`."""
        out = [f"noise assumed: {self.noise_assumption}.",
               f"expected standard deviations ({self.samples} samples over {self.seconds:g} s, "
               f"{self.counts_per_rev} counts/rev, noise {self.sigma * 1e3:.3g} mrad):"]
        w = max(map(len, self.names))
        for n, v, s, r in zip(self.names, self.values, self.std, self.relative, strict=True):
            out.append(f"  {n:<{w}}  {v:11.5g} +- {s:9.3g}  ({100 * r:.3g} %)")
        out.append("weakest combinations (relative changes):")
        for s, d in self.weakest:
            terms = " ".join(f"{x:+.2f} {n}" for n, x in d.items())
            out.append(f"  {100 * s:.3g} % along [{terms}]")
        bad = self.inseparable
        out.append(f"effect pairs this experiment cannot separate (distance < "
                   f"{self.threshold:g} noise std): "
                   + (", ".join(f"{p.first} / {p.second} ({p.distance:.2g})" for p in bad)
                      if bad else "none"))
        weak = [f"{e} ({d:.2g})" for e, d in self.detectability.items() if d < self.threshold]
        if weak:
            out.append("effects too small to detect at their reference size: " + ", ".join(weak))
        return out


def identifiability(
    model: Model | FurutaParams | None,
    data: Trajectory | tuple[np.ndarray, np.ndarray],
    *,
    counts_per_rev: int | None = None,
    effects: Sequence[str] | None = None,
    estimate: Sequence[str] = (),
    magnitudes: dict[str, Sequence[float]] | None = None,
    threshold: float = 3.0,
    weakest: int = 3,
) -> Identifiability:
    """What the experiment `data` determines (docs/design/design-of-experiments.md).

    Needs `jax.config.update("jax_enable_x64", True)`.

    **Arguments:**

    - `model`: the rig's model; None for `qube_servo2()` with a planned input and the energy
      fit of a recording.
    - `data`: a recording (`Trajectory`: its input, from its first angles with velocities
      estimated there) or a planned input `(t, v)` (from rest, hanging).
    - `counts_per_rev`: encoder counts per turn; default the step read from the recording's angles,
      else 2048, said to be assumed (`counts_source`).
    - `effects`: candidate effects for the pairs (default all built-in ones).
    - `estimate`: effects (and "input_delay") whose parameters join the six in the standard
      deviations.
    - `magnitudes`: each effect's size for the pairs (default `REFERENCE_MAGNITUDE`).
    - `threshold`: distance [noise std] below which a pair is inseparable.
    - `weakest`: how many weakest combinations to report.
    """
    t, v, x0, model, counts, source = _experiment(data, model, counts_per_rev)
    effects = list(EFFECTS) if effects is None else [get_effect(e).name for e in effects]
    mags = {**REFERENCE_MAGNITUDE, **(magnitudes or {})}
    unknown = [e for e in [*effects, *estimate] if e not in EFFECTS]
    if unknown:
        raise ValueError(f"unknown effects {unknown}; the built-in ones are {list(EFFECTS)}.")
    dt = float(np.mean(np.diff(t)))
    base = Model(model.params, model.delay, ())
    full = as_model(base, effects=[e for e in EFFECTS if e != DELAY])
    free = [*PARAM_NAMES, DELAY] + [n for e in full.effects for n in e.param_names]
    unk, margin, substeps, _ = setting(full, 1.0 / dt, free, delayed=True)
    states, J = angle_jacobian_jit(unk, jnp.asarray(t), jnp.asarray(v), jnp.asarray(x0),
                                   margin=margin, substeps=substeps, delayed=True)
    J, q_sim = np.asarray(J), np.asarray(states)[:, :2]
    sigma = quantisation_sigma(counts)
    cols = {n: i for i, n in enumerate(unk.names)}
    x_cols = list(range(unk.size, unk.size + 4))
    scale = np.abs(np.asarray(unk.physical_step(jnp.zeros(unk.size))))

    # The quantities asked for: the six, then the named ones.
    own = list(PARAM_NAMES)
    for e in estimate:
        own += [DELAY] if e == DELAY else list(get_effect(e).param_names)
    idx = [cols[n] for n in own]
    Jq = J[..., idx + x_cols]
    F = np.asarray(information(jnp.asarray(Jq), sigma, len(idx)))
    values = np.concatenate([np.asarray(model.params.to_vector()),
                             [value_of(model, n) for n in own[6:]]])
    std_white = std_from(F, scale[idx])
    cov = quantised_covariance(Jq, q_sim, 2 * np.pi / counts, len(idx))
    std = std_from_covariance(cov, scale[idx])
    relative = np.where(np.abs(values) > 0, std / np.maximum(np.abs(values), 1e-300), np.inf)
    weak = _weakest(F, own, weakest)

    # Effect predictions and their distances.
    Jf = J.reshape(-1, J.shape[-1]) / sigma
    base_cols = [cols[n] for n in PARAM_NAMES] + x_cols
    shift = {}
    for e in effects:
        names = [DELAY] if e == DELAY else list(get_effect(e).param_names)
        m = np.asarray(mags.get(e, (0.0,) * len(names)), dtype=float)
        shift[e] = (names, Jf[:, [cols[n] for n in names]] @ (m / scale[[cols[n] for n in names]]))
    detect = {e: _residual(shift[e][1], Jf[:, base_cols]) for e in effects}
    pairs = []
    for i, a in enumerate(effects):
        for b in effects[i + 1:]:
            ab = _residual(shift[a][1], Jf[:, base_cols + [cols[n] for n in shift[b][0]]])
            ba = _residual(shift[b][1], Jf[:, base_cols + [cols[n] for n in shift[a][0]]])
            pairs.append(Pair(a, b, float(min(ab, ba))))
    pairs.sort(key=lambda p: p.distance)
    return Identifiability(
        names=tuple(own), values=values, std=std, std_white=std_white, relative=relative,
        weakest=weak, detectability=detect, pairs=pairs, threshold=threshold, sigma=sigma,
        counts_per_rev=counts, samples=int(t.size), seconds=float(t[-1] - t[0]), information=F,
        counts_source=source)


def _residual(y: np.ndarray, X: np.ndarray) -> float:
    """|y - X X^+ y|: what is left of `y` after the best combination of the columns of X."""
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return float(np.linalg.norm(y - X @ coef))


def _weakest(F, names, k):
    """The k least determined directions of the information `F` (z units: log units for
    the six parameters), as (std along the unit direction, {name: weight}), the largest
    weight positive."""
    lam, V = np.linalg.eigh(F)
    out = []
    for j in np.argsort(lam)[:k]:
        vec = V[:, j] * np.sign(V[np.argmax(np.abs(V[:, j])), j])
        order = np.argsort(-np.abs(vec))
        out.append((float(1 / np.sqrt(lam[j])) if lam[j] > 0 else float("inf"),
                    {names[i]: float(vec[i]) for i in order if abs(vec[i]) >= 0.1}))
    return out


def _experiment(data, model, counts):
    """(t, v, lab initial state, model, counts, where the counts came from) of a recording
    or a planned input."""
    from .._signals.quantise import encoder_step

    if not isinstance(data, tuple):
        (tr,) = experiments(data, single=True)
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        if tr.qd is not None:
            qd0 = np.asarray(tr.qd, dtype=float)[0]
        else:
            from .._signals.velocity import velocity

            qd0 = velocity(t, q, "savgol")[0]
        x0 = np.concatenate([q[0], qd0])
        if model is None:
            from .._estimate.energy import fit_energy

            try:
                model = fit_energy(tr).params
            except ValueError as e:
                raise ValueError(f"the recording's energy fit, which gives the model here, "
                                 f"failed ({' '.join(str(e).split())}); give the rig's model "
                                 "(`model=`).") from e
        source = "given"
        if counts is None:
            step = encoder_step(q)
            counts = int(round(2 * np.pi / step)) if step > 0 else COUNTS_PER_REV
            source = "read" if step > 0 else "assumed"
    else:
        try:
            t, v = (np.asarray(a, dtype=float) for a in data)
        except (TypeError, ValueError):
            raise TypeError("`data` must be a Trajectory or a pair (t, v) of arrays.") from None
        if t.ndim != 1 or t.shape != v.shape or t.size < 10:
            raise ValueError(f"a planned input needs 1-D `t` and `v` of equal length (at least "
                             f"10 samples), got {t.shape} and {v.shape}.")
        x0 = np.array([0.0, np.pi, 0.0, 0.0])
        if model is None:
            from .._model.model import qube_servo2

            model = qube_servo2()
        source = "assumed" if counts is None else "given"
        counts = COUNTS_PER_REV if counts is None else counts
    return t, v, x0, as_model(model), int(counts), source


__all__ = ["Identifiability", "Pair", "identifiability"]
