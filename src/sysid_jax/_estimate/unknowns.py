"""The shared unknowns of a fit: the free leaves of a `Model`, as one scaled vector.

Which leaves are free is an `eqx.partition` mask over the `Model` pytree, built from names
(`PARAM_NAMES`, "input_delay", and the effects' parameter names); nothing indexes a flat
vector by position. The vector z is dimensionless and zero at the start:

- the six base parameters are positive, so they are `start * exp(z)` (log parameterisation,
  z clipped to +-23);
- the delay is `start + dt * z` (one unit of z is one sample);
- an effect parameter is `start + scale * z`, its `param_scales` entry.

`active` (a dynamic 0/1 weight per free leaf) switches leaves off without recompiling: an
inactive leaf stays at its start and its Jacobian column vanishes.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model.model import PARAM_NAMES, Model

DELAY = "input_delay"
# A base parameter stays within exp(+-23) (1e10) of its start: a fit that drives one towards
# zero (the data want it negative) stops at a tiny positive value instead of underflowing;
# the result is then plainly unphysical, which the caller can see.
_ZMAX = 23.0


def leaf_names(model: Model) -> tuple[str, ...]:
    """Names of every leaf of `model`, in pytree order: the six parameters, the delay, then
    each effect's parameters."""
    names = (*PARAM_NAMES, DELAY, *(n for e in model.effects for n in e.param_names))
    if len(names) != len(jax.tree_util.tree_leaves(model)):
        raise TypeError("a Model's leaves must be its six parameters, its delay and its "
                        "effects' parameter fields (an effect has a non-scalar field?).")
    return names


def mask_of(model: Model, free: Sequence[str]) -> Model:
    """The partition mask (a `Model`-shaped tree of bools) with the named leaves True."""
    names = leaf_names(model)
    unknown = sorted(set(free) - set(names))
    if unknown:
        raise ValueError(f"unknown names {unknown}; the model's quantities are {list(names)}.")
    leaves, treedef = jax.tree_util.tree_flatten(model)
    flags = [n in free for n in names]
    return jax.tree_util.tree_unflatten(treedef, flags)


class Unknowns(eqx.Module):
    """z (free,) <-> `Model`. Final.

    **Fields:** `start` (the model at z = 0), `flags` (free or not, per leaf), `names` (of the
    free leaves, in z's order), `scale` (per free leaf: the start value for log leaves, else
    the step of one unit of z), `log` (static flags).
    """

    start: Model
    scale: Float[Array, " free"]
    flags: tuple[bool, ...] = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    log: tuple[bool, ...] = eqx.field(static=True)

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def mask(self) -> Model:
        """The partition mask: a `Model`-shaped tree of bools, True where free."""
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(self.start),
                                            list(self.flags))

    def to_model(self, z: Float[Array, " free"]) -> Model:
        dyn, static = eqx.partition(self.start, self.mask)
        leaves, treedef = jax.tree_util.tree_flatten(dyn)
        log = jnp.asarray(self.log, dtype=bool) if self.log else jnp.zeros(0, bool)
        start = jnp.stack(leaves) if leaves else jnp.zeros(0)
        values = jnp.where(log, start * jnp.exp(jnp.clip(z, -_ZMAX, _ZMAX)), start + self.scale * z)
        new = jax.tree_util.tree_unflatten(treedef, list(values))
        return eqx.combine(new, static)

    def physical_step(self, z: Float[Array, " free"]) -> Float[Array, " free"]:
        """d value / d z at `z` (to turn a covariance of z into physical units)."""
        dyn, _ = eqx.partition(self.start, self.mask)
        start = jnp.stack(jax.tree_util.tree_leaves(dyn)) if self.names else jnp.zeros(0)
        log = jnp.asarray(self.log, dtype=bool) if self.log else jnp.zeros(0, bool)
        return jnp.where(log, start * jnp.exp(jnp.clip(z, -_ZMAX, _ZMAX)), self.scale)


def make_unknowns(start: Model, free: Sequence[str], dt: float) -> Unknowns:
    """The unknowns for the `free` names of `start`, with one sample `dt` [s] as the delay's
    unit."""
    names_all = leaf_names(start)
    flags = tuple(n in free for n in names_all)
    mask_of(start, free)  # checks the names
    values = np.asarray([float(x) for x in jax.tree_util.tree_leaves(start)])
    scales = [None] * 7 + [s for e in start.effects for s in e.param_scales]
    names, scale, log = [], [], []
    for i, n in enumerate(names_all):
        if n not in free:
            continue
        names.append(n)
        if i < 6:
            if not values[i] > 0:
                raise ValueError(f"the start has {n} = {values[i]:.4g}; a free base parameter "
                                 "must start positive (lab convention).")
            scale.append(values[i])
            log.append(True)
        else:
            scale.append(dt if i == 6 else scales[i])
            log.append(False)
    return Unknowns(start, jnp.asarray(np.array(scale, dtype=float)), flags, tuple(names),
                    tuple(log))
