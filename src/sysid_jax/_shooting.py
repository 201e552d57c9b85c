"""Trajectory matching by multiple shooting: fit simulated angles to measured angles.

Each experiment is cut into segments (default 0.25 s) with their own initial state (q, qd),
initialised from the data (angles, and Savitzky-Golay velocities). Every segment is simulated
(`sysid_jax._segments`, one diffrax Tsit5 step per sample interval: exact for a zero-order-hold
input); the residuals are the simulated minus the measured angles (never velocities) and the
continuity defects between consecutive segments, weighted by a penalty that makes them vanish
as the weight grows (the defect falls as 1 / weight^2; `tests/test_shooting.py` shows it).

The problem is solved by `optimistix.least_squares` with Levenberg-Marquardt. Its Jacobian is
taken in forward mode (`options={"jac": "fwd"}`): LM needs the full Jacobian, which has far
fewer columns (7 + 4 per segment) than rows (2 per sample), and the simulator's custom JVP
builds those columns from per-segment `jacfwd` over 11 inputs, never the whole problem's.

Solver details (each measured, see the tests and benchmarks/bench_fits.py): the unknowns are
scaled by the Jacobian's column norms at the start, so LM's isotropic damping acts like
Marquardt's diag(J^T J); the damped step is solved by Cholesky on the normal equations
(`lineax.Normal`, ~20x faster than XLA's CPU QR on the tall, thin Jacobian; harmless in float64
after the scaling); the trust region grows whenever the predicted reduction is half right
(optimistix's LM asks for 99 %, which quantised data rarely give, and then crawls). A poor
start first goes through a cheap warm-up on short, unlinked segments (`warmup`).

Parameterisation: theta_i = start_i * exp(z_i) for all six parameters (inertias, coupling and
gravity moment positive in the seed convention, damping positive); the input delay [s] enters
linearly (scaled by the sample interval).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ._model import PARAM_NAMES, FurutaParams
from ._segments import make_simulator
from ._trajectory import Trajectory
from ._uncertainty import marginal_covariance

#: Names of the quantities the shooting fit can estimate (the six parameters and the delay).
SHOOTING_NAMES: tuple[str, ...] = (*PARAM_NAMES, "input_delay")
# Scales of the segment-state unknowns (LM damps all unknowns alike, so keep them O(1)).
_XSCALE = np.array([1e-3, 1e-3, 1e-2, 1e-2])
_LINEAR_SOLVER = lx.Normal(lx.Cholesky())


class ConvergenceError(RuntimeError):
    """The shooting fit's solver did not converge."""


