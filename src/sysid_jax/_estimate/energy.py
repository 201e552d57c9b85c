"""The energy regressor: one linear equation per sample, d = A theta, solved in closed form.

`fit_energy` (lab convention) fits theta = (a1..a6) in H(tb) - H(ta) + a5 int q1d^2 +
a6 int q2d^2 = int v q1d, with "cumulative" (ta = t0) or "windowed" (ta = tb - window) rows;
written for one trajectory, `jax.vmap`-ed over a batch, jitted at the entry points.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._model.experiments import as_batch
from .._model.model import PARAM_NAMES, FurutaParams, Model, energy_basis
from .._model.trajectory import Trajectory
from .._signals.velocity import AbstractVelocitySetting, as_setting, estimate_velocities
from .lstsq import (
    IdentifiabilityError,
    LstsqSolution,
    check_identifiable,
    solve_lstsq,
    solve_normal,
)
from .quadrature import Rule, block_integrals
from .result import Fit, refuse_unphysical

Rows = Literal["cumulative", "windowed"]


def _prefix_sum(x: Float[Array, "... n"]) -> Float[Array, "... n"]:
    """Inclusive cumulative sum along the last axis, as two small matrix products.

    The length is split into ~sqrt(n) blocks: a product with a triangular matrix of ones sums
    within each block, a second one adds the block totals before it. On a CPU this is faster
    than XLA's `cumsum` (a log-depth scan) for the lengths here, and as accurate
    (float64 sums of at most ~2 sqrt(n) terms each).
    """
    n = x.shape[-1]
    b = max(int(np.ceil(np.sqrt(n))), 1)
    m = -(-n // b)
    pad = [(0, 0)] * (x.ndim - 1) + [(0, m * b - n)]
    xb = jnp.pad(x, pad).reshape(x.shape[:-1] + (m, b))
    inner = xb @ jnp.asarray(np.triu(np.ones((b, b))), x.dtype)
    before = inner[..., -1] @ jnp.asarray(np.triu(np.ones((m, m)), 1), x.dtype)
    return (inner + before[..., None]).reshape(x.shape[:-1] + (m * b,))[..., :n]


def energy_columns(
    traj: Trajectory, quadrature: Rule | None = None, stride: int = 1
) -> tuple[Float[Array, "7 grid"], Bool[Array, " grid"]]:
    """The energy balance from t0 to every `stride`-th sample, column by column (lab convention).

    **Returns:** `C` (7, grid) with rows [the four energy basis functions at the grid sample,
    int q1d^2, int q2d^2 and int v q1d from t0 to it], and the grid samples' validity. Row k of
    the lab's regressor is C[:6, k] - C[:6, 0] with right-hand side C[6, k]; `energy_rows`
    builds rows from these columns. The long axis is last, which keeps every pass over it a
    contiguous loop.
    """
    if traj.qd is None:
        raise ValueError(
            "the energy regressor needs velocities: estimate them first "
            "(sysid_jax.estimate_velocities) or pass `velocity=` to fit_energy."
        )
    if traj.batch_shape:
        raise ValueError("`energy_rows` takes one trajectory; use jax.vmap for a batch.")
    if stride < 1:
        raise ValueError(f"`stride` must be a positive integer, got {stride}.")
    tr = traj.to_lab()
    if quadrature is None:
        quadrature = "interval"
    valid = tr.valid()
    # Integrals from t0 to each grid point: sums over each block of `stride` intervals, then a
    # short cumulative sum. The trigonometric basis is only evaluated where a row needs it.
    m = (tr.n_samples - 1) // stride
    blocks = block_integrals(tr.t, tr.q, tr.qd, tr.v, valid, tr.hold, quadrature, stride)
    cum = jnp.concatenate([jnp.zeros((3, 1), blocks.dtype), _prefix_sum(blocks)], axis=1)
    end = m * stride + 1
    basis = jnp.moveaxis(energy_basis(tr.q[:end:stride], tr.qd[:end:stride]), -1, 0)
    C = jnp.concatenate([basis, cum[1:], cum[:1]], axis=0)
    return C, valid[:end:stride]


def balance_columns(
    traj: Trajectory,
    rows: Rows = "cumulative",
    window: int = 200,
    quadrature: Rule | None = None,
    stride: int = 1,
) -> tuple[Float[Array, "6 rows"], Float[Array, " rows"], Float[Array, " rows"]]:
    """`energy_rows` transposed: the regressor column-major (6, rows), d and weights."""
    M, w = _balance(traj, rows, window, quadrature, stride)
    return M[:6], M[6], w


def _balance(traj, rows, window, quadrature, stride) -> tuple[Array, Array]:
    """The regressor's six columns and d stacked (7, rows), and the row weights."""
    C, vg = energy_columns(traj, quadrature, stride)
    if rows == "cumulative":
        # Balances from one common reference time to every sample. The lab's code takes the energy
        # at t0 from the data, so the error of the first sample's velocity estimate (the
        # filter's least reliable, at the edge) enters every row; here the reference energy is
        # fitted instead (rows centred on their mean, the least-squares intercept), so no single
        # velocity estimate weighs on every row.
        w = vg.astype(C.dtype)
        total = jnp.maximum(jnp.sum(w), 1.0)  # an all-padding experiment has no rows
        C = C - jnp.sum(C * w[None, :], axis=1, keepdims=True) / total
    elif rows == "windowed":
        if not 0 < window < traj.n_samples or window % stride:
            raise ValueError(
                f"`window` must be a multiple of `stride` ({stride}) between 1 and the number "
                f"of samples - 1 ({traj.n_samples - 1}), got {window}."
            )
        k = window // stride
        C = C[:, k:] - C[:, :-k]
        w = vg[k:].astype(C.dtype)
    else:
        raise ValueError(f"`rows` must be 'cumulative' or 'windowed', got {rows!r}.")
    return C, w


