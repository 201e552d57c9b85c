"""Trajectory matching by multiple shooting: fit simulated angles to measured angles.

Each experiment is cut into segments with their own initial state (q, qd). Every segment is
simulated from it (`sysid_jax._segments`: fixed steps inside each sample interval, exact for a
held input and for a fractional input delay); the residuals are the simulated minus the
measured angles (never velocities) and the continuity defects between consecutive segments,
weighted by a penalty that makes them vanish as the weight grows (the defect falls as
1 / weight^2; `tests/test_shooting.py` shows it).

**The unknowns** are one pytree, the `Model` (six parameters, delay, each effect's own
parameters); which of its leaves are estimated is a partition mask built from names
(`sysid_jax._unknowns`), plus the segment states.

**The solve** exploits the structure (`sysid_jax._lm`): a segment's 4 states touch only its
own angle residuals and the two continuity defects beside it, so Levenberg-Marquardt
eliminates them with a Schur complement onto the shared unknowns. Memory and time grow
linearly with the data (150 runs of 4 s at 125 Hz: `benchmarks/bench_scale.py`).

**Convergence on violent data** comes from three stages:

1. *States from the data.* Each segment's state starts from the angles and filtered
   velocities, then is fitted to its first 50 ms of angles with the parameters held (one
   4-unknown `optimistix.least_squares` per segment, vmapped): filtered velocities of a
   pendulum at 25 rad/s sampled at 125 Hz are off by more than a continuity penalty tolerates.
2. *Warm-up* (`warmup`): short, unlinked segments. Over a short horizon the predicted angles
   are nearly linear in the parameters, so the fit reaches the basin of the long-segment
   problem from a poor start (the energy fit of real data, say).
3. *Linked segments*, from states refitted under the warm-up's parameters. If the solve
   stagnates or runs out of steps it is restarted once from freshly fitted states.

When it still fails, the message says which segments fit worst and which quantity moved most.

Parameterisation: theta_i = start_i * exp(z_i) for the six parameters (positive in the lab
convention), the delay in samples, effect parameters in units of their `param_scales`.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from .._jit.persistent import persistent_jit
from .._model.effects import Effect, get_effect
from .._model.model import PARAM_NAMES, FurutaParams, G, Model, as_model
from .._model.trajectory import Trajectory
from .._signals.velocity import estimate_velocities
from .._signals.velocity import velocity as estimate
from .._simulate.segments import Segment, simulate_segment, substeps_for
from . import lm as lm
from .covariance import marginal_covariance
from .energy import energy_rows, fit_energy
from .result import Fit, refuse_unphysical
from .unknowns import DELAY, Unknowns, leaf_names, make_unknowns

#: Names of the quantities the shooting fit can estimate besides effects (the six parameters
#: and the delay).
SHOOTING_NAMES: tuple[str, ...] = (*PARAM_NAMES, DELAY)
# Scales of the segment-state unknowns (q [rad], qd [rad/s]).
_XSCALE = np.array([1e-3, 1e-3, 1e-2, 1e-2])
# Weight of the prior on the shared unknowns in the first restart, relative to the largest
# diagonal entry of their information at its start (see `_solve`); each further restart
# multiplies it by PRIOR_GROWTH. The first solve has none.
PRIOR = 1e-6
PRIOR_GROWTH = 1e3


class ConvergenceError(RuntimeError):
    """The shooting fit's solver did not converge."""


class ShootingFit(Fit):
    """Result of `fit_shooting` (the `Fit` protocol). Final.

    **Fields:**

    - `model`: the identified `Model` (parameters, delay, effects with their parameters).
    - `covariance`: `Float[np.ndarray, "names names"]`, covariance of the quantities in
      `names` (the six parameters, the delay, the effects' parameters), marginalised over the
      segment initial states; zero rows for held quantities, infinite diagonal for
      combinations the data cannot determine.
    - `covariance_hac`: the same with a Newey-West (Bartlett) correction for serially
      correlated angle residuals (quantisation error is correlated when the rig moves slowly).
    - `segment_states`: (segments, 4) fitted initial states, all experiments concatenated.
    - `cost`, `residual_rms` (angles [rad]), `continuity_rms` (largest defect, scaled units).
    - `n_steps`, `result` (0 = converged, else a `sysid_jax._lm` code), `message`.
    - `estimated`: names of the estimated quantities; `weak`: descriptions of the combinations
      that the data cannot determine (empty when all are determined).
    - `names`: names of every covariance row.

    **Properties** (the `Fit` protocol): `params`, `std` (`Float[np.ndarray, "names"]`; and
    `std_hac`), `converged`, `to_json()`.
    """

    model: Model
    covariance: Float[np.ndarray, "names names"] = eqx.field(converter=np.asarray)
    covariance_hac: Float[np.ndarray, "names names"] = eqx.field(converter=np.asarray)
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
    names: tuple[str, ...] = eqx.field(static=True, default=SHOOTING_NAMES)
    method: ClassVar[str] = "shooting"

    @property
    def params(self) -> FurutaParams:
        return self.model.params

    @property
    def delay(self) -> Float[Array, ""]:
        return self.model.delay

    @property
    def effects(self) -> tuple[Effect, ...]:
        return self.model.effects

    @property
    def effect_params(self) -> Float[Array, " k"]:
        """The effects' parameters, in the order of `names[7:]`."""
        leaves = [getattr(e, n) for e in self.model.effects for n in e.param_names]
        return jnp.stack(leaves) if leaves else jnp.zeros(0)

    @property
    def converged(self) -> bool:
        return self.result == 0

    @property
    def theta(self) -> Float[Array, " 6"]:
        return self.params.to_vector()

    @property
    def std_hac(self) -> Float[np.ndarray, " names"]:
        return np.sqrt(np.clip(np.diagonal(np.asarray(self.covariance_hac, dtype=float)), 0.0,
                               None))

    def details(self) -> dict:
        """The solver's outcome, residuals, the HAC std by name, what was estimated."""
        fin = lambda x: [float(v) if np.isfinite(v) else None for v in np.asarray(x)]  # noqa: E731
        return {
            "result": self.result,
            "message": self.message,
            "n_steps": self.n_steps,
            "cost": float(self.cost),
            "residual_rms": float(self.residual_rms),
            "continuity_rms": float(self.continuity_rms),
            "estimated": list(self.estimated),
            "std_hac": dict(zip(self.names, fin(self.std_hac), strict=True)),
            "undetermined": list(self.weak),
            "segment_samples": self.segment_samples,
        }


