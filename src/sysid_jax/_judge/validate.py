"""Validation of an identified model against a measurement it was not fitted on.

`validate` returns a `Validation`: MATLAB `compare`'s fit % per angle, free run and k-step ahead
(0.2 s by default), and `resid`'s residual correlations (lags 0..25, with the input -25..25)
against the 99 % whiteness band; every simulation is `simulate_segment`'s, with the effects.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._estimate.result import Fit
from .._model.experiments import experiments
from .._model.model import FurutaParams, Model
from .._model.tables import table
from .._model.trajectory import Trajectory
from .._signals.velocity import velocity as estimate
from .._simulate.segments import Segment, simulate_segment, substeps_for


class Validation(eqx.Module):
    """Result of `validate` (arrays in the lab convention, NumPy).

    **Fields:**

    - `fit_simulation`, `fit_prediction`: fit % of (arm, pendulum), free run and k-step.
    - `horizon`, `horizon_samples`: the prediction horizon [s] and in samples.
    - `t`, `q_measured`, `q_simulated`, `q_predicted` (NaN for the first k samples), `v`.
    - `residuals`: (time, 2) residuals used by the correlation tests (`residual_kind`).
    - `lags`: (2 lags + 1,) lags [samples]; `autocorrelation`, `crosscorrelation`: (2, lags) for
      (arm, pendulum); `band`: the confidence band (same for both tests).
    - `white`, `independent`: (2,) whether each residual passes the two tests.
    """

    fit_simulation: np.ndarray
    fit_prediction: np.ndarray
    t: np.ndarray
    q_measured: np.ndarray
    q_simulated: np.ndarray
    q_predicted: np.ndarray
    v: np.ndarray
    residuals: np.ndarray
    lags: np.ndarray
    autocorrelation: np.ndarray
    crosscorrelation: np.ndarray
    band: float
    white: np.ndarray
    independent: np.ndarray
    horizon: float = eqx.field(static=True)
    horizon_samples: int = eqx.field(static=True)
    residual_kind: str = eqx.field(static=True)
    confidence: float = eqx.field(static=True)

    def __str__(self) -> str:
        ok = lambda b: "yes" if b else "no"  # noqa: E731
        rows = [[j, f"{s:.1f}", f"{p:.1f}", ok(w), ok(i)] for j, s, p, w, i in zip(
            ("arm", "pendulum"), self.fit_simulation, self.fit_prediction, self.white,
            self.independent, strict=True)]
        return (f"Validation ({self.t.shape[0]} samples; {self.horizon:g} s ahead; residual "
                f"tests at {100 * self.confidence:g} %)\n" + table(
                    ["joint", "fit % free run", f"fit % {self.horizon:g} s ahead",
                     "residuals white", "independent of input"], rows))

    def to_json(self) -> dict:
        """The validation's numbers, JSON-ready (per joint: fit %, largest correlations,
        whether the residual tests pass; the horizon, band and sample count)."""
        joints = ("arm", "pendulum")
        pos = self.lags >= 0
        return {
            "fit_simulation_percent": dict(zip(joints, map(float, self.fit_simulation),
                                               strict=True)),
            "fit_prediction_percent": dict(zip(joints, map(float, self.fit_prediction),
                                               strict=True)),
            "horizon_s": self.horizon,
            "horizon_samples": self.horizon_samples,
            "residuals": self.residual_kind,
            "confidence": self.confidence,
            "band": self.band,
            "max_abs_autocorrelation": dict(zip(joints, (
                float(np.max(np.abs(a[pos & (self.lags > 0)]))) for a in self.autocorrelation),
                strict=True)),
            "max_abs_crosscorrelation": dict(zip(joints, (
                float(np.max(np.abs(c))) for c in self.crosscorrelation), strict=True)),
            "white": dict(zip(joints, map(bool, self.white), strict=True)),
            "independent_of_input": dict(zip(joints, map(bool, self.independent), strict=True)),
            "n_samples": int(self.t.shape[0]),
        }


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """MATLAB `compare` fit % per column, over rows where `y_hat` is finite."""
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    ok = np.all(np.isfinite(y_hat), axis=-1)
    y, y_hat = y[ok], y_hat[ok]
    denom = np.linalg.norm(y - y.mean(axis=0), axis=0)
    return 100.0 * (1.0 - np.linalg.norm(y - y_hat, axis=0) / np.where(denom > 0, denom, np.nan))


def correlations(e: np.ndarray, u: np.ndarray, lags: int = 25, confidence: float = 0.99):
    """Residual autocorrelation and input cross-correlation, as MATLAB's `resid`.

    **Arguments:**

    - `e`: (time, outputs) residuals; `u`: (time,) input.
    - `lags`: largest lag M [samples]; `confidence`: of the band.

    **Returns:** (lags -M..M, autocorrelation (outputs, 2M+1), cross-correlation r_eu(tau) =
    E[e(t + tau) u(t)] normalised (outputs, 2M+1), band). Positive tau: input leads residual.
    """
    from scipy.stats import norm

    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    n = e.shape[0]
    if n <= 2 * lags:
        raise ValueError(f"the residual series ({n} samples) is too short for `lags`={lags}.")
    e = e - e.mean(axis=0)
    u = u - u.mean()
    taus = np.arange(-lags, lags + 1)
    ree0 = np.sum(e**2, axis=0) / n
    ruu0 = np.sum(u**2) / n
    auto = np.empty((e.shape[1], taus.size))
    cross = np.empty((e.shape[1], taus.size))
    for k, tau in enumerate(taus):
        a = abs(tau)
        auto[:, k] = np.sum(e[a:] * e[: n - a], axis=0) / n / ree0
        if tau >= 0:
            cross[:, k] = np.sum(e[tau:] * u[: n - tau, None], axis=0) / n
        else:
            cross[:, k] = np.sum(e[: n + tau] * u[-tau:, None], axis=0) / n
    cross = cross / np.sqrt(ree0 * ruu0)[:, None] if ruu0 > 0 else np.zeros_like(cross)
    band = float(norm.ppf(0.5 + confidence / 2) / np.sqrt(n))
    return taus, auto, cross, band


@eqx.filter_jit
def _free_run(model, x0, data, kw):
    return simulate_segment(model, x0, data, **kw)


@eqx.filter_jit
def _k_step(model, X0, data, kw):
    return jax.vmap(lambda x0, d: simulate_segment(model, x0, d, **kw)[-1])(X0, data)


def _model_of(model) -> Model:
    """The `Model` of `FurutaParams`, a `Model`, or a fit (`EnergyFit`, `ShootingFit`)."""
    if isinstance(model, Model):
        return model
    if isinstance(model, FurutaParams):
        return Model(model)
    if isinstance(model, Fit):
        return model.model
    raise TypeError(
        "`model` must be FurutaParams, a Model, or a fit (EnergyFit, ShootingFit), got "
        f"{type(model).__name__}; read a fit's JSON file with `sysid_jax.read_fit`."
    )


def validate(
    model,
    data: Trajectory,
    *,
    delay: float | None = None,
    horizon: float = 0.2,
    lags: int = 25,
    confidence: float = 0.99,
    residuals: Literal["prediction", "simulation"] = "prediction",
    velocity: str = "savgol",
    velocity_options: dict | None = None,
) -> Validation:
    """Compare an identified model with one measurement (ideally not used for fitting).

    **Arguments:**

    - `model`: `FurutaParams`, a `Model` (delay and effects included), or a fit
      (`ShootingFit`, `EnergyFit`: its `model`).
    - `data`: one unbatched `Trajectory`, any convention.
    - `delay`: input delay [s], replacing the model's; default the model's (0 for bare
      parameters).
    - `horizon`: k-step prediction horizon [s] (k = horizon / mean sample interval, >= 1).
    - `lags`, `confidence`: of the residual tests (MATLAB `resid`: 25 and 99 %).
    - `residuals`: which residuals the tests use: the k-step "prediction" errors or the free-run
      "simulation" errors.
    - `velocity`, `velocity_options`: estimator of the initial velocities when `data` has none.

    **Returns:** a `Validation`.
    """

    (tr,) = experiments(data, single=True)
    if residuals not in ("prediction", "simulation"):
        raise ValueError(f"`residuals` must be 'prediction' or 'simulation', got {residuals!r}.")
    model = _model_of(model)
    if delay is not None:
        model = Model(model.params, float(delay), model.effects)
    delay = float(model.delay)
    t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
    n = t.shape[0]
    dt = float(np.mean(np.diff(t)))
    k = max(int(round(horizon / dt)), 1)
    if n <= k + 2 * lags + 1:
        raise ValueError(
            f"`data` has {n} samples, too few for a {k}-sample horizon and {lags} lags."
        )
    qd = (np.asarray(tr.qd) if tr.qd is not None
          else estimate(t, q, velocity, **(velocity_options or {})))
    margin = int(np.ceil(abs(delay) / dt)) + 2
    zoh = tr.hold == "zoh"
    # Intervals are split at the delayed switch only when there is a delay (else half the
    # solver steps for the same result).
    kw = dict(margin=margin, zoh=zoh, substeps=substeps_for(dt, delay != 0.0),
              delayed=delay != 0.0)
    vpad = np.concatenate([np.full(margin, v[0]), v])

    # Free run over the whole record from the first measured state.
    full = Segment(jnp.asarray(t), jnp.asarray(vpad), jnp.asarray(dt))
    x0 = jnp.asarray(np.concatenate([q[0], qd[0]]))
    q_sim = np.asarray(_free_run(model, x0, full, kw))[:, :2]

    # k-step prediction: one k-sample simulation from every measured state.
    starts = np.arange(n - k)
    idx = starts[:, None] + np.arange(k + 1)[None, :]
    vidx = starts[:, None] + np.arange(margin + k + 1)[None, :]
    windows = Segment(jnp.asarray(t[idx]), jnp.asarray(vpad[vidx]), jnp.full(starts.size, dt))
    X0 = jnp.asarray(np.concatenate([q[starts], qd[starts]], axis=1))
    q_pred = np.full((n, 2), np.nan)
    q_pred[k:] = np.asarray(_k_step(model, X0, windows, kw))[:, :2]

    fit_sim = fit_percent(q, q_sim)
    fit_pred = fit_percent(q, q_pred)
    if residuals == "prediction":
        e, u = (q - q_pred)[k:], v[k:]
    else:
        e, u = q - q_sim, v
    taus, auto, cross, band = correlations(e, u, lags, confidence)
    pos = taus > 0
    return Validation(
        fit_simulation=fit_sim, fit_prediction=fit_pred, t=t, q_measured=q, q_simulated=q_sim,
        q_predicted=q_pred, v=v, residuals=e, lags=taus, autocorrelation=auto,
        crosscorrelation=cross, band=band,
        white=np.all(np.abs(auto[:, pos]) <= band, axis=1),
        independent=np.all(np.abs(cross) <= band, axis=1),
        horizon=k * dt, horizon_samples=k, residual_kind=residuals, confidence=confidence,
    )

