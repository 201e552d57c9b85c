"""The Fisher information of an experiment: what its input lets the encoders tell about the
model's quantities, by autodiff through the segment simulator.

`information` is J^T J / sigma^2 of the angles' Jacobian (`angle_jacobian`, in the fit's units
z), the initial state profiled out; `quantised_covariance` is the fit's covariance under the
encoders' rounding with a random grid offset. Everything is differentiable in the input.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._estimate.covariance import pinv_scaled
from .._estimate.unknowns import Unknowns, make_unknowns
from .._model.model import PARAM_NAMES, Model
from .._signals.quantise import COUNTS_PER_REV
from .._simulate.segments import Segment, simulate_segment, substeps_for

#: Relative singular value below which a direction of the information counts as singular.
_SINGULAR = 1e7


def quantisation_sigma(counts: int = COUNTS_PER_REV) -> float:
    """Standard deviation [rad] of the rounding of a moving angle to `counts` per turn."""
    if not counts > 0:
        raise ValueError(f"`counts` must be a positive number of encoder counts per turn, "
                         f"got {counts!r}.")
    return 2 * np.pi / counts / np.sqrt(12.0)


def margin_for(delay: float, dt: float) -> int:
    """Input samples kept before the record for a delay of up to `delay` [s]."""
    return int(np.ceil(max(float(delay), 0.0) / dt)) + 2


def record_segment(t, v, margin: int) -> Segment:
    """One whole record as a `Segment` from rest: the `margin` samples before it hold
    `v[0]`."""
    vext = jnp.concatenate([jnp.full((margin,), v[0]), v])
    return Segment(t=t, vext=vext, dt=(t[-1] - t[0]) / (t.shape[0] - 1))


def value_of(model: Model, name: str) -> float:
    """The value of a named quantity of `model`: a parameter, "input_delay", or an effect's
    parameter (0 for an effect the model lacks)."""
    if name in PARAM_NAMES:
        return float(model.params.as_dict()[name])
    if name == "input_delay":
        return float(model.delay)
    return next((float(getattr(e, name)) for e in model.effects if name in e.param_names),
                0.0)


def angle_jacobian(unk: Unknowns, t: Float[Array, " n1"], v: Float[Array, " n1"],
                   x0: Float[Array, " 4"], *, margin: int, substeps: int, delayed: bool,
                   solver=None) -> tuple[Float[Array, "n1 4"], Float[Array, "n1 2 k"]]:
    """States of the record from `x0`, and the angles' Jacobian in (z, x0): k = P + 4.

    `v` is the held input at the times `t`; the `margin` samples before the record hold
    `v[0]` (the rig at rest before it starts)."""
    seg = record_segment(t, v, margin)

    def run(z, x):
        return simulate_segment(unk.to_model(z), x, seg, margin=margin, zoh=True,
                                delayed=delayed, substeps=substeps, solver=solver)

    def angles(zx):
        return run(zx[:unk.size], zx[unk.size:])[:, :2]

    zx = jnp.concatenate([jnp.zeros(unk.size), x0])
    states = run(zx[:unk.size], x0)
    J = jax.jacfwd(angles)(zx)
    return states, J


#: `angle_jacobian`, compiled once per record shape and setting.
angle_jacobian_jit = jax.jit(angle_jacobian, static_argnames=("margin", "substeps", "delayed"))


def information(J: Float[Array, "n1 2 k"], sigma: float, size: int) -> Float[Array, "P P"]:
    """The information of the first `size` columns of `J` with the others (the initial
    state) profiled out, for noise `sigma` [rad] per angle sample."""
    Jf = J.reshape(-1, J.shape[-1]) / sigma
    F = Jf.T @ Jf
    Fzz, Fzx, Fxx = F[:size, :size], F[:size, size:], F[size:, size:]
    Fp = Fzz - Fzx @ jnp.linalg.solve(Fxx, Fzx.T)
    return 0.5 * (Fp + Fp.T)


def offset_covariance(G, q, step: float, harmonics: int = 200) -> np.ndarray:
    """(p, p) covariance of G e, for a linear map `G` (p, samples, 2) of the rounding errors
    e of the noise-free angles `q` (samples, 2) [rad] to a grid of `step` [rad] with a
    uniformly random offset per joint (docs/design/design-of-experiments.md)."""
    G, q = np.asarray(G, dtype=float), np.asarray(q, dtype=float)
    m = np.arange(1, harmonics + 1)
    w = 1.0 / (2 * np.pi**2 * m**2)
    cov = np.zeros((G.shape[0], G.shape[0]))
    for j in range(2):
        phase = 2 * np.pi * np.outer(q[:, j] / step, m)
        Gj = G[:, :, j]
        a, b = Gj @ np.cos(phase), Gj @ np.sin(phase)  # (p, harmonics)
        cov += (a * w) @ a.T + (b * w) @ b.T
        cov += (1.0 / 12.0 - w.sum()) * Gj @ Gj.T  # the series' tail, as white noise
    return step**2 * cov


def quantised_covariance(J, q, step: float, size: int, harmonics: int = 200) -> np.ndarray:
    """(size, size) covariance [z units] of the least-squares estimate of the first `size`
    columns of `J` (samples, 2, k) (the others, the initial state, estimated too) under the
    rounding of `offset_covariance`. Directions `J` does not determine get inf on the
    diagonal."""
    J = np.asarray(J, dtype=float)
    Jf = J.reshape(-1, J.shape[-1])
    Ainv, _, V, ok = pinv_scaled(Jf.T @ Jf, _SINGULAR)
    G = np.einsum("kl,nil->kni", Ainv[:size], J)  # the estimate's map of the errors
    cov = offset_covariance(G, q, step, harmonics)
    bad = _undetermined(V, ok)[:size]
    cov[bad, bad] = np.inf
    return cov


def _undetermined(V, ok) -> np.ndarray:
    """Per quantity: whether a singular direction (rows of `V` not `ok`) involves it."""
    return np.any(np.abs(V[~ok]) >= 0.1, axis=0) if (~ok).any() else np.zeros(len(ok), bool)


def steps_of(unk: Unknowns) -> np.ndarray:
    """Physical units per unit of z of each unknown (at z = 0)."""
    return np.abs(np.asarray(unk.physical_step(jnp.zeros(unk.size))))


def std_from_covariance(cov, steps) -> np.ndarray:
    """Standard deviations [physical units] from a covariance in z units and `steps_of`."""
    return np.sqrt(np.clip(np.diag(cov), 0.0, None)) * np.asarray(steps)


def std_from(F, steps) -> np.ndarray:
    """Standard deviation [physical units] of each quantity, from the information `F` (z
    units) and `steps_of`; inf where F is singular."""
    cov, _, V, ok = pinv_scaled(np.asarray(F, dtype=float), _SINGULAR)
    std = std_from_covariance(cov, steps)
    std[_undetermined(V, ok)] = np.inf
    return std


def setting(model: Model, rate: float, free: Sequence[str], delayed: bool | None = None
            ) -> tuple[Unknowns, int, int, bool]:
    """(unknowns, margin, substeps, delayed) of a record at `rate` [Hz] for `free`."""
    dt = 1.0 / rate
    estimate_delay = "input_delay" in free
    delayed = (estimate_delay or float(model.delay) > 0) if delayed is None else delayed
    unk = make_unknowns(model, list(free), dt)
    margin = margin_for(float(model.delay) + (0.05 if estimate_delay else 0.0), dt)
    return unk, margin, substeps_for(dt, delayed), delayed


def default_free(model: Model, effects: Sequence[str] = (), estimate_delay: bool = False
                 ) -> list[str]:
    """The six parameters, then "input_delay" with `estimate_delay`, then the named effects'
    parameters."""
    names = list(PARAM_NAMES) + (["input_delay"] if estimate_delay else [])
    for e in model.effects:
        if e.name in effects:
            names += list(e.param_names)
    return names


__all__ = ["COUNTS_PER_REV", "quantisation_sigma", "angle_jacobian", "information", "std_from",
           "quantised_covariance", "offset_covariance", "std_from_covariance", "steps_of",
           "setting", "default_free", "margin_for", "record_segment", "value_of",
           "angle_jacobian_jit"]