# ------------------------------------------------------------------------ the residuals


class _Segments(eqx.Module):
    """The segmented data (arrays) and how to simulate it (static)."""

    data: Segment  # batched: t (S, n1), vext (S, m), dt (S,)
    q: Float[Array, "S n1 2"]
    w: Float[Array, "S n1"]
    X0: Float[Array, "S 4"]
    link: Float[Array, " L"]
    cscale: Float[Array, " 4"]
    margin: int = eqx.field(static=True)
    zoh: bool = eqx.field(static=True)
    delayed: bool = eqx.field(static=True)
    substeps: int = eqx.field(static=True)

    def simulate(self, model: Model, x0, data: Segment):
        return simulate_segment(model, x0, data, margin=self.margin,
                                zoh=self.zoh, delayed=self.delayed, substeps=self.substeps)

    def states(self, unk: Unknowns, z, x):
        model = unk.to_model(z)
        X0 = self.X0 + x * _XSCALE[None, :]
        return jax.vmap(self.simulate, in_axes=(None, 0, 0))(model, X0, self.data)

    def residuals(self, states, x):
        r = (states[..., :2] - self.q) * self.w[..., None]
        X0 = self.X0 + x * _XSCALE[None, :]
        c = (states[:-1, -1] - X0[1:]) * self.cscale[None, :] * self.link[:, None]
        return r, c

    def cost(self, unk, z, x):
        r, c = self.residuals(self.states(unk, z, x), x)
        return 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))

    def jacobians(self, unk, z, x):
        """(r, c, A, B, Cz, Cx, cn): the residuals and their Jacobians (`lm.assemble`'s
        arguments)."""
        model_of = unk.to_model

        def one(z, x0, data):
            out = self.simulate(model_of(z), x0, data)
            return out, out

        X0 = self.X0 + x * _XSCALE[None, :]
        (Jz, Jx), states = jax.vmap(jax.jacfwd(one, argnums=(0, 1), has_aux=True),
                                    in_axes=(None, 0, 0))(z, X0, self.data)
        r, c = self.residuals(states, x)
        xs = jnp.asarray(_XSCALE)
        A, Cz = self._z_rows(Jz)
        B = Jx[..., :2, :] * xs[None, None, None, :] * self.w[..., None, None]
        rows = (self.cscale[None, :] * self.link[:, None])  # (L, 4)
        Cx = Jx[:-1, -1] * xs[None, None, :] * rows[..., None]
        cn = -xs[None, :] * rows
        return r, c, A, B, Cz, Cx, cn

    def _z_rows(self, Jz):
        """The angle and continuity rows (A, Cz) of the states' Jacobian (S, n1, 4, P)."""
        A = Jz[..., :2, :] * self.w[..., None, None]
        rows = (self.cscale[None, :] * self.link[:, None])  # (L, 4)
        return A, Jz[:-1, -1] * rows[..., None]

    def columns(self, unk, x, cols):
        """(A, Cz) for the unknowns `cols` alone, at z = 0: a forward pass with len(cols)
        tangents instead of one per unknown and state."""
        X0 = self.X0 + x * _XSCALE[None, :]
        cols = jnp.asarray(cols)

        def one(cv, x0, data):
            return self.simulate(unk.to_model(jnp.zeros(unk.size).at[cols].set(cv)), x0, data)

        Jc = jax.vmap(jax.jacfwd(one), in_axes=(None, 0, 0))(jnp.zeros(cols.shape[0]), X0,
                                                              self.data)
        return self._z_rows(Jc)

    def linearise(self, unk, z, x):
        """(cost, blocks, r, c, A, B): the residuals with their per-segment Jacobians."""
        r, c, A, B, Cz, Cx, cn = self.jacobians(unk, z, x)
        blocks = lm.assemble(r, c, A, B, Cz, Cx, cn)
        cost = 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))
        return cost, blocks, r, c, A, B


