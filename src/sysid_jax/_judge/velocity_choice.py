"""The velocity estimator chosen by how well the identified model predicts held-out data.

Model selection: it fits the energy method on folds, scores held-out k-step predictions and
compares the candidates by paired tests, so it sits above the estimators it calls.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import equinox as eqx
import numpy as np
from tqdm.auto import tqdm

from .._estimate.energy import auto_stride, default_quadrature, fit_energy
from .._estimate.lstsq import IdentifiabilityError, IllConditionedWarning
from .._model.experiments import experiments
from .._model.model import FurutaParams
from .._model.trajectory import Trajectory
from .._signals.velocity import (
    DEFAULT_VELOCITY,
    AbstractVelocitySetting,
    Options,
    estimate_velocities,
    label,
)
from .._simulate.predict import Windows, cut_windows, kstep_errors

DEFAULT_CANDIDATES: tuple[tuple[str, dict], ...] = (
    *(("savgol", {"window": w}) for w in (0.01, 0.015, 0.02, 0.03, 0.04)),
    *(("butter", {"cutoff": c}) for c in (20.0, 30.0, 50.0, 80.0)),
    *(("kalman", {"cutoff": c}) for c in (15.0, 20.0, 30.0, 45.0)),
)


# The fits' default estimator, kept unless the held-out data show another one to be better.
PREFERRED_VELOCITY: tuple[str, dict] = (DEFAULT_VELOCITY.method, dict(DEFAULT_VELOCITY.options))


class VelocityChoice(AbstractVelocitySetting):
    """What `choose_velocity` chose, and why: a velocity setting, so pass it as `velocity=`.
    Final.

    **Fields:**

    - `method`, `options`: the chosen estimator.
    - `scores`: one dict per candidate: `method`, `options`, `score` (RMS k-step-ahead angle
      prediction error on the held-out data [rad]; inf where the fit failed), `excess` (the
      mean log ratio of its block errors to the best candidate's, in standard errors: 0 for
      the best),
      `admissible` (not significantly worse than the best) and `theta`.
    - `reason`: why the chosen one was chosen, in words.
    - `horizon`, `n_windows`: prediction horizon [s] and number of held-out windows scored.
    """

    method: str = eqx.field(default=DEFAULT_VELOCITY.method, static=True)
    options: Mapping = eqx.field(default=DEFAULT_VELOCITY.options, static=True,
                                 converter=Options)
    reason: str = eqx.field(default="", static=True)
    scores: tuple[dict, ...] = eqx.field(default=(), repr=False)
    horizon: float = float("nan")
    n_windows: int = 0

    def table(self) -> str:
        """The scores as text, best first; `*` marks the choice, `~` the admissible others."""
        rows = sorted(self.scores, key=lambda s: s["score"])
        mark = lambda s: "*" if (s["method"], s["options"]) == (self.method, self.options) \
            else ("~" if s["admissible"] else " ")  # noqa: E731
        return "\n".join(f"{mark(s)} {s['method']:>7} {s['options']!s:<22} {s['score']:.6e} "
                         f"({s['excess']:+.1f} SE)" for s in rows)


def _middle(tr: Trajectory, max_samples: int | None) -> Trajectory:
    """The middle `max_samples` samples of `tr` (all of them if it is not longer)."""
    if max_samples is None or tr.n_samples <= max_samples:
        return tr
    a = (tr.n_samples - max_samples) // 2
    part = slice(a, a + max_samples)
    return Trajectory(tr.t[part], tr.q[part], tr.v[part],
                      None if tr.qd is None else tr.qd[part], hold=tr.hold,
                      convention=tr.convention)


def choose_velocity(
    data: Trajectory | Sequence[Trajectory],
    candidates: Sequence[tuple[str, dict]] | None = None,
    *,
    holdout: float = 0.3,
    horizon: float = 0.5,
    observe: float = 0.05,
    spacing: float = 0.1,
    prefer: tuple[str, dict] | None = PREFERRED_VELOCITY,
    fit_options: dict | None = None,
    progress: bool = False,
    max_samples: int | None = 100_000,
) -> VelocityChoice:
    """Choose the velocity estimator by how well the identified model predicts held-out data.

    Two-way hold-out in time: each experiment's last `holdout` fraction is predicted by the
    model fitted (`fit_energy`) on the rest, and its first `holdout` fraction by the model fitted
    on the rest; each fit is one contiguous piece, as the final fit on the whole record is.
    Velocities are estimated once on the whole record per candidate. Windows start every
    `spacing` seconds in the held-out parts; in each, the model's state is fitted to the
    first `observe` seconds of angles and the model predicts the next `horizon` seconds
    (`sysid_jax._simulate.predict`). The score is the RMS angle prediction error; smoothness
    plays no part.

    The rule: the candidates whose mean squared prediction error exceeds the best one's by
    less than two standard errors (paired on the log of the errors of blocks of windows
    `horizon` long) are
    *admissible*: the held-out data cannot tell them apart. Among them `prefer` (the energy
    fit's default) is kept if it is admissible, otherwise the best score wins: the good
    settings' scores differ by less than their noise, so the minimum alone would pick among
    them by chance (docs/notes.md has the measurement).

    **Arguments:**

    - `data`: one experiment, a batch, or a list (angles only; velocities are ignored).
    - `candidates`: (method, options) pairs; default `DEFAULT_CANDIDATES` (5 Savitzky-Golay
      windows, 4 Butterworth and 4 Kalman cut-offs). Cut-offs above 0.45 times the sample rate
      are skipped.
    - `holdout`: fraction held out at each end (0 < holdout <= 0.5).
    - `horizon`, `observe`, `spacing`: prediction windows [s] (see above).
    - `prefer`: the candidate kept while admissible; None to always take the best score.
    - `fit_options`: keyword arguments for `fit_energy` (rows, window, quadrature, stride, ...),
      as for the fit the choice serves; by default those of a fit on estimated velocities.
    - `progress`: a progress bar over the candidates on stderr.
    - `max_samples`: the choice is made on at most this many samples per experiment (the
      middle of a longer one): a filter's merit is a property of the rate, the encoder and the
      motion, which a long record repeats, while the choice's cost grows with its length.
      None uses everything.

    **Returns:** a `VelocityChoice`.
    """
    if not 0 < holdout <= 0.5:
        raise ValueError(f"`holdout` must be in (0, 0.5], got {holdout}.")
    trajs = [_middle(tr, max_samples) for tr in experiments(data)]
    folds = _folds(trajs, holdout, horizon, observe, spacing)
    fs = 1.0 / float(np.median(np.diff(np.asarray(trajs[0].t))))
    cands = _candidates(DEFAULT_CANDIDATES if candidates is None else candidates, fs)
    scores = _score(cands, trajs, folds, _fit_options(fit_options, trajs[0]), progress)
    pref = next((c for c, cand in enumerate(cands) if prefer is not None
                 and cand == (prefer[0], dict(prefer[1]))), None)
    if not scores.ok.any():
        return _fallback(cands, scores, pref, horizon, folds.n_windows)
    best = int(np.argmin(scores.score))
    excess = _excess(scores, folds, best, horizon, spacing)
    decision = _decide(cands, excess, best, pref)
    table = tuple({"method": mth, "options": o, "score": float(sc), "excess": float(ex),
                   "admissible": bool(ad), "theta": th.mean(0)}
                  for (mth, o), sc, ex, ad, th in zip(cands, scores.score, excess,
                                                      decision.admissible, scores.thetas,
                                                      strict=True))
    return VelocityChoice(method=cands[decision.chosen][0], options=cands[decision.chosen][1],
                          scores=table, reason=decision.reason, horizon=horizon,
                          n_windows=folds.n_windows)


@dataclass(frozen=True)
class _Folds:
    """The two-way hold-out in time (fold 0: fit on the start, score the end; fold 1: fit on
    the end, score the start).

    **Fields:**

    - `fitted`: per fold, each experiment's fitted piece.
    - `windows`: per fold, the prediction windows in the held-out pieces.
    """

    fitted: tuple[list[slice], list[slice]]
    windows: tuple[Windows, Windows]

    @property
    def n_windows(self) -> int:
        return sum(w.t.shape[0] for w in self.windows)


@dataclass(frozen=True)
class _Scores:
    """The candidates' held-out scores.

    **Fields:**

    - `thetas`: (candidates, 2, 6) parameters fitted on each fold; NaN where a fit failed.
    - `mse`: (candidates, windows) mean squared k-step error [rad^2] of each window, the
      folds' windows concatenated; inf for a candidate whose fits or predictions failed.
    """

    thetas: np.ndarray
    mse: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(candidates,) whether every window was predicted."""
        return np.all(np.isfinite(self.mse), axis=1)

    @property
    def score(self) -> np.ndarray:
        """(candidates,) RMS held-out k-step error [rad]."""
        return np.sqrt(np.mean(self.mse, axis=1))


@dataclass(frozen=True)
class _Decision:
    """The chosen candidate's index, why, and which candidates were admissible."""

    chosen: int
    reason: str
    admissible: np.ndarray


def _folds(trajs: list[Trajectory], holdout: float, horizon: float, observe: float,
           spacing: float) -> _Folds:
    hold = trajs[0].hold
    test = ([], [])  # per fold: the held-out pieces
    fitted = ([], [])  # per fold: each experiment's fitted piece
    for i, tr in enumerate(trajs):
        n = tr.n_samples
        m = int(round(holdout * n))
        dt = float(np.median(np.diff(np.asarray(tr.t))))
        if m * dt < observe + horizon + dt:
            raise ValueError(
                f"experiment {i} has {n} samples: too few to hold out {holdout:.0%} for windows "
                f"of `observe` + `horizon` = {observe + horizon:.3g} s; use a shorter `horizon`."
            )
        for f, (fit, held) in enumerate(((slice(0, n - m), slice(n - m, n)),
                                         (slice(m, n), slice(0, m)))):
            fitted[f].append(fit)
            test[f].append(Trajectory(tr.t[held], tr.q[held], tr.v[held], hold=hold))
    windows = tuple(cut_windows(test[f], horizon=horizon, observe=observe, step=spacing)
                    for f in range(2))
    return _Folds(fitted, windows)


def _candidates(candidates: Sequence[tuple[str, dict]], fs: float) -> list[tuple[str, dict]]:
    """The candidates usable at the sample rate `fs` [Hz]."""
    cands = [(mth, dict(o)) for mth, o in candidates
             if not (mth in ("butter", "kalman") and o.get("cutoff", 0) >= 0.45 * fs)]
    if not cands:
        raise ValueError("no velocity candidate is usable at this sample rate; pass `candidates`.")
    return cands


def _fit_options(fit_options: dict | None, first: Trajectory) -> dict:
    """`fit_energy` options of a fit on estimated velocities, where `fit_options` leaves them
    to the defaults."""
    fit_options = dict(fit_options or {})
    # The candidates' velocities are estimates: fit them as fit_energy fits its own (four-point
    # quadrature, a row at every sample), not as given velocities, whose automatic row spacing
    # is 10 ms: scored with sparser rows than the final fit uses, the choice drifts to noisier
    # settings (docs/notes.md).
    if fit_options.get("quadrature") is None:
        fit_options["quadrature"] = default_quadrature(estimated=True)
    if fit_options.get("stride", "auto") == "auto":
        fit_options["stride"] = auto_stride(first, estimated=True)
    return fit_options


def _score(cands: list[tuple[str, dict]], trajs: list[Trajectory], folds: _Folds,
           fit_options: dict, progress: bool = False) -> _Scores:
    """Each candidate's velocities, its fit on each fold and that fit's held-out errors."""
    hold = trajs[0].hold
    thetas = np.full((len(cands), 2, 6), np.nan)
    mse = np.full((len(cands), folds.n_windows), np.inf)
    bar = tqdm(cands, desc="velocity choice", unit="candidate", file=sys.stderr,
               disable=not progress, leave=False)
    for c, (mth, o) in enumerate(bar):
        try:
            with_v = [estimate_velocities(tr, mth, **o) for tr in trajs]
        except np.linalg.LinAlgError:  # e.g. a Kalman smoother's banded solve on long gaps
            continue  # this candidate cannot be scored: its errors stay infinite
        per = []
        for f in range(2):
            parts = [Trajectory(tr.t[s_], tr.q[s_], tr.v[s_], tr.qd[s_], hold=hold)
                     for tr, s_ in zip(with_v, folds.fitted[f], strict=True)]
            try:
                with warnings.catch_warnings():  # the final fit warns, not these
                    warnings.simplefilter("ignore", IllConditionedWarning)
                    fit = fit_energy(parts, velocity=None, allow_unphysical=True,
                                     **fit_options)
                thetas[c, f] = np.asarray(fit.theta)
            except IdentifiabilityError:
                break
            err = kstep_errors(FurutaParams.from_vector(thetas[c, f]), folds.windows[f],
                               zoh=hold == "zoh")
            with np.errstate(over="ignore", invalid="ignore"):  # a diverged prediction: inf
                per.append(np.nan_to_num(np.mean(err**2, axis=(1, 2)), nan=np.inf))
        else:
            mse[c] = np.concatenate(per)
    return _Scores(thetas, mse)


def _fallback(cands: list[tuple[str, dict]], scores: _Scores, pref: int | None,
              horizon: float, n_windows: int) -> VelocityChoice:
    """The preferred candidate, when no candidate's held-out prediction was usable."""
    if pref is None:
        raise IdentifiabilityError(
            "no velocity candidate gave a usable energy fit on the held-out split (the "
            "data may be too weak to identify the rig); pass `prefer` to fall back.")
    return VelocityChoice(
        method=cands[pref][0], options=cands[pref][1],
        scores=tuple({"method": mth, "options": o, "score": np.inf, "excess": np.inf,
                      "admissible": False, "theta": th.mean(0)}
                     for (mth, o), th in zip(cands, scores.thetas, strict=True)),
        reason="kept the preferred setting: no candidate's held-out prediction was usable "
        "(the fits on part of the data failed or their predictions diverged)",
        horizon=horizon, n_windows=n_windows)


def _excess(scores: _Scores, folds: _Folds, best: int, horizon: float,
            spacing: float) -> np.ndarray:
    """(candidates,) mean log ratio of each candidate's block errors to the best one's, in
    standard errors (inf for the unusable ones)."""
    mse, n_cands = scores.mse, scores.mse.shape[0]
    # Paired comparison with the best over blocks of consecutive windows about `horizon` long
    # (windows `spacing` apart overlap, so single windows are not independent).
    g = max(int(round(horizon / spacing)), 1)
    blocks = []
    for w, f0 in ((folds.windows[0], 0), (folds.windows[1], folds.windows[0].t.shape[0])):
        k = w.t.shape[0] // g * g
        blocks.append(mse[:, f0:f0 + k].reshape(n_cands, -1, g).mean(-1) if k else
                      mse[:, f0:f0 + w.t.shape[0]].mean(-1, keepdims=True))
    blocks = np.concatenate(blocks, axis=1)
    # On the log of the block errors: ratios are far more even across blocks than differences
    # (one badly predicted swing would otherwise drown a consistent excess in its noise).
    with np.errstate(invalid="ignore", divide="ignore"):
        diff = np.log(blocks) - np.log(blocks[best])[None]
        se = diff.std(axis=1, ddof=1) / np.sqrt(diff.shape[1]) if diff.shape[1] > 1 else \
            np.full(n_cands, np.inf)
        excess = np.where(diff.mean(1) == 0, 0.0, diff.mean(1) / se)
    return np.where(scores.ok, excess, np.inf)


def _decide(cands: list[tuple[str, dict]], excess: np.ndarray, best: int,
            pref: int | None) -> _Decision:
    """The preferred candidate while admissible (within two standard errors of the best),
    else the best."""
    admissible = excess < 2.0
    if pref is not None and admissible[pref]:
        return _Decision(pref, (
            f"kept the preferred {label(*cands[pref])}: its held-out error is "
            f"within two standard errors of the best ({excess[pref]:.1f} SE)"), admissible)
    reason = "the best held-out prediction"
    if pref is not None:
        reason += (f"; the preferred {label(*cands[pref])} is "
                   f"{excess[pref]:.1f} standard errors worse")
    return _Decision(best, reason, admissible)
