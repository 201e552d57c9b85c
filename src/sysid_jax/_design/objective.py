"""The excitation design's objective: for an input of harmonics squashed into the voltage
limit, (the criterion, the limits' penalty) as a JAX function of the harmonics' coefficients
on the solve's grids (docs/design/design-of-experiments.md says which criterion)."""

from __future__ import annotations

import math
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model.model import PARAM_NAMES, FurutaParams, Model
from .._simulate.segments import simulate_segment
from .energy_information import energy_estimate
from .information import angle_jacobian, information, quantisation_sigma, record_segment, setting
from .settings import InputDesign, Limits, Spread

#: Rest, hanging (lab convention).
REST = (0.0, math.pi, 0.0, 0.0)
#: The power of the relative variances in the "worst" criterion's mean.
WORST_POWER = 4.0
_SIX = len(PARAM_NAMES)
#: The design simulation's solver: Tsit5 with loops that reverse mode can differentiate.
_SOLVER = diffrax.Tsit5(scan_kind="bounded")

Objective = Callable[[Float[Array, " w"]], tuple[Float[Array, ""], Float[Array, ""]]]


class Problem(eqx.Module):
    """One design problem, checked: the `model` (with the effects asked for), the quantities
    `free` the criterion is of, the record's `seconds` and `rate` [Hz], the `limits`, the
    harmonics' `freqs` [Hz] and the `method`. Final."""

    model: Model
    free: tuple[str, ...] = eqx.field(static=True)
    seconds: float = eqx.field(static=True)
    rate: float = eqx.field(static=True)
    limits: Limits
    freqs: np.ndarray
    method: InputDesign

    @property
    def spread(self) -> Spread:
        return self.method.spread or Spread.nominal()

    def members(self) -> list[Model]:
        """The models the design serves: the spread's factors on the nominal model's six
        parameters (the first is the nominal model)."""
        theta = np.asarray(self.model.params.to_vector())
        return [eqx.tree_at(lambda m: m.params, self.model,
                            FurutaParams.from_vector(theta * np.asarray(row)))
                for row in self.spread.scales]

    def grid(self, rate: float) -> np.ndarray:
        """The sample times [s] of the record at `rate` [Hz]."""
        return np.arange(int(round(self.seconds * rate)) + 1) / rate

    def voltage(self, w) -> np.ndarray:
        """The input [V] of the coefficients `w` at the record's rate."""
        basis_w = basis(self.grid(self.rate), self.freqs) @ np.asarray(w)
        return np.asarray(self.limits.voltage * np.tanh(basis_w))