def energy_rows(
    traj: Trajectory,
    rows: Rows = "cumulative",
    window: int = 200,
    quadrature: Rule | None = None,
    stride: int = 1,
) -> tuple[Float[Array, "rows 6"], Float[Array, " rows"], Float[Array, " rows"]]:
    """Regressor rows (A, d, weights) of one trajectory with velocities, in the lab convention.

    **Arguments:**

    - `traj`: a single (unbatched) trajectory with `qd`; any convention.
    - `rows`: "cumulative" (from t0, the lab's) or "windowed" (`window` samples long).
    - `quadrature`: "trapezoid" (the lab's), "cubic" or "interval" (see
      `sysid_jax._estimate.quadrature`); default "interval" (exact velocities) -- `fit_energy`
      picks "cubic" for estimated ones.
    - `stride`: one row every `stride` samples (the integrals still use every sample), which
      cuts the work after the integrals by `stride`. With exact or smooth velocities rows up
      to ~10 ms apart lose nothing; with velocities estimated from quantised angles every row
      helps (figures in `auto_stride`, which `fit_energy` uses by default).
      The last (time-1) % stride samples end no row. With windowed rows, `window` must be a
      multiple.

    **Returns:** `A` (rows, 6), `d` (rows,), and `weights` (rows,): 1 for real rows, 0 for rows
    touching padding. With cumulative rows there is one row per grid sample ((time-1)//stride
    + 1; centred, see `balance_columns`), with windowed (time-1-window)//stride + 1.
    """
    X, d, w = balance_columns(traj, rows, window, quadrature, stride)
    return X.T, d, w