_SINK: list = [None]  # where the compiled loop's progress goes (set by `_stage`)


def _report(stage, step, cost, lam, ok):
    sink = _SINK[0]
    if sink is not None:
        sink(int(stage), int(step), float(cost), float(lam), bool(ok))


@persistent_jit
def _solve(seg: _Segments, unk: Unknowns, x0, active, stage, crawl, prior, max_steps, ftol,
           xtol, report: bool):
    # In restarts, a prior on z (centred on the restart's point, weight `prior` of the largest
    # diagonal of the information): directions the data barely determine (a pendulum that
    # never swings) stay near it instead of drifting for a hundred steps towards zero or
    # infinity. The first solve has none (`prior` = 0), so a fit that converges there is the
    # data's alone; the covariance always uses the data alone.
    _, b0 = seg.linearise(unk, jnp.zeros(unk.size), x0)[:2]
    mu = prior * jnp.max(jnp.diag(b0.Hzz), initial=0.0)

    def linearise(z, x):
        cost, b = seg.linearise(unk, z, x)[:2]
        return cost + 0.5 * mu * jnp.sum(z**2), b._replace(
            Hzz=b.Hzz + mu * jnp.eye(unk.size), gz=b.gz + mu * z)

    def cost_of(z, x):
        return seg.cost(unk, z, x) + 0.5 * mu * jnp.sum(z**2)

    out = lm.levenberg_marquardt(
        linearise, cost_of,
        jnp.zeros(unk.size), x0, active=active, max_steps=max_steps, ftol=ftol, xtol=xtol,
        progress=_report if report else None, progress_args=(stage,), crawl=crawl,
    )
    return out


@persistent_jit
def _final(seg: _Segments, unk: Unknowns, z, x):
    """The linearisation at (z, x): cost, residuals, Jacobians, and the marginal information
    F, Hxx^-1 U^T and gradient of z with the segment states profiled out (Gauss-Newton);
    last, the continuity rows' Jacobians (Cz, Cx, cn: `lm.assemble`'s)."""
    r, c, A, B, Cz, Cx, cn = seg.jacobians(unk, z, x)
    blocks = lm.assemble(r, c, A, B, Cz, Cx, cn)
    cost = 0.5 * (jnp.sum(r**2) + jnp.sum(c**2))
    F, Yz = lm.marginal_information(blocks)
    g = blocks.gz - jnp.einsum("sxp,sx->p", Yz, blocks.gx)
    return cost, r, c, A, B, F, Yz, g, (Cz, Cx, cn)


@persistent_jit
def _refine_states(seg: _Segments, unk: Unknowns, z, observe: int, max_steps: int = 8):
    """Each segment's initial state fitted to its first `observe` + 1 angles, parameters held:
    one small least-squares problem per segment (4 unknowns), solved by optimistix's
    Levenberg-Marquardt under `jax.vmap`. A short window keeps the fit nearly linear in the
    state and costs a fraction of a segment. A segment whose solve fails keeps its start."""
    model = unk.to_model(z)
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9)

    def one(x0, data, q, w):
        data = Segment(data.t[: observe + 1], data.vext, data.dt)
        q, w = q[: observe + 1], w[: observe + 1]

        def residuals(x, _):
            return (seg.simulate(model, x, data)[:, :2] - q) * w[:, None]

        sol = optx.least_squares(residuals, solver, x0, options={"jac": "fwd"},
                                 max_steps=max_steps, throw=False)
        good = jnp.all(jnp.isfinite(sol.value)) & jnp.all(jnp.isfinite(residuals(sol.value,
                                                                                   None)))
        return jnp.where(good, sol.value, x0)

    X = jax.vmap(one)(seg.X0, seg.data, seg.q, seg.w)
    return (X - seg.X0) / _XSCALE[None, :]


# ----------------------------------------------------------------------- data preparation


@dataclass(frozen=True)
class _Cut:
    """The experiments cut into equal segments (NumPy), one row per segment.

    **Fields:**

    - `t`: (S, n1) sample times; `vext`: (S, m) input, `margin` samples before the segment
      included; `dt`: (S,) sample interval; `q`: (S, n1, 2) measured angles; `w`: (S, n1)
      angle weights (0 for padding and for a boundary sample the next segment owns);
      `X0`: (S, 4) initial states from the data; `link`: (S - 1,) 1 where a segment continues
      into the next one.
    - `where`: (experiment index, start time [s]) of each segment.
    - `n_ang`: number of weighted angle samples.
    """

    t: np.ndarray
    vext: np.ndarray
    dt: np.ndarray
    q: np.ndarray
    w: np.ndarray
    X0: np.ndarray
    link: np.ndarray
    where: list[tuple[int, float]]
    n_ang: int