class ShootingFit(eqx.Module):
    """Result of `fit_shooting`.

    **Fields:**

    - `params`: identified `FurutaParams` (seed convention).
    - `delay`: input delay [s] (the given value when not estimated).
    - `covariance`: (7, 7) covariance of the six parameters and the delay (order
      `SHOOTING_NAMES`), marginalised over the segment initial states; zero rows for held
      quantities, infinite diagonal for combinations the data cannot determine.
    - `covariance_hac`: the same with a Newey-West (Bartlett) correction for serially
      correlated angle residuals (quantisation error is correlated when the rig moves slowly).
    - `segment_states`: (segments, 4) fitted initial states, all experiments concatenated.
    - `cost`, `residual_rms` (angles [rad]), `continuity_rms` (largest defect, scaled units).
    - `n_steps`, `result` (0 = converged, else an `optimistix.RESULTS` index), `message`.
    - `estimated`: names of the estimated quantities; `weak`: descriptions of the combinations
      that the data cannot determine (empty when all are determined).
    - `effect_params`: fitted parameters of the model's `effects` (concatenated, in the order of
      `names[7:]`); `effects`: the `Effect`s the model was extended with; `names`: names of
      every covariance row (`SHOOTING_NAMES` then the effects' parameter names).
    """

    params: FurutaParams
    delay: Float[Array, ""]
    covariance: Float[Array, "7 7"]
    covariance_hac: Float[Array, "7 7"]
    segment_states: Float[Array, "segments 4"]
    cost: Float[Array, ""]
    residual_rms: Float[Array, ""]
    continuity_rms: Float[Array, ""]
    n_steps: int = eqx.field(static=True)
    result: int = eqx.field(static=True)
    message: str = eqx.field(static=True)
    estimated: tuple[str, ...] = eqx.field(static=True)
    weak: tuple[str, ...] = eqx.field(static=True)
    segment_samples: int = eqx.field(static=True)
    effect_params: Float[Array, " k"] = eqx.field(default_factory=lambda: jnp.zeros(0))
    effects: tuple = eqx.field(static=True, default=())
    names: tuple[str, ...] = eqx.field(static=True, default=SHOOTING_NAMES)

    @property
    def converged(self) -> bool:
        return self.result == 0

    @property
    def theta(self) -> Float[Array, " 6"]:
        return self.params.to_vector()

    @property
    def std(self) -> Float[Array, " 7"]:
        return jnp.sqrt(jnp.diagonal(self.covariance))

    @property
    def std_hac(self) -> Float[Array, " 7"]:
        return jnp.sqrt(jnp.diagonal(self.covariance_hac))

    def diagnostics(self) -> dict:
        """JSON-ready summary (solver outcome, residuals, standard deviations)."""
        fin = lambda x: [float(v) if np.isfinite(v) else None for v in np.asarray(x)]  # noqa: E731
        return {
            "converged": self.converged,
            "result": self.result,
            "message": self.message,
            "n_steps": self.n_steps,
            "cost": float(self.cost),
            "residual_rms": float(self.residual_rms),
            "continuity_rms": float(self.continuity_rms),
            "delay": float(self.delay),
            "estimated": list(self.estimated),
            "std": dict(zip(self.names, fin(self.std), strict=True)),
            "std_hac": dict(zip(self.names, fin(self.std_hac), strict=True)),
            "effects": [e.name for e in self.effects],
            "effect_params": dict(zip(self.names[7:], map(float, np.asarray(self.effect_params)),
                                      strict=True)),
            "undetermined": list(self.weak),
            "segment_samples": self.segment_samples,
        }


