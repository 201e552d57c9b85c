"""The identified model linearised about the pendulum's upright or hanging equilibrium: the
state-space model a controller is designed on.

`linearize` returns a `LinearModel`: x = (q1, q2, q1d, q2d), lab convention (q2 = 0 upright),
input v, the angles out; `A`, `B` are `jax.jacfwd` of `Model.vector_field`. Effects without a
derivative at rest are left out (`left_out`); the delay is reported beside it (`delay`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from .model import FurutaParams, Model, as_model

#: Effects without a derivative at rest (a sign, a dead band) or that are no state.
NOT_LINEAR = ("coulomb_arm", "coulomb_pendulum", "deadzone", "input_delay")
#: Lab q2 of each equilibrium.
EQUILIBRIA = {"up": 0.0, "down": float(np.pi)}


class LinearModel(eqx.Module):
    """x' = A (x - x0) + B (v - u0), y = C (x - x0) + D (v - u0), about an equilibrium. Final.

    **Fields:** `A` (4, 4), `B` (4, 1), `C` (2, 4), `D` (2, 1) (NumPy); `x0` (4,), `u0`
    [V]; `equilibrium` ("up" or "down"); `eigenvalues` of `A` (complex); `delay` [s] (the
    model's input delay, outside A..D); `left_out`: the model's effects without a linear
    part; `states`, `outputs`: names.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x0: np.ndarray
    u0: float
    equilibrium: str
    eigenvalues: np.ndarray
    delay: float
    left_out: tuple[str, ...]
    states: tuple[str, ...] = ("q1", "q2", "q1d", "q2d")
    outputs: tuple[str, ...] = ("q1", "q2")

    @property
    def unstable(self) -> bool:
        """Whether an eigenvalue has a positive real part (upright: the pendulum falls)."""
        return bool(np.any(self.eigenvalues.real > 1e-9))

    def to_json(self) -> dict:
        """JSON-ready: the matrices as nested lists, eigenvalues as [real, imag] pairs."""
        return {
            "equilibrium": self.equilibrium, "states": list(self.states),
            "outputs": list(self.outputs), "input": "v [V]",
            "A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
            "D": self.D.tolist(), "x0": self.x0.tolist(), "u0": self.u0,
            "eigenvalues": [[float(z.real), float(z.imag)] for z in self.eigenvalues],
            "delay_s": self.delay, "left_out": list(self.left_out),
            "convention": "lab: q2 = 0 upright, rad and rad/s; positive v accelerates q1 "
                          "positively",
        }


def linearize(model: Model | FurutaParams, equilibrium: str = "up") -> LinearModel:
    """`model` linearised about the pendulum upright (`"up"`) or hanging (`"down"`), the arm
    at 0 and at rest (docs/design/model.md).

    **Arguments:**

    - `model`: a `Model` (its smooth effects join) or `FurutaParams`.
    - `equilibrium`: "up" or "down".

    **Returns:** a `LinearModel`. Raises `ValueError` where no voltage holds the state at
    rest (an arm the input cannot move).
    """
    if equilibrium not in EQUILIBRIA:
        raise ValueError(f"`equilibrium` must be 'up' or 'down', got {equilibrium!r}.")
    model = as_model(model)
    kept = tuple(e for e in model.effects if e.name not in NOT_LINEAR)
    left = tuple(e.name for e in model.effects if e.name in NOT_LINEAR)
    smooth = Model(model.params, 0.0, kept)
    x0 = jnp.array([0.0, EQUILIBRIA[equilibrium], 0.0, 0.0])
    A, B, u0 = _jacobians(smooth, x0)
    return LinearModel(
        A=A, B=B, C=np.eye(2, 4), D=np.zeros((2, 1)), x0=np.asarray(x0), u0=u0,
        equilibrium=equilibrium, eigenvalues=np.linalg.eigvals(A),
        delay=float(model.delay), left_out=left)


def _jacobians(model: Model, x0: Float[jax.Array, " 4"]
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """A, B at `x0` and the voltage u0 that holds it (the arm's acceleration is affine in
    the voltage at rest: one Newton step finds it)."""
    f = model.vector_field
    gain = float(jax.jacfwd(f, argnums=1)(x0, jnp.asarray(0.0))[2])
    if gain == 0.0:
        raise ValueError("the voltage does not move the arm at rest: no input holds the "
                         "equilibrium, and no controller acts through it.")
    u0 = -float(f(x0, jnp.asarray(0.0))[2]) / gain
    u0 = 0.0 if abs(u0) < 1e-12 else u0  # rounding of an exact zero, not a voltage
    rest = np.asarray(f(x0, jnp.asarray(u0)))
    if not np.allclose(rest, 0.0, atol=1e-9):
        raise ValueError(f"the state {np.asarray(x0).tolist()} is not at rest under any "
                         f"voltage (x' = {rest.tolist()} at u0 = {u0:.4g} V).")
    A = np.asarray(jax.jacfwd(f, argnums=0)(x0, jnp.asarray(u0)))
    B = np.asarray(jax.jacfwd(f, argnums=1)(x0, jnp.asarray(u0))).reshape(4, 1)
    return A, B, u0


__all__ = ["LinearModel", "linearize", "NOT_LINEAR"]