class EnergyFit(Fit):
    """Result of the energy fit (the `Fit` protocol). Final.

    **Fields:**

    - `params`: identified `FurutaParams` (lab convention); batched for independent fits.
    - `solution`: the least-squares solution: `theta`, `covariance` (plain OLS formula, which
      ignores the correlation of cumulative rows, so it is optimistic: `energy_bootstrap`
      measures it), `residual_rms`, `condition_number` (of the column-scaled regressor),
      singular values and directions.
    - `rows`, `quadrature`: how the regressor was built. `joint`: one fit over all experiments.
    - `velocity`: where the velocities came from: "given", or the estimator and its options
      (with the automatic choice's reason when it chose).
    - `stride`: a row every `stride` samples (what `stride="auto"` resolved to).
    - `velocity_reason`: why `choose_velocity` chose the estimator ("" where it did not).

    **Properties** (the `Fit` protocol): `model` (the parameters alone), `names`
    (`PARAM_NAMES`), `covariance`
    (`Float[np.ndarray, "*batch 6 6"]`, the OLS one) and `std`, `converged` (always True),
    `to_json()`.
    """

    params: FurutaParams
    solution: LstsqSolution
    rows: str = eqx.field(static=True)
    quadrature: str = eqx.field(static=True)
    joint: bool = eqx.field(static=True)
    velocity: str = eqx.field(static=True, default="given")
    velocity_choice: tuple = eqx.field(static=True, default=())
    stride: int = eqx.field(static=True, default=1)
    velocity_reason: str = eqx.field(static=True, default="")
    method: ClassVar[str] = "energy"

    @property
    def names(self) -> tuple[str, ...]:
        return PARAM_NAMES

    @property
    def model(self) -> Model:
        return Model(self.params)  # the energy balance has no delay and no effects

    @property
    def covariance(self) -> Float[np.ndarray, "*batch 6 6"]:
        return np.asarray(self.solution.covariance, dtype=float)

    @property
    def converged(self) -> bool:
        return True  # closed form; `fit_energy` raises when the data cannot determine theta

    @property
    def velocity_kwargs(self) -> dict:
        """`velocity=`, `velocity_options=` that repeat this fit's estimator ({} if given)."""
        if not self.velocity_choice:
            return {}
        method, options = self.velocity_choice
        return {"velocity": method, "velocity_options": dict(options)}

    @property
    def theta(self) -> Float[Array, "*batch 6"]:
        return self.solution.theta

    def details(self) -> dict:
        """Condition number, residual RMS and rows (lists for independent fits), how the
        regressor was built, where the velocities came from; `std` is the OLS formula's."""
        sol = self.solution
        return {
            "condition_number": np.asarray(sol.condition_number).tolist(),
            "residual_rms": np.asarray(sol.residual_rms).tolist(),
            "n_rows": np.asarray(sol.n_rows).astype(int).tolist(),
            "std": "ols",
            "rows": self.rows,
            "quadrature": self.quadrature,
            "joint": self.joint,
            "stride": self.stride,
            "velocity": self.velocity_record,
        }

    @property
    def std_label(self) -> str:
        return "std (OLS)"

    @property
    def velocity_record(self) -> str | dict:
        """Where the velocities came from, JSON-ready: "given", or `{"method", "options",
        "reason"}` (the reason where `choose_velocity` chose)."""
        if not self.velocity_choice:
            return "given"
        method, options = self.velocity_choice
        return {"method": method, "options": dict(options),
                "reason": self.velocity_reason or None}


@eqx.filter_jit
def _fit_batch(batch: Trajectory, rows, window, quadrature, joint, stride=1):
    """Fast path: the Gram matrices of the column-major regressors (`solve_normal`)."""
    if rows == "cumulative":
        # The raw columns; centring (the fitted reference energy) happens on the Gram matrix.
        C, w = jax.vmap(lambda tr: energy_columns(tr, quadrature, stride))(batch)
        sol, ok = solve_normal(C, w.astype(C.dtype), joint=joint, center=True)
    else:
        M, w = jax.vmap(lambda tr: _balance(tr, rows, window, quadrature, stride))(batch)
        sol, ok = solve_normal(M, w, joint=joint)
    # The parameter module in the same call: six eager slices afterwards would cost more
    # than the fit of a small batch.
    return sol, ok, FurutaParams.from_vector(sol.theta)


@eqx.filter_jit
def _fit_batch_qr(batch: Trajectory, rows, window, quadrature, joint, stride=1):
    """QR path (`solve_lstsq`), for the problems the fast path declines."""
    A, d, w = jax.vmap(lambda tr: energy_rows(tr, rows, window, quadrature, stride))(batch)
    if joint:
        return solve_lstsq(A.reshape(-1, 6), d.reshape(-1), w.reshape(-1))
    return jax.vmap(solve_lstsq)(A, d, w)


def _solve_batch(batch: Trajectory, rows, window, quadrature, joint, stride
                 ) -> tuple[LstsqSolution, FurutaParams | None]:
    """The solution, and its parameters when they were computed with it (fast path)."""
    sol, ok, params = _fit_batch(batch, rows, window, quadrature, joint, stride)
    ok = np.asarray(ok)
    if ok.all():
        return sol, params
    if joint:
        return _fit_batch_qr(batch, rows, window, quadrature, joint, stride), None
    redo = np.flatnonzero(~ok)
    sub = jax.tree_util.tree_map(lambda x: x[redo], batch)
    fixed = _fit_batch_qr(sub, rows, window, quadrature, joint, stride)
    return jax.tree_util.tree_map(lambda a, b: a.at[redo].set(b), sol, fixed), None


#: Time between the energy fit's rows with `stride="auto"` [s].
ROW_SPACING = 0.01

#: `stride="auto"` keeps at least this many rows.
MIN_AUTO_ROWS = 200