class _LevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg-Marquardt (damped Newton descent in a classical trust region) whose region
    grows whenever the quadratic model predicts the reduction well (ratio > `high_cutoff`).

    optimistix's `LevenbergMarquardt` grows it only above 0.99; with quantised angles the ratio
    rarely gets there, the damping then stays put and the correlated parameter directions
    (the small singular values) converge linearly over a hundred steps.
    """

    rtol: float
    atol: float
    norm: Callable = optx.rms_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=_LINEAR_SOLVER)
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion(high_cutoff=0.5)
    verbose: Callable[..., None] = lambda **kw: None


class _Residuals(eqx.Module):
    """y -> weighted residuals; static configuration only, so jit caches across fits."""

    free: tuple[int, ...] = eqx.field(static=True)
    margin: int = eqx.field(static=True)
    zoh: bool = eqx.field(static=True)
    effects: tuple = eqx.field(static=True, default=())

    def unpack(self, y, args):
        # Unknowns are scaled by the Jacobian's column norms at the start (Jacobi scaling), so
        # LM's isotropic damping acts like Marquardt's diag(J^T J) damping.
        z = y[0] / args["zs"]
        x = y[1] / args["xs"]
        theta = args["theta0"]
        for k, i in enumerate(self.free):
            # `active` switches linear unknowns (delay, effects) off without recompiling: an
            # inactive one is held at zero and its Jacobian column vanishes.
            theta = theta.at[i].set(
                args["ref"][i] * jnp.exp(z[k]) if i < 6 else args["ref"][i] * z[k]
                * args["active"][k]
            )
        X0 = args["X0"] + x * _XSCALE[None, :]
        return theta, X0

    def __call__(self, y, args):
        theta, X0 = self.unpack(y, args)
        sim, _ = make_simulator(self.margin, self.zoh, effects=self.effects)
        xs = sim(theta, X0, args["data"])
        r_ang = (xs[..., :2] - args["q"]) * args["w"][..., None]
        defect = (xs[:-1, -1, :] - X0[1:]) * args["cscale"][None, :] * args["link"][:, None]
        return jnp.concatenate([r_ang.reshape(-1), defect.reshape(-1)])


def _print_progress(**kw):
    jax.debug.print(
        "iteration {:4d}  cost {:.6e}  step size {:.3e}",
        kw["num_steps"][1], kw["loss_last_accepted_step"][1], kw["step_size"][1],
    )


@eqx.filter_jit
def _solve(fn, solver, y0, args, max_steps):
    ones = (jnp.ones_like(y0[0]), jnp.ones_like(y0[1]))
    J = jax.jacfwd(lambda y: fn(y, {**args, "zs": ones[0], "xs": ones[1]}))(y0)
    zs = jnp.linalg.norm(J[0], axis=0)
    xs = jnp.linalg.norm(J[1].reshape(J[1].shape[0], -1), axis=0).reshape(y0[1].shape)
    zs = jnp.where(zs > 0, zs, 1.0)
    xs = jnp.where(xs > 0, xs, 1.0)
    args = {**args, "zs": zs, "xs": xs}
    y0 = (y0[0] * zs, y0[1] * xs)
    sol = optx.least_squares(fn, solver, y0, args, options={"jac": "fwd"},
                             max_steps=max_steps, throw=False)
    theta, X0 = fn.unpack(sol.value, args)
    r = fn(sol.value, args)
    _, jacs = make_simulator(fn.margin, fn.zoh, effects=fn.effects)
    xs, jt, jx = jacs(theta, X0, args["data"])
    return sol.value, sol.result, sol.stats["num_steps"], theta, X0, r, jt, jx


def _prepare(trajs, seg_len, margin, velocity, velocity_options, n_sparse=None):
    """Cut the experiments into equal segments (numpy), with per-segment arrays.

    Consecutive segments share their boundary sample (continuity links them). With `n_sparse`,
    only that many segments per experiment are taken, spread evenly and not linked (warm-up).
    """
    from ._signals import velocity as estimate

    t_s, v_s, q_s, w_s, x0_s, link = [], [], [], [], [], []
    n_ang = 0
    for tr in trajs:
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        n = t.shape[0]
        qd = (np.asarray(tr.qd) if tr.qd is not None
              else estimate(t, q, velocity, **(velocity_options or {})))
        L = min(seg_len, n - 1)
        S = -(-(n - 1) // L)
        starts = np.arange(S) * L
        if n_sparse is not None and n_sparse < S:
            starts = np.linspace(0, n - 1 - L, n_sparse).round().astype(int)
        total = starts[-1] + L + 1
        g = np.arange(-margin, total)
        gi = np.clip(g, 0, n - 1)
        tp = np.concatenate([t, np.full(max(total - n, 0), t[-1])])  # zero-length padded steps
        for j, s0 in enumerate(starts):
            idx = np.arange(s0, s0 + L + 1)
            t_s.append(tp[idx])
            v_s.append(v[gi[s0: s0 + L + 1 + margin]])
            q_s.append(q[np.clip(idx, 0, n - 1)])
            linked = j < len(starts) - 1 and starts[j + 1] == s0 + L
            # The boundary sample belongs to the next segment when linked.
            w = ((idx < n) & ((np.arange(L + 1) < L) | ~linked)).astype(float)
            w_s.append(w)
            n_ang += int(w.sum())
            x0_s.append(np.concatenate([q[s0], qd[s0]]))
            link.append(linked)
    dt = np.array([np.mean(np.diff(np.asarray(tr.t))) for tr in trajs]).mean()
    data = {"t": jnp.asarray(np.stack(t_s)), "vext": jnp.asarray(np.stack(v_s)),
            "dt": jnp.full(len(t_s), dt)}
    return data, np.stack(q_s), np.stack(w_s), np.stack(x0_s), np.array(link[:-1]), n_ang, dt


def _start_vector(start, data) -> np.ndarray:
    if start is None:
        from ._energy import fit_energy

        # A start only needs to be near: the default estimator, without the automatic choice.
        start = fit_energy(data, velocity="savgol")
    if hasattr(start, "params"):
        start = start.params
    if not isinstance(start, FurutaParams):
        start = FurutaParams.from_vector(start)
    theta = np.array(start.to_vector(), dtype=float)
    if theta.shape != (6,):
        raise ValueError(f"`start` must be the parameters of one rig, got shape {theta.shape}.")
    for i in range(4):
        if not theta[i] > 0:
            raise ValueError(
                f"`start` has {PARAM_NAMES[i]} = {theta[i]:.4g}, but it must be positive in the "
                "seed convention; check the data's `Convention` (pendulum_zero, signs)."
            )
    # Damping is kept positive by the log parameterisation; a start at or below zero (the energy
    # fit can return one for a nearly undamped joint) is lifted to a small positive value.
    theta[4:] = np.maximum(theta[4:], 1e-3 * theta[0])
    return theta


def fit_shooting(
    data: Trajectory | Sequence[Trajectory],
    *,
    start: FurutaParams | None = None,
    segment: float | None = 0.25,
    fixed: Sequence[str] = (),
    delay: float = 0.0,
    estimate_delay: bool = False,
    max_delay: float = 0.05,
    continuity_weight: float = 10.0,
    velocity: str = "savgol",
    velocity_options: dict | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_steps: int = 100,
    progress: bool | Callable[..., None] = False,
    throw: bool = True,
    weak_threshold: float = 1e6,
    hac_lags: int = 20,
    warmup: tuple[float, int] | None = (0.1, 25),
    effects: Sequence = (),
    effect_start: Sequence[float] | None = None,
    active: Sequence[str] | None = None,
) -> ShootingFit:
    """Identify the parameters by multiple shooting on the measured angles.

    Needs `jax.config.update("jax_enable_x64", True)` for the accuracy quoted in the tests.

    **Arguments:**

    - `data`: one `Trajectory`, a batched one, or a list of experiments of one rig (fitted
      jointly: shared parameters, own segment states). Velocities are not needed; `qd`, when
      present, only initialises the segment states.
    - `start`: starting parameters (`FurutaParams` or an `EnergyFit`); default
      `fit_energy(data, velocity="savgol")`.
    - `segment`: segment length [s]; None fits each experiment by single shooting.
    - `fixed`: names (from `SHOOTING_NAMES`) held at their start values.
    - `delay`, `estimate_delay`, `max_delay`: input delay [s], whether to estimate it (an extra
      unknown; the input is shifted by linear interpolation), and the largest delay supported.
    - `continuity_weight`: penalty weight of the continuity defects (relative to one segment's
      worth of angle residuals; larger enforces continuity more tightly).
    - `velocity`, `velocity_options`: estimator for the initial segment velocities.
    - `rtol`, `atol`, `max_steps`: Levenberg-Marquardt termination.
    - `progress`: True prints iteration, cost and step size; or a callable as optimistix's
      `verbose`.
    - `throw`: raise `ConvergenceError` when the solver fails (else return the result code).
    - `weak_threshold`: relative singular value (of the column-scaled marginal information)
      below which a direction counts as undetermined (infinite standard deviation, a warning).
    - `hac_lags`: bandwidth [samples] of the Newey-West correction in `covariance_hac`.
    - `warmup`: (segment length [s], number of segments per experiment) of a first, cheap fit
      on short unlinked segments that brings a poor start near the optimum; None to skip.
    - `effects`: unmodelled effects to extend the model with (`sysid_jax._effects.Effect`s or
      their names); their parameters are estimated too (linear parameterisation scaled by each
      effect's `param_scales`), starting from `effect_start` (default zeros: the nominal model).
      The `input_delay` effect is the same as `estimate_delay=True`.
    - `active`: names of the effect parameters (and "input_delay") to estimate; the other
      effect parameters are held at zero. Unlike `fixed`, changing `active` reuses the compiled
      solver, which is what a search over candidate effects wants. Default: all.

    **Returns:** a `ShootingFit`.
    """
    from ._effects import get_effect
    from ._segments import effect_slices

    trajs = _experiments(data)
    effects = tuple(get_effect(e) for e in effects)
    if any(e.shifts_input for e in effects):
        estimate_delay = True
    slices = effect_slices(effects)
    names = SHOOTING_NAMES + tuple(n for e in effects if not e.shifts_input
                                   for n in e.param_names)
    scales = np.array([sc for e in effects if not e.shifts_input for sc in e.param_scales])
    n_eff = len(names) - 7
    e0 = np.zeros(n_eff) if effect_start is None else np.asarray(effect_start, dtype=float)
    if e0.shape != (n_eff,):
        raise ValueError(f"`effect_start` must have {n_eff} values ({names[7:]}), "
                         f"got shape {e0.shape}.")
    unknown = [f for f in fixed if f not in names]
    if unknown:
        raise ValueError(f"`fixed` names {unknown} are not among {names}.")
    if abs(delay) > max_delay:
        raise ValueError(f"`delay`={delay} exceeds `max_delay`={max_delay}.")
    if segment is not None and not segment > 0:
        raise ValueError(f"`segment` must be a positive length in seconds or None, got {segment}.")
    theta0 = np.concatenate([_start_vector(start, trajs), [delay], e0])
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    seg_len = max(int(round(segment / dt)), 5) if segment is not None else 10**12
    margin = int(np.ceil(max_delay / dt)) + 2 if (estimate_delay or delay != 0.0) else 0
    free = [i for i in range(6) if PARAM_NAMES[i] not in fixed]
    if estimate_delay and "input_delay" not in fixed:
        free.append(6)
    free += [7 + k for k in range(n_eff) if names[7 + k] not in fixed]
    if active is not None:
        stray = [a for a in active if a not in names[6:]]
        if stray:
            raise ValueError(f"`active` names {stray} are not among {names[6:]}.")
    on = np.array([1.0 if (i < 6 or active is None or names[i] in active) else 0.0
                   for i in free])
    del slices  # the simulator finds each effect's parameters itself (effect_slices)
    verbose = _print_progress if progress is True else progress
    common = dict(free=free, margin=margin, velocity=velocity, velocity_options=velocity_options,
                  continuity_weight=continuity_weight, verbose=verbose, effects=effects,
                  scales=scales, on=on)
    if warmup is not None and warmup[0] * 1.5 < seg_len * dt:
        # Warm-up: short, unlinked segments spread over the data. Over a short horizon the
        # predicted angles are nearly linear in the parameters, so LM reaches the basin of the
        # long-segment problem from a poor start, at a fraction of the cost (few unknowns).
        w_len = max(int(round(warmup[0] / dt)), 5)
        out = _stage(trajs, theta0, w_len, n_sparse=int(warmup[1]), rtol=1e-4, atol=1e-4,
                     max_steps=max_steps, **common)
        if out["result"] == 0:
            theta0 = np.asarray(out["theta"])
    out = _stage(trajs, theta0, seg_len, n_sparse=None, rtol=rtol, atol=atol,
                 max_steps=max_steps, **common)
    r_ang, w, link = out["r_ang"], out["w"], out["link"]
    theta_np = np.asarray(out["theta"])
    free = [i for i, o in zip(free, on, strict=True) if o]  # what was really estimated
    dtheta = np.array([theta_np[i] if i < 6 else dt if i == 6 else scales[i - 7] for i in free])
    cov, cov_hac, weak = marginal_covariance(
        out["jt"], out["jx"], r_ang, w, link, out["cscale"], free, dtheta, _XSCALE,
        2 * out["n_ang"], n_exp=len(trajs), names=names, threshold=weak_threshold,
        hac_lags=hac_lags,
    )
    if weak:
        warnings.warn(
            "the data cannot determine these parameter combinations (their standard deviations "
            f"are reported as infinite): {'; '.join(weak)}.", stacklevel=2,
        )
    defect = out["defect"]
    fit = ShootingFit(
        params=FurutaParams.from_vector(out["theta"][:6]),
        delay=out["theta"][6],
        covariance=jnp.asarray(cov),
        covariance_hac=jnp.asarray(cov_hac),
        segment_states=out["X0"],
        cost=jnp.asarray(0.5 * (np.sum(r_ang**2) + np.sum(defect**2))),
        residual_rms=jnp.asarray(np.sqrt(np.sum(r_ang**2) / max(2 * out["n_ang"], 1))),
        continuity_rms=jnp.asarray(np.sqrt(np.mean(defect**2)) if defect.size else 0.0),
        n_steps=out["n_steps"],
        result=out["result"],
        message=out["message"],
        estimated=tuple(names[i] for i in free),
        weak=tuple(weak),
        segment_samples=out["L"],
        effect_params=jnp.asarray(out["theta"][7:]),
        effects=effects,
        names=names,
    )
    if throw and not fit.converged:
        raise ConvergenceError(
            f"the shooting fit did not converge after {fit.n_steps} steps: {fit.message} "
            "Try a better `start` (the energy fit), shorter `segment`s or more `max_steps`."
        )
    return fit


def _experiments(data) -> list[Trajectory]:
    if isinstance(data, Trajectory):
        trajs = data.unpad() if data.batch_shape else [data]
    else:
        trajs = list(data)
    if not trajs:
        raise ValueError("`data` holds no experiments.")
    for i, tr in enumerate(trajs):
        if not isinstance(tr, Trajectory):
            raise TypeError(f"experiment {i} of `data` is a {type(tr).__name__}, not a Trajectory.")
        if tr.batch_shape:
            raise ValueError(f"experiment {i} of `data` is batched; pass a list of single ones.")
        if tr.n_samples < 10:
            raise ValueError(f"experiment {i} has {tr.n_samples} samples; the fit needs >= 10.")
    holds = {tr.hold for tr in trajs}
    if len(holds) != 1:
        raise ValueError(f"all experiments must share one `hold`, got {sorted(holds)}.")
    return [tr.to_seed() for tr in trajs]


def _stage(trajs, theta0, seg_len, *, n_sparse, free, margin, velocity, velocity_options,
           continuity_weight, verbose, rtol, atol, max_steps, effects=(), scales=(),
           on=None) -> dict:
    """One Levenberg-Marquardt solve on one segmentation; numpy outputs."""
    sdata, q, w, X0, link, n_ang, dt = _prepare(trajs, seg_len, margin, velocity,
                                                velocity_options, n_sparse)
    L = sdata["t"].shape[1] - 1
    cw = continuity_weight * np.sqrt(L)
    T = L * dt
    cscale = cw * np.array([1.0, 1.0, T, T])
    args = {
        "theta0": jnp.asarray(theta0),
        "ref": jnp.asarray(np.concatenate([theta0[:6], [dt], scales])),
        "X0": jnp.asarray(X0), "data": sdata, "q": jnp.asarray(q), "w": jnp.asarray(w),
        "cscale": jnp.asarray(cscale), "link": jnp.asarray(link, float),
        "active": jnp.asarray(np.ones(len(free)) if on is None else on),
    }
    ref = np.concatenate([theta0[:6], [dt], scales])
    # log-parameters start at 0 (theta = start); linear ones (delay, effects) at start / scale.
    z0 = np.array([0.0 if i < 6 else theta0[i] / ref[i] for i in free])
    if on is not None:
        z0 = z0 * on
    y0 = (jnp.asarray(z0), jnp.zeros_like(args["X0"]))
    fn = _Residuals(tuple(free), margin, trajs[0].hold == "zoh", tuple(effects))
    # Normal equations with Cholesky: the Jacobian is tall and thin (20,000 x 86 for 10 s at
    # 1 kHz), where XLA's CPU QR is ~20x slower than forming J^T J; the column scaling keeps
    # the squared condition number harmless in float64.
    solver = _LevenbergMarquardt(rtol=rtol, atol=atol, **({"verbose": verbose} if verbose else {}))
    y, result, n_steps, theta, X0f, r, jt, jx = _solve(fn, solver, y0, args, max_steps)
    r = np.asarray(r)
    return {
        "theta": np.asarray(theta), "X0": np.asarray(X0f), "result": _result_index(result),
        "message": optx.RESULTS[result] or "converged", "n_steps": int(n_steps),
        "r_ang": r[: q.size].reshape(q.shape), "defect": r[q.size:], "w": w, "link": link,
        "jt": np.asarray(jt), "jx": np.asarray(jx), "cscale": cscale, "n_ang": n_ang, "L": L,
    }


def _result_index(result) -> int:
    if result == optx.RESULTS.successful:
        return 0
    return int(np.asarray(result._value))  # the enumeration's integer code


__all__ = ["ShootingFit", "ConvergenceError", "fit_shooting", "SHOOTING_NAMES"]
