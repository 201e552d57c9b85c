"""The shared unknowns of a fit: the free leaves of a `Model`, as one scaled vector.

The free leaves are an `eqx.partition` mask over the `Model` pytree, built from names. The vector
z is dimensionless and zero at the start: a base parameter is `start * exp(z)` (z clipped to
+-23), the delay `start + dt * z`, an effect parameter `start + scale * z`. `active` (0/1 per
leaf) switches leaves off without recompiling: an inactive leaf stays at its start.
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


def _leaf_table(model: Model) -> list[tuple[str | None, float | None]]:
    """Per leaf of `model`, in pytree order: (name, scale of one unit of z) of a quantity, or
    (None, None) for an effect's setting (data, never estimated). The six parameters' scale is
    their start (log leaves); the delay's is filled in by `make_unknowns`."""
    table = [(n, None) for n in (*PARAM_NAMES, DELAY)]
    for e in model.effects:
        scales = iter(e.param_scales)
        table += [(None, None) if n is None else (n, next(scales)) for n in e.leaf_kinds()]
    if len(table) != len(jax.tree_util.tree_leaves(model)):
        raise TypeError("a Model's leaves must be its six parameters, its delay and its "
                        "effects' fields, one array each (an effect has a nested field?).")
    return table


def leaf_names(model: Model) -> tuple[str, ...]:
    """Names of every quantity of `model`, in pytree order: the six parameters, the delay, then
    each effect's parameters (its settings, which are data, are not among them)."""
    return tuple(n for n, _ in _leaf_table(model) if n is not None)


def mask_of(model: Model, free: Sequence[str]) -> Model:
    """The partition mask (a `Model`-shaped tree of bools) with the named leaves True."""
    names = leaf_names(model)
    unknown = sorted(set(free) - set(names))
    if unknown:
        raise ValueError(f"unknown names {unknown}; the model's quantities are {list(names)}.")
    leaves, treedef = jax.tree_util.tree_flatten(model)
    flags = [n is not None and n in free for n, _ in _leaf_table(model)]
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
    table = _leaf_table(start)
    flags = tuple(n is not None and n in free for n, _ in table)
    mask_of(start, free)  # checks the names
    leaves = jax.tree_util.tree_leaves(start)
    names, scale, log = [], [], []
    for i, ((n, step), flag) in enumerate(zip(table, flags, strict=True)):
        if not flag:
            continue
        names.append(n)
        if i < 6:
            value = float(leaves[i])
            if not value > 0:
                raise ValueError(f"the start has {n} = {value:.4g}; a free base parameter "
                                 "must start positive (lab convention).")
            scale.append(value)
            log.append(True)
        else:
            scale.append(dt if i == 6 else step)
            log.append(False)
    return Unknowns(start, jnp.asarray(np.array(scale, dtype=float)), flags, tuple(names),
                    tuple(log))