def basis(t: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    """(samples, 2K): the cosines, then the sines, of the harmonics `freqs` at the times `t`."""
    arg = 2 * np.pi * t[:, None] * freqs[None, :]
    return np.concatenate([np.cos(arg), np.sin(arg)], axis=1)


def penalty(q, v, rate, limits: Limits):
    """Mean squared relative excess of each soft limit over the record."""
    relu2 = lambda x: jnp.mean(jnp.maximum(x, 0.0) ** 2)  # noqa: E731
    out = relu2(jnp.abs(q[:, 0] - q[0, 0]) / (limits.margin * limits.arm_range) - 1.0)
    if not limits.full_turns:
        out = out + relu2(jnp.abs(q[:, 1] - math.pi) / (limits.turn_margin * math.pi) - 1.0)
    if limits.slew is not None:
        out = out + relu2(jnp.abs(jnp.diff(v)) * rate / (limits.margin * limits.slew) - 1.0)
    return out


def log_precision(var, kind: str):
    """Minus half the log of a power mean of relative variances `var`: the mean ("A") or
    the mean of their `WORST_POWER`-th powers ("worst"), in units of log(1 / std)."""
    if kind == "A":
        return -0.5 * jnp.log(jnp.mean(var))
    p = WORST_POWER
    return -0.5 * jnp.log(jnp.mean((var / jnp.max(var)) ** p)) / p - 0.5 * jnp.log(jnp.max(var))


def _stacked(trees):
    """One pytree whose array leaves stack those of `trees` (same structure) on a new
    leading axis, for `jax.vmap` over the spread's members."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(a) for a in x]), *trees)


def over_spread(member: Callable, trees: list) -> Callable:
    """v -> (the mean over the members `trees` of `member(v, one)`'s criterion, the sum of
    their penalties): the robust criterion, and every member's limits; one `jax.vmap` over
    the members (a lone member is called as it is)."""
    if len(trees) == 1:
        return lambda v: member(v, trees[0])
    stacked = _stacked(trees)

    def value(v):
        crit, pen = jax.vmap(member, in_axes=(None, 0))(v, stacked)
        return jnp.mean(crit), jnp.sum(pen)

    return value


def energy_term(problem: Problem, rate: float) -> Objective:
    """(The energy fit's criterion, the limits' penalty) as functions of the coefficients on
    a grid at `rate`: the criterion from the fit's covariance relative to the parameters
    under white rounding noise (whose scale only shifts it), averaged over the spread."""
    limits, kind = problem.limits, problem.method.criterion
    t = problem.grid(rate)
    Phi = jnp.asarray(basis(t, problem.freqs))
    tj = jnp.asarray(t)
    _, margin, substeps, delayed = setting(problem.model, rate, [])
    x0 = jnp.asarray(REST)
    velocity = problem.method.energy_velocity

    def estimate(v):
        return energy_estimate(t, v, velocity=velocity)

    def member(v, model):
        theta0 = model.params.to_vector()
        q = simulate_segment(model, x0, record_segment(tj, v, margin), margin=margin,
                             delayed=delayed, substeps=substeps, solver=_SOLVER)[:, :2]
        G = jax.jacrev(lambda qm: estimate(v)(qm) / theta0)(q).reshape(_SIX, -1)
        pen = penalty(q, v, rate, limits)
        if kind == "D":
            return -jnp.linalg.slogdet(G @ G.T)[1] / (2.0 * _SIX), pen
        return log_precision(jnp.sum(G**2, axis=1), kind), pen

    robust = over_spread(member, problem.members())

    def value(w):
        return robust(limits.voltage * jnp.tanh(Phi @ w))

    return value


def shooting_term(problem: Problem, rate: float) -> Objective:
    """(The trajectory fit's criterion, the limits' penalty) as functions of the coefficients
    on a grid at `rate`: the criterion from the information of the quantities `free` with the
    initial state profiled out, in log(1 / relative std), averaged over the spread."""
    limits, kind = problem.limits, problem.method.criterion
    t = problem.grid(rate)
    Phi = jnp.asarray(basis(t, problem.freqs))
    tj = jnp.asarray(t)
    unks = [setting(m, rate, problem.free) for m in problem.members()]
    size, margin, substeps, delayed = unks[0][0].size, *unks[0][1:]
    sigma = quantisation_sigma(problem.method.counts_per_rev)
    x0 = jnp.asarray(REST)

    def member(v, unk):
        states, J = angle_jacobian(unk, tj, v, x0, margin=margin, substeps=substeps,
                                   delayed=delayed, solver=_SOLVER)
        F = information(J, sigma, size)
        if kind == "D":
            crit = jnp.linalg.slogdet(F)[1] / size
        else:
            crit = 2.0 * log_precision(jnp.diag(jnp.linalg.inv(F)), kind)
        return 0.5 * crit, penalty(states[:, :2], v, rate, limits)

    robust = over_spread(member, [u[0] for u in unks])

    def value(w):
        return robust(limits.voltage * jnp.tanh(Phi @ w))

    return value


def objective(problem: Problem) -> Objective:
    """w -> (the criterion: the sum over the fits asked for of their log(1 / std), the
    limits' penalty). With the energy fit, its grid is the finer: its simulation gives the
    penalty."""
    method = problem.method
    terms = []
    if "shooting" in method.fits:
        terms.append(shooting_term(problem, min(problem.rate, method.design_rate)))
    if "energy" in method.fits:
        terms.append(energy_term(problem, min(problem.rate, method.energy_rate)))

    def value(w):
        total, pen = 0.0, None
        for term in terms:
            crit, pen = term(w)
            total = total + crit
        return total, pen

    return value


__all__ = ["REST", "WORST_POWER", "Problem", "basis", "penalty", "log_precision",
           "over_spread", "energy_term", "shooting_term", "objective"]
