"""`Trajectory`: the one container that simulated data, files and the hardware reader all fill.

Sample times, two joint angles, the input voltage and optional joint velocities, with static
metadata for the input's hold and the angle convention. Experiments stack on a leading batch
axis; shorter ones are padded (the last real sample repeated, time continuing) and carry a
boolean `mask` (True = real sample), so every array stays finite; estimators weight padding 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

Hold = Literal["zoh", "continuous"]


class Convention(eqx.Module):
    """How the angles of a data set relate to the lab convention.

    lab q1 = arm_sign * q1_data;
    lab q2 = pendulum_sign * q2_data + (pi if pendulum_zero == "down" else 0).

    The lab convention is q2 = 0 upright, positive voltage accelerating q1 positively, and the
    pendulum direction chosen so that the coupling parameter is positive. The QUBE-Servo and most
    logs use `pendulum_zero="down"`.
    """

    pendulum_zero: Literal["up", "down"] = eqx.field(static=True, default="up")
    arm_sign: int = eqx.field(static=True, default=1)
    pendulum_sign: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if self.pendulum_zero not in ("up", "down"):
            raise ValueError(
                f"`pendulum_zero` must be 'up' or 'down', got {self.pendulum_zero!r}."
            )
        for name in ("arm_sign", "pendulum_sign"):
            if getattr(self, name) not in (1, -1):
                raise ValueError(f"`{name}` must be +1 or -1, got {getattr(self, name)!r}.")

    @property
    def offset(self) -> float:
        return math.pi if self.pendulum_zero == "down" else 0.0

    def q_to_lab(self, q: Float[ArrayLike, "*time 2"]) -> Float[Array, "*time 2"]:
        q = jnp.asarray(q)
        return jnp.stack(
            [self.arm_sign * q[..., 0], self.pendulum_sign * q[..., 1] + self.offset], axis=-1
        )

    def q_from_lab(self, q: Float[ArrayLike, "*time 2"]) -> Float[Array, "*time 2"]:
        q = jnp.asarray(q)
        return jnp.stack(
            [self.arm_sign * q[..., 0], self.pendulum_sign * (q[..., 1] - self.offset)], axis=-1
        )

    def qd_to_lab(self, qd: Float[ArrayLike, "*time 2"]) -> Float[Array, "*time 2"]:
        qd = jnp.asarray(qd)
        sign = jnp.array([self.arm_sign, self.pendulum_sign], dtype=qd.dtype)
        return qd * sign.reshape((1,) * (qd.ndim - 1) + (2,))

    qd_from_lab = qd_to_lab  # the sign flips are their own inverse


LAB = Convention()


class Trajectory(eqx.Module):
    """One experiment, or a batch of them on a leading axis.

    **Fields:**

    - `t`: sample times [s], strictly increasing, shape `(*batch, time)`.
    - `q`: joint angles [rad] (arm, pendulum), shape `(*batch, time, 2)`.
    - `v`: motor voltage [V] applied from each sample (zero-order hold) or passing through it
      (continuous), shape `(*batch, time)`.
    - `qd`: joint velocities [rad/s] or None when only angles were measured.
    - `mask`: True for real samples, or None when every sample is real.
    - `hold`: "zoh" (the voltage v[k] is held on [t[k], t[k+1])) or "continuous" (linear
      between samples). Static.
    - `convention`: the angle convention of `q` and `qd`. Static.
    """

    # NumPy or JAX arrays, stored as given (no conversion: data read from files stay NumPy).
    t: Float[Array | np.ndarray, "*batch time"]
    q: Float[Array | np.ndarray, "*batch time 2"]
    v: Float[Array | np.ndarray, "*batch time"]
    qd: Float[Array | np.ndarray, "*batch time 2"] | None = None
    mask: Bool[Array | np.ndarray, "*batch time"] | None = None
    hold: Hold = eqx.field(static=True, default="zoh")
    convention: Convention = eqx.field(static=True, default=LAB)

    def __check_init__(self):
        if self.hold not in ("zoh", "continuous"):
            raise ValueError(f"`hold` must be 'zoh' or 'continuous', got {self.hold!r}.")
        # Shape checks only where shapes are concrete (always, also under jit/vmap tracing).
        t_shape = self.t.shape
        if self.q.shape != (*t_shape, 2):
            raise ValueError(
                f"`q` must have shape {(*t_shape, 2)} (times x 2 angles), got {self.q.shape}."
            )
        if self.v.shape != t_shape:
            raise ValueError(
                f"input `v` and times `t` must have the same length: v has shape "
                f"{self.v.shape}, t has shape {t_shape}."
            )
        if self.qd is not None and self.qd.shape != (*t_shape, 2):
            raise ValueError(f"`qd` must have shape {(*t_shape, 2)}, got {self.qd.shape}.")
        if self.mask is not None and self.mask.shape != t_shape:
            raise ValueError(f"`mask` must have shape {t_shape}, got {self.mask.shape}.")

    @property
    def n_samples(self) -> int:
        return self.t.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.t.shape[:-1]

    def valid(self) -> Bool[Array, "*batch time"]:
        """The mask, or all True."""
        return jnp.ones(self.t.shape, bool) if self.mask is None else self.mask

    def to_lab(self) -> Trajectory:
        """The same data in the lab convention (q2 = 0 upright)."""
        c = self.convention
        return Trajectory(
            t=self.t,
            q=c.q_to_lab(self.q),
            v=self.v,
            qd=None if self.qd is None else c.qd_to_lab(self.qd),
            mask=self.mask,
            hold=self.hold,
            convention=LAB,
        )

    def in_convention(self, convention: Convention) -> Trajectory:
        """The same data expressed in another angle convention."""
        s = self.to_lab()
        return Trajectory(
            t=s.t,
            q=convention.q_from_lab(s.q),
            v=s.v,
            qd=None if s.qd is None else convention.qd_from_lab(s.qd),
            mask=s.mask,
            hold=s.hold,
            convention=convention,
        )

    def with_velocities(self, qd: Float[ArrayLike, "*batch time 2"] | None) -> Trajectory:
        return Trajectory(self.t, self.q, self.v, None if qd is None else jnp.asarray(qd),
                          self.mask, self.hold, self.convention)

    def __getitem__(self, index) -> Trajectory:
        """Index the batch axis (`traj[0]`, `traj[1:3]`)."""
        if not self.batch_shape:
            raise IndexError("this Trajectory has no batch axis to index.")
        take = lambda x: None if x is None else x[index]  # noqa: E731
        return Trajectory(take(self.t), take(self.q), take(self.v), take(self.qd),
                          take(self.mask), self.hold, self.convention)

    def unpad(self) -> list[Trajectory]:
        """Split a (padded) batch back into a list of unpadded single experiments."""
        if len(self.batch_shape) != 1:
            raise ValueError("`unpad` needs a Trajectory with exactly one batch axis.")
        out = []
        for b in range(self.batch_shape[0]):
            n = self.n_samples if self.mask is None else int(np.sum(np.asarray(self.mask[b])))
            one = self[b]
            sl = lambda x, n=n: None if x is None else x[:n]  # noqa: E731
            out.append(Trajectory(sl(one.t), sl(one.q), sl(one.v), sl(one.qd), None,
                                  self.hold, self.convention))
        return out


def stack(trajectories: Sequence[Trajectory], length: int | None = None) -> Trajectory:
    """Stack single experiments on a new leading batch axis, padding to a common length.

    All must share `hold`, and either all or none carry velocities. They are converted to the
    convention of the first. Padded samples have `mask` False.
    """
    trajectories = list(trajectories)
    if not trajectories:
        raise ValueError("`stack` needs at least one Trajectory.")
    first = trajectories[0]
    for i, tr in enumerate(trajectories):
        if tr.batch_shape:
            raise ValueError(f"trajectory {i} is already batched (shape {tr.t.shape}).")
        if tr.hold != first.hold:
            raise ValueError(
                f"trajectory {i} has hold={tr.hold!r} but trajectory 0 has {first.hold!r}."
            )
        if (tr.qd is None) != (first.qd is None):
            raise ValueError("either every trajectory carries velocities `qd` or none does.")
    n = max(tr.n_samples for tr in trajectories) if length is None else length
    ts, qs, vs, qds, masks = [], [], [], [], []
    for tr in trajectories:
        tr = tr.in_convention(first.convention)
        m = tr.n_samples
        if m > n:
            raise ValueError(f"`length`={n} is shorter than a trajectory of {m} samples.")
        t = np.asarray(tr.t, dtype=float)
        dt = t[-1] - t[-2] if m > 1 else 1.0
        pad = n - m
        ts.append(np.concatenate([t, t[-1] + dt * np.arange(1, pad + 1)]))
        edge = lambda x, pad=pad: np.concatenate(  # noqa: E731
            [np.asarray(x), np.repeat(np.asarray(x)[-1:], pad, 0)])
        qs.append(edge(tr.q))
        vs.append(edge(tr.v))
        if tr.qd is not None:
            qds.append(np.concatenate([np.asarray(tr.qd), np.zeros((pad, 2))]))
        masks.append(np.arange(n) < m)
    all_full = all(mk.all() for mk in masks)
    return Trajectory(
        t=jnp.asarray(np.stack(ts)),
        q=jnp.asarray(np.stack(qs)),
        v=jnp.asarray(np.stack(vs)),
        qd=jnp.asarray(np.stack(qds)) if qds else None,
        mask=None if all_full else jnp.asarray(np.stack(masks)),
        hold=first.hold,
        convention=first.convention,
    )