def _prepare(trajs, seg_len, margin, velocity, velocity_options, n_sparse=None) -> _Cut:
    """Cut the experiments into equal segments (numpy), with per-segment arrays.

    Consecutive segments share their boundary sample (continuity links them). With `n_sparse`,
    only that many segments per experiment are taken, spread evenly and not linked (warm-up).
    """

    t_s, v_s, q_s, w_s, x0_s, link, where = [], [], [], [], [], [], []
    n_ang = 0
    for e, tr in enumerate(trajs):
        t, q, v = (np.asarray(a, dtype=float) for a in (tr.t, tr.q, tr.v))
        n = t.shape[0]
        qd = (np.asarray(tr.qd) if tr.qd is not None
              else estimate(t, q, velocity, **(velocity_options or {})))
        L = min(seg_len, n - 1)
        S = -(-(n - 1) // L)
        starts = np.arange(S) * L
        if n_sparse is not None and n_sparse < S:
            starts = np.unique(np.linspace(0, n - 1 - L, n_sparse).round().astype(int))
        total = starts[-1] + L + 1
        g = np.arange(-margin, total)
        gi = np.clip(g, 0, n - 1)
        tp = np.concatenate([t, np.full(max(total - n, 0), t[-1])])  # zero-length padded steps
        for j, s0 in enumerate(starts):
            idx = np.arange(s0, s0 + L + 1)
            t_s.append(tp[idx])
            v_s.append(v[gi[s0: s0 + L + 1 + margin]])
            q_s.append(q[np.clip(idx, 0, n - 1)])
            linked = n_sparse is None and j < len(starts) - 1 and starts[j + 1] == s0 + L
            # The boundary sample belongs to the next segment when linked.
            w = ((idx < n) & ((np.arange(L + 1) < L) | ~linked)).astype(float)
            w_s.append(w)
            n_ang += int(w.sum())
            x0_s.append(np.concatenate([q[s0], qd[s0]]))
            link.append(linked)
            where.append((e, float(t[s0])))
    dt = np.array([np.mean(np.diff(np.asarray(tr.t))) for tr in trajs]).mean()
    return _Cut(t=np.stack(t_s), vext=np.stack(v_s), dt=np.full(len(t_s), dt),
                q=np.stack(q_s), w=np.stack(w_s), X0=np.stack(x0_s),
                link=np.array(link[:-1], dtype=float), where=where, n_ang=n_ang)


def _segments(cut: _Cut, *, margin, zoh, delayed, substeps, continuity_weight) -> _Segments:
    L = cut.t.shape[1] - 1
    T = L * float(cut.dt[0])
    cscale = continuity_weight * np.sqrt(L) * np.array([1.0, 1.0, T, T])
    j = {k: jnp.asarray(getattr(cut, k)) for k in ("t", "vext", "dt", "q", "w", "X0", "link")}
    return _Segments(Segment(j["t"], j["vext"], j["dt"]), j["q"], j["w"], j["X0"], j["link"],
                     jnp.asarray(cscale), margin, zoh, delayed, substeps)


# --------------------------------------------------------------------------- the fit


def _start_model(start, trajs, effects, delay) -> Model:
    default = start is None
    if default:
        start = _energy_start(trajs)
    if hasattr(start, "model") and isinstance(start.model, Model):
        start = start.model
    elif hasattr(start, "params") and not isinstance(start, Model):
        start = start.params
    if not isinstance(start, (FurutaParams, Model)):
        start = FurutaParams.from_vector(start)
    base = start if isinstance(start, Model) else Model(start)
    theta = np.array(base.params.to_vector(), dtype=float)
    if theta.shape != (6,):
        raise ValueError(f"`start` must be the parameters of one rig, got shape {theta.shape}.")
    for i in range(4):
        if not theta[i] > 0:
            raise ValueError(
                f"`start` has {PARAM_NAMES[i]} = {theta[i]:.4g}, but it must be positive in the "
                "lab convention; check the data's `Convention` (pendulum_zero, signs)."
            )
    # Damping is kept positive by the log parameterisation; a start at or below zero (the energy
    # fit can return one for a nearly undamped joint, or on real data) is lifted to a small
    # positive value.
    theta[4:] = np.maximum(theta[4:], 1e-3 * theta[0])
    if theta[2] ** 2 >= theta[0] * theta[1]:
        # The mass matrix [[a1 + a2 s^2, a3 c], [a3 c, a2]] is singular at c = +-1 unless
        # a3^2 < a1 a2: the simulation of such a start fails at once.
        if not default:
            raise ValueError(
                f"`start` has coupling^2 = {theta[2]**2:.3g} >= arm_inertia * pendulum_inertia "
                f"= {theta[0] * theta[1]:.3g}: its mass matrix is not positive definite, so no "
                "motion can be simulated from it. Give a physical start.")
        theta[2] = 0.5 * np.sqrt(theta[0] * theta[1])
    if default:
        theta = _simulable(theta, float(np.mean(np.diff(np.asarray(trajs[0].t)))))
    model = Model(FurutaParams.from_vector(theta), base.delay, base.effects)
    return as_model(model, delay=delay, effects=effects)


def _energy_start(trajs) -> FurutaParams:
    """The default start: the energy fit (Savitzky-Golay velocities; a start only needs to be
    near). Where it is unphysical (real data with friction the model lacks, or a pendulum that
    barely moves give negative inertias or coupling), the same regression is solved with the
    inertias, coupling and gravity moment bounded below by 1e-3 of the largest of them, and
    the damping by zero (`scipy.optimize.lsq_linear`)."""
    from scipy.optimize import lsq_linear


    fit = fit_energy(trajs, velocity="savgol", allow_unphysical=True)  # a start, bounded below
    theta = np.asarray(fit.theta, dtype=float)
    if np.all(theta[:4] > 0):
        return fit.params
    A, d = [], []
    for tr in trajs:
        a, dd, w = energy_rows(estimate_velocities(tr, "savgol"), quadrature="cubic")
        keep = np.asarray(w) > 0
        A.append(np.asarray(a)[keep])
        d.append(np.asarray(dd)[keep])
    A, d = np.concatenate(A), np.concatenate(d)
    col = np.linalg.norm(A, axis=0)
    col = np.where(col > 0, col, 1.0)
    big = max(float(np.max(np.abs(theta[:4]))), 1e-12)
    lb = np.array([1e-3 * big] * 4 + [0.0, 0.0])
    sol = lsq_linear(A / col, d, bounds=(lb * col, np.full(6, np.inf)))
    return FurutaParams.from_vector(np.maximum(sol.x / col, lb))


def _simulable(theta: np.ndarray, dt: float, samples: float = 10.0) -> np.ndarray:
    """A default start the fixed-step simulator can follow: the arm's and the pendulum's
    damping time constants (a1 / a5, a2 / a6) and the hanging pendulum's period
    2 pi sqrt(a2 / (g a4)) at least `samples` sample intervals, by raising the inertias, and
    coupling^2 at most 0.9 a1 a2 (a mass matrix clearly positive definite).
    (A bounded energy fit of a log in which the pendulum barely moves can put an inertia at
    its bound: time constants of a fraction of a sample, and the first simulation diverges.)
    A start that already satisfies this is returned unchanged."""

    a = theta.copy()
    T = samples * dt
    a[0] = max(a[0], T * a[4])
    a[1] = max(a[1], T * a[5], G * a[3] * (T / (2 * np.pi)) ** 2)
    if a[2] ** 2 > 0.9 * a[0] * a[1]:  # keep the mass matrix clearly positive definite
        a[2] = np.sqrt(0.9 * a[0] * a[1])
    return a


def _auto_segment(trajs, dt: float) -> float:
    """Segment length [s]: 0.25 s, but no fewer than 16 samples (2 s at 8 Hz, 0.25 s from
    64 Hz up). 0.25 s is short enough for the linked solve to converge on a fast-swinging
    pendulum at 125 Hz; it depends on the sample rate alone, so the data need not be scanned
    for it."""
    del trajs  # the length depends on the sample rate alone (see above)
    return max(0.25, 16 * dt)


def fit_shooting(
    data: Trajectory | Sequence[Trajectory],
    *,
    start: FurutaParams | Model | None = None,
    segment: float | str | None = "auto",
    fixed: Sequence[str] = (),
    delay: float | None = None,
    estimate_delay: bool = False,
    max_delay: float = 0.05,
    continuity_weight: float = 10.0,
    velocity: str = "savgol",
    velocity_options: dict | None = None,
    rtol: float = 1e-8,
    atol: float = 1e-6,
    max_steps: int = 100,
    progress: bool | Callable[[str], None] = False,
    throw: bool = True,
    weak_threshold: float = 1e6,
    hac_lags: int = 20,
    warmup: tuple[float, int] | None = (0.1, 25),
    effects: Sequence[str | Effect] = (),
    active: Sequence[str] | None = None,
    restarts: int = 2,
    substeps: int | None = None,
    allow_unphysical: bool = False,
) -> ShootingFit:
    """Identify the parameters (and delay, and effects) by multiple shooting on the angles.

    Needs `jax.config.update("jax_enable_x64", True)` for the accuracy quoted in the tests.

    **Arguments:**

    - `data`: one `Trajectory`, a batched one, or a list of experiments of one rig (fitted
      jointly: shared parameters, own segment states). Velocities are not needed; `qd`, when
      present, only initialises the segment states.
    - `start`: starting point: `FurutaParams`, a `Model` (its delay and effect values start
      those too), or a fit result; default `fit_energy(data, velocity="savgol")`.
    - `segment`: segment length [s]; "auto" (0.25 s, at least 16 samples); None fits each
      experiment by single shooting.
    - `fixed`: names (from `names`) held at their start values.
    - `delay`, `estimate_delay`, `max_delay`: input delay [s] (default: the start's, else 0),
      whether to estimate it, and the largest delay supported [s].
    - `continuity_weight`: penalty weight of the continuity defects (relative to one segment's
      worth of angle residuals; larger enforces continuity more tightly).
    - `velocity`, `velocity_options`: estimator for the initial segment velocities.
    - `rtol`, `atol`: convergence: an accepted step that lowers the cost by less than `rtol`
      relative and moves no parameter by more than `atol` relative (the delay by `atol`
      samples, an effect parameter by `atol` of its scale).
    - `max_steps`: Levenberg-Marquardt steps per stage.
    - `progress`: True prints one labelled line per step on stderr; or a callable taking the
      line.
    - `throw`: raise `ConvergenceError` when the solver fails (else return the result code).
    - `allow_unphysical`: keep a result no real rig can have (`sysid_jax.check_physical`)
      instead of raising `UnphysicalFitError`; labelled (`fit.physical` False). Implied by
      `throw=False`.
    - `weak_threshold`: relative singular value (of the column-scaled marginal information)
      below which a direction counts as undetermined (infinite standard deviation, a warning).
    - `hac_lags`: bandwidth [samples] of the Newey-West correction in `covariance_hac`.
    - `warmup`: (segment length [s], segments per experiment) of a first fit on short
      unlinked segments that brings a poor start near the optimum (at most ~500 segments in
      all, at least 2 per experiment); None to skip.
    - `effects`: unmodelled effects to extend the model with (`Effect`s or names); their
      parameters are estimated too. "input_delay" means `estimate_delay=True`.
    - `active`: names of the effect parameters (and "input_delay") to estimate; the others
      are held at their start values. Unlike `fixed`, changing `active` reuses the compiled
      solver, which is what a search over candidate effects wants. Default: all.
    - `restarts`: how often a failed linked solve is restarted from refitted states.
    - `substeps`: solver steps per sample interval (default `substeps_for(dt)`).

    **Returns:** a `ShootingFit`.
    """
    trajs = _experiments(data)
    effects = tuple(get_effect(e) for e in effects)
    if any(e.shifts_input for e in effects):
        estimate_delay = True
    if segment is not None and segment != "auto" and not (
            isinstance(segment, int | float) and segment > 0):
        raise ValueError(
            f"`segment` must be a positive length in seconds, 'auto' or None, got {segment!r}.")
    if not max_steps >= 1:
        raise ValueError(f"`max_steps` must be at least 1, got {max_steps}.")
    first = _start_model(start, trajs, effects, delay)
    plan = _plan(
        trajs, first, fixed=fixed, estimate_delay=estimate_delay, active=active,
        segment=segment, max_delay=max_delay, substeps=substeps,
        continuity_weight=continuity_weight, velocity=velocity,
        velocity_options=velocity_options, rtol=rtol, atol=atol, max_steps=max_steps,
        progress=progress)
    model = _warm_up(plan, first, warmup)
    cut, stage = _linked(plan, model, first)
    stage, steps = _restart(plan, cut, stage, first, restarts)
    fit = _result(plan, cut, stage, steps, weak_threshold=weak_threshold, hac_lags=hac_lags)
    if throw and not fit.converged:
        raise ConvergenceError(f"the shooting fit did not converge: {fit.message}")
    return refuse_unphysical(fit, allow_unphysical or not throw)


@dataclass(frozen=True)
class _Plan:
    """What every stage of one shooting fit shares: the data, the unknowns, the simulation
    and the solver settings.

    **Fields:**

    - `trajs`: the experiments (lab convention).
    - `names`: every quantity of the model (`leaf_names`); `free`: those not held;
      `on`: (len(free),) 1 for the estimated ones among `free`, 0 for inactive effects.
    - `dt`: sample interval [s]; `seg_s`: segment length [s] (None: single shooting);
      `seg_len`: the same in samples.
    - `margin`, `zoh`, `delayed`, `substeps`: how the segments are simulated.
    - `continuity_weight`, `velocity`, `velocity_options`: as for `fit_shooting`.
    - `rtol`, `atol`, `max_steps`: the linked solves' convergence tests and step budget.
    - `sink`: where a progress line goes (None: nowhere).
    """

    trajs: list[Trajectory]
    names: tuple[str, ...]
    free: list[str]
    on: np.ndarray
    dt: float
    seg_s: float | None
    seg_len: int
    margin: int
    zoh: bool
    delayed: bool
    substeps: int
    continuity_weight: float
    velocity: str
    velocity_options: dict | None
    rtol: float
    atol: float
    max_steps: int
    sink: Callable[[str], None] | None


@dataclass(frozen=True)
class _Stage:
    """One Levenberg-Marquardt solve: the segments and unknowns it ran on, and its outcome."""

    seg: _Segments
    unk: Unknowns
    out: lm.LMResult

    @property
    def status(self) -> int:
        return int(self.out.status)

    @property
    def steps(self) -> int:
        return int(self.out.steps)

    @property
    def model(self) -> Model:
        return self.unk.to_model(self.out.z)


_STAGE_NAMES = {0: "warm-up", 1: "linked", 2: "restart"}


def _plan(trajs, model: Model, *, fixed, estimate_delay, active, segment, max_delay,
          substeps, continuity_weight, velocity, velocity_options, rtol, atol, max_steps,
          progress) -> _Plan:
    """The names checked against the start `model`, and the settings every stage shares."""
    names = leaf_names(model)
    unknown = [f for f in fixed if f not in names]
    if unknown:
        raise ValueError(f"`fixed` names {unknown} are not among {names}.")
    if abs(float(model.delay)) > max_delay:
        raise ValueError(f"the delay {float(model.delay)} s exceeds `max_delay`={max_delay}.")
    if active is not None:
        stray = [a for a in active if a not in names[6:]]
        if stray:
            raise ValueError(f"`active` names {stray} are not among {names[6:]}.")
    free = [n for n in names if n not in fixed and (n != DELAY or estimate_delay)]
    on = np.array([1.0 if (names.index(n) < 6 or active is None or n in active) else 0.0
                   for n in free])
    dt = float(np.mean(np.diff(np.asarray(trajs[0].t))))
    seg_s = _auto_segment(trajs, dt) if segment == "auto" else segment
    seg_len = max(int(round(seg_s / dt)), 5) if seg_s is not None else 10**12
    delayed = bool(estimate_delay or float(model.delay) != 0.0)
    margin = int(np.ceil(max_delay / dt)) + 2 if delayed else 0
    sink = (lambda line: print(line, file=sys.stderr, flush=True)) if progress is True else (
        progress or None)
    return _Plan(
        trajs=trajs, names=names, free=free, on=on, dt=dt, seg_s=seg_s, seg_len=seg_len,
        margin=margin, zoh=trajs[0].hold == "zoh", delayed=delayed,
        substeps=substeps or substeps_for(dt, delayed), continuity_weight=continuity_weight,
        velocity=velocity, velocity_options=velocity_options, rtol=rtol, atol=atol,
        max_steps=max_steps, sink=sink)


def _stage(plan: _Plan, model: Model, cut: _Cut, stage: int, ftol: float, xtol: float,
           crawl: float = 3e-3, prior: float = 0.0) -> _Stage:
    """One solve of the segments `cut` from `model`, states first fitted to the data."""
    seg = _segments(cut, margin=plan.margin, zoh=plan.zoh, delayed=plan.delayed,
                    substeps=plan.substeps, continuity_weight=plan.continuity_weight)
    unk = make_unknowns(model, plan.free, plan.dt)
    observe = min(int(cut.t.shape[1]) - 1, max(8, int(round(0.05 / plan.dt))))
    x0 = _refine_states(seg, unk, jnp.zeros(unk.size), observe)
    sink = plan.sink
    if sink is not None:
        def emit(st, step, cost, lam, ok):
            sink(f"shooting [{_STAGE_NAMES[st]}] step {step:3d}  cost {cost:.6e}  "
                 f"damping {lam:.1e}{'' if ok else '  (rejected)'}")
        _SINK[0] = emit
    try:
        out = _solve(seg, unk, x0, jnp.asarray(plan.on), jnp.asarray(stage), jnp.asarray(crawl),
                     jnp.asarray(prior), plan.max_steps, ftol, xtol, sink is not None)
        out = jax.block_until_ready(out)
    finally:
        _SINK[0] = None
    return _Stage(seg, unk, out)


def _warm_up(plan: _Plan, model: Model, warmup: tuple[float, int] | None) -> Model:
    """The parameters after a fit on short, unlinked segments spread over the data; `model`
    itself when there is none or it fails."""
    if warmup is None or plan.seg_s is None or not warmup[0] * 1.5 < plan.seg_len * plan.dt:
        return model
    # Over a short horizon the predicted angles are nearly linear in the parameters, so LM
    # reaches the basin of the long-segment problem from a poor start, at a fraction of the
    # cost (few unknowns).
    w_len = max(int(round(warmup[0] / plan.dt)), 5)
    # At most ~500 warm-up segments in all: enough to place the parameters, whatever the
    # number of experiments.
    per = max(2, min(int(warmup[1]), -(-500 // len(plan.trajs))))
    cut = _prepare(plan.trajs, w_len, plan.margin, plan.velocity, plan.velocity_options,
                   n_sparse=per)
    stage = _stage(plan, model, cut, 0, 1e-4, 1e-3)
    if stage.status in (lm.CONVERGED, lm.MAX_STEPS):
        return stage.model
    return model


def _linked(plan: _Plan, model: Model, first: Model) -> tuple[_Cut, _Stage]:
    """The linked segments and their solve from `model` (from `first`, the start, where the
    warm-up's `model` cannot simulate them)."""
    cut = _prepare(plan.trajs, plan.seg_len, plan.margin, plan.velocity, plan.velocity_options)
    stage = _stage(plan, model, cut, 1, plan.rtol, plan.atol)
    if stage.status == lm.NONFINITE and model is not first:
        # The warm-up's parameters cannot simulate the long segments: start from the start.
        stage = _stage(plan, first, cut, 1, plan.rtol, plan.atol)
    return cut, stage


def _restart(plan: _Plan, cut: _Cut, stage: _Stage, first: Model,
             restarts: int) -> tuple[_Stage, int]:
    """Up to `restarts` new solves while the linked one has not converged; the last solve
    and the steps taken by all from the linked one on."""
    steps = stage.steps
    for k in range(restarts):
        if stage.status == lm.CONVERGED:
            break
        if stage.status != lm.NONFINITE:
            # From where the solve stopped, inertias raised where its time constants fell
            # below what the fixed-step simulator resolves (10 samples; a real log whose
            # model lacks an effect can drive the arm inertia towards zero).
            m = stage.model
            theta = _simulable(np.asarray(m.params.to_vector(), dtype=float), plan.dt)
            model = Model(FurutaParams.from_vector(theta), m.delay, m.effects)
        else:
            model = first
        # Each restart holds the directions the data barely determine near its start (a
        # prior, 1000 times stronger each time: such a crawl is an ill-posed valley, as in a
        # log where the pendulum barely moves). The last try may crawl to the end of its budget;
        # earlier ones stop crawling early to restart sooner.
        stage = _stage(plan, model, cut, 2, plan.rtol, plan.atol,
                       crawl=0.0 if k == restarts - 1 else 3e-3,
                       prior=PRIOR * PRIOR_GROWTH**k)
        steps += stage.steps
    return stage, steps


def _result(plan: _Plan, cut: _Cut, stage: _Stage, steps: int, *, weak_threshold: float,
            hac_lags: int) -> ShootingFit:
    """The `ShootingFit` of the last solve: covariances, residual statistics, message."""
    seg, unk, out = stage.seg, stage.unk, stage.out
    status = stage.status
    cost, r, c, A, B, F, Yz, *_ = _final(seg, unk, out.z, out.x)
    r_ang = np.asarray(r)
    defect = np.asarray(c)
    on_free = [k for k, o in enumerate(plan.on) if o]
    cov, cov_hac, weak = marginal_covariance(
        np.asarray(F), np.asarray(Yz), np.asarray(A), np.asarray(B), r_ang,
        active=on_free, dtheta=np.asarray(unk.physical_step(out.z)), free_names=unk.names,
        all_names=plan.names, n_ang=2 * cut.n_ang, n_exp=len(plan.trajs),
        threshold=weak_threshold, hac_lags=hac_lags,
    )
    if weak:
        warnings.warn(
            "the data cannot determine these parameter combinations (their standard deviations "
            f"are reported as infinite): {'; '.join(weak)}.", stacklevel=3,  # fit_shooting's caller
        )
    message = lm.MESSAGES[status]
    if status != lm.CONVERGED:
        message = _why(message, r_ang, cut.w, cut.where, unk, out, steps)
    return ShootingFit(
        model=stage.model,
        covariance=jnp.asarray(cov),
        covariance_hac=jnp.asarray(cov_hac),
        segment_states=jnp.asarray(np.asarray(seg.X0) + np.asarray(out.x) * _XSCALE[None, :]),
        cost=jnp.asarray(cost),
        residual_rms=jnp.asarray(np.sqrt(np.sum(r_ang**2) / max(2 * cut.n_ang, 1))),
        continuity_rms=jnp.asarray(np.sqrt(np.mean(defect**2)) if defect.size else 0.0),
        n_steps=steps,
        result=status,
        message=message,
        estimated=tuple(unk.names[k] for k in on_free),
        weak=tuple(weak),
        segment_samples=int(cut.t.shape[1] - 1),
        names=plan.names,
    )


def _why(reason, r_ang, w, where, unk, out, steps) -> str:
    """Which segments fit worst, which quantity is least settled: one paragraph."""
    per = np.sqrt(np.sum(r_ang**2, axis=(1, 2)) / np.maximum(2 * w.sum(axis=1), 1))
    worst = np.argsort(-per)[:3]
    med = float(np.median(per))
    segs = ", ".join(f"experiment {where[i][0]} at {where[i][1]:.2f} s ({per[i]:.2g} rad)"
                     for i in worst)
    z = np.asarray(out.z)
    moved = ""
    if z.size:
        k = int(np.argmax(np.abs(z)))
        how = (f"x{float(np.exp(z[k])):.3g}" if unk.log[k]
               else f"{float(z[k]):.3g} units of its scale")
        moved = f"; the quantity furthest from its start is {unk.names[k]} ({how})"
    return (f"{reason} after {steps} steps. Worst-fitting segments: {segs} (median "
            f"{med:.2g} rad){moved}. Try a better `start`, shorter `segment`s, more "
            "`max_steps`, or a model with the effect these segments show (`diagnose`).")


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
    return [tr.to_lab() for tr in trajs]


__all__ = ["ShootingFit", "ConvergenceError", "fit_shooting", "SHOOTING_NAMES"]