def _on_host(x) -> np.ndarray:
    """`x` as NumPy: a view for a CPU array (eager JAX slicing would cost more than the fit
    of a small batch), only the first experiment of an accelerator's."""
    if isinstance(x, jax.Array) and any(d.platform != "cpu" for d in x.devices()):
        x = x.reshape(-1, x.shape[-1])[:1]
    return np.asarray(x)


def auto_stride(batch: Trajectory, rows: Rows = "cumulative", window: int = 200,
                estimated: bool = False) -> int:
    """`fit_energy`'s default stride: a row every `ROW_SPACING` (10 ms) of the first
    experiment's time with given velocities, a row at every sample with estimated ones.

    Given velocities (exact, as from a simulation, or smooth): rows 10 ms apart carry what
    the data hold, since consecutive rows differ only by the integrals over the samples
    between them (which every row still includes) and by a smoothly varying energy basis. At
    1 kHz that is stride 10, a tenth of the solve's work, and the noiseless error stays at the
    quadrature's. At 100 Hz or slower it is 1.

    Estimated velocities: stride 1. Their error decorrelates within a few samples, so every
    row averages more of it away, and the estimator choice interacts with the row spacing
    (with sparser rows the automatic choice can settle on a noisier estimator). The estimate
    and its choice dominate that fit's time anyway.

    Never fewer than `MIN_AUTO_ROWS` rows in the shortest experiment, and for windowed rows a
    divisor of `window`.
    """
    if estimated:
        return 1
    head = 2 * MIN_AUTO_ROWS + 1
    t = _on_host(batch.t).reshape(-1, batch.n_samples)[0, :head]
    shortest = batch.n_samples
    if batch.mask is not None:
        t = t[_on_host(batch.mask).reshape(-1, batch.n_samples)[0, :head]]
        lengths = np.asarray(jnp.sum(batch.mask, -1)).ravel()
        shortest = int(lengths[lengths > 0].min(initial=batch.n_samples))
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    stride = max(1, int(round(ROW_SPACING / dt)) if dt > 0 else 1)
    stride = max(1, min(stride, (shortest - 1) // MIN_AUTO_ROWS))
    if rows == "windowed":
        stride = max(d for d in range(1, stride + 1) if window % d == 0)
    return stride


def default_quadrature(estimated: bool) -> Rule:
    """`fit_energy`'s rule: "interval" for given velocities, "cubic" for estimated ones.

    The interval rule reads the angle change over each sample interval; with quantised angles
    that change is noise-dominated and biases the damping columns, so smoothed (estimated)
    velocities are integrated with the four-point rule instead.
    """
    return "cubic" if estimated else "interval"


# One compiled call instead of six eager slices (see `_fit_batch`).
_params = eqx.filter_jit(FurutaParams.from_vector)


def fit_energy(
    data: Trajectory | Sequence[Trajectory],
    *,
    joint: bool = True,
    rows: Rows = "cumulative",
    window: int = 200,
    quadrature: Rule | None = None,
    stride: int | Literal["auto"] = "auto",
    velocity: str | AbstractVelocitySetting | None = "savgol",
    velocity_options: dict | None = None,
    warn_condition: float = 1e6,
    max_condition: float = 1e12,
    allow_unphysical: bool = False,
) -> EnergyFit:
    """Identify the six parameters with the energy method.

    **Arguments:**

    - `data`: one `Trajectory`, a batched one, or a list of experiments of one rig (possibly
      of different lengths: they are padded and masked).
    - `joint`: True fits one parameter set to all experiments; False fits each independently
      (a batch of results, computed with `jax.vmap`).
    - `rows`, `window`, `quadrature`, `stride`: see `energy_rows`; `stride="auto"` (the
      default, `auto_stride`) puts a row every 10 ms when the data has velocities and a row
      at every sample when they are estimated.
    - `velocity`, `velocity_options`: estimator (and its options) used when the data has no
      velocities (`sysid_jax.estimate_velocities`): a method name, default Savitzky-Golay over
      20 ms, a `VelocitySetting`, or the `VelocityChoice` that `sysid_jax.choose_velocity(data)`
      returns (chosen by held-out prediction, which costs several fits); None to require
      velocities. What was used is in `EnergyFit.velocity`.
    - `warn_condition`, `max_condition`: condition numbers (of the column-scaled regressor) above
      which the fit warns (`IllConditionedWarning`) or raises (`IdentifiabilityError`), naming
      the parameter combinations the data cannot determine.
    - `allow_unphysical`: keep a result that no real rig can have (negative inertia, damping,
      coupling or gravity moment, see `sysid_jax.check_physical`) instead of raising
      `UnphysicalFitError`; it is labelled (`fit.physical` is False).

    **Returns:** an `EnergyFit`, parameters in the lab convention whatever the data's.

    **Raises:** `IdentifiabilityError` when the data cannot determine the parameters (a
    constant input among others); `UnphysicalFitError` as above.
    """
    # Checked before the velocity estimate and its automatic choice (seconds of work).
    if not (isinstance(stride, str) and stride == "auto") and (
            isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1):
        raise ValueError(f"`stride` must be a positive integer or 'auto', got {stride!r}.")
    batch = as_batch(data)
    check_input_power(batch, joint)
    estimated = batch.qd is None
    if estimated:
        if velocity is None:
            raise ValueError("the data has no velocities and `velocity=None` was given.")
        setting = as_setting(velocity, velocity_options)
        source = setting.describe()
        batch = estimate_velocities(batch, setting)
        choice_key = (setting.method, tuple(sorted(dict(setting.options).items())))
        reason = setting.reason
    else:
        source, choice_key, reason = "given", (), ""
    quad = quadrature or default_quadrature(estimated)
    if stride == "auto":
        stride = auto_stride(batch, rows, window, estimated)
    sol, params = _solve_batch(batch, rows, window, quad, joint, stride)
    if not joint:
        real = np.asarray(sol.n_rows) > 0  # drop all-padding experiments (see shard_batch)
        if not real.all():
            sol, params = jax.tree_util.tree_map(lambda x: x[real], sol), None
    check_identifiable(
        sol,
        warn_condition=warn_condition,
        max_condition=max_condition,
        hint="Excite the rig more: a larger input, and a pendulum that swings.",
    )
    params = _params(sol.theta) if params is None else params
    fit = EnergyFit(params, sol, rows, quad, joint, source, choice_key, stride, reason)
    return refuse_unphysical(fit, allow_unphysical)


def check_input_power(batch: Trajectory, joint: bool) -> None:
    """Refuse data without input power: every parameter is divided by the motor gain, so with
    the input at zero throughout only their ratios are identifiable (and the fit returns
    zeros). A constant non-zero input (a step logged from its first command on) does put
    power in, u * dq1, and is left to the conditioning check."""
    v = np.asarray(batch.v, dtype=float).reshape(-1, batch.n_samples)
    m = np.ones(v.shape, bool) if batch.mask is None else \
        np.asarray(batch.mask).reshape(v.shape)
    idle = [i for i, (row, k) in enumerate(zip(v, m, strict=True))
            if k.any() and not np.any(row[k])]
    if idle and (not joint or len(idle) == len(v)):
        which = "the input" if len(v) == 1 else f"the input of experiment {idle[0]}"
        raise IdentifiabilityError(
            f"{which} is zero throughout: without input power the six parameters, all "
            "divided by the motor gain, are not identifiable (free swinging fixes only "
            "their ratios). Fit a recording in which the motor is driven.")


def shard_batch(batch: Trajectory, devices=None) -> tuple[Trajectory, int]:
    """Place a batch across devices along its leading axis with `jax.sharding`.

    The batch is padded (with fully masked copies of its last experiment) to a multiple of
    the device count. Returns the sharded batch and the number of real experiments; the fit
    functions take the sharded batch unchanged and XLA partitions the work.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices() if devices is None else list(devices)
    if len(batch.batch_shape) != 1:
        raise ValueError("`shard_batch` needs a Trajectory with exactly one batch axis.")
    n = batch.batch_shape[0]
    n_dev = len(devices)
    pad = (-n) % n_dev
    mask = batch.valid()
    if pad:
        rep = lambda x: None if x is None else jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)])  # noqa: E731
        mask = jnp.concatenate([mask, jnp.zeros((pad, batch.n_samples), bool)])
        batch = Trajectory(rep(batch.t), rep(batch.q), rep(batch.v), rep(batch.qd), mask,
                           batch.hold, batch.convention)
    else:
        batch = Trajectory(batch.t, batch.q, batch.v, batch.qd, mask, batch.hold, batch.convention)
    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.device_put(batch, sharding), n


__all__ = ["EnergyFit", "auto_stride", "energy_rows", "fit_energy", "shard_batch", "PARAM_NAMES"]
