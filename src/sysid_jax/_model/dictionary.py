"""The feature dictionary that the diagnosis (`sysid_jax._judge.discover`) searches for a
residual torque, in families: the features of one physical mechanism (a cogging torque's sine
and cosine), kept or dropped together. Features of the state and the input, on the arm and on
the pendulum, in the lab convention; the library's effects (`sysid_jax._model.effects`) are
tried before the dictionary, so they are not in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .residual import SLOTS, Feature


@dataclass(frozen=True)
class Family:
    """Features kept or dropped together, on one joint, with what they mean.

    **Fields:** `kind` (a short name of the mechanism), `joint`, `features`, `detail` (the
    mechanism's parameter in words, e.g. "8 per turn").
    """

    kind: str
    joint: str
    features: tuple[Feature, ...]
    detail: str = ""

    @property
    def label(self) -> str:
        return f"{self.joint}: {self.kind}{', ' + self.detail if self.detail else ''}"

    @property
    def variables(self) -> list[str]:
        """The variables the family depends on, in `VARIABLES` order."""
        have = {v for f in self.features for v in f.variables}
        return [v for v in ("q1", "q2", "q1d", "q2d", "v") if v in have]

    def describe(self, coefficients: list[float]) -> str:
        """One line: the mechanism and its size, from the coefficients in natural units
        (V-equivalent per unit of each feature, before the norm)."""
        size = _size(self, coefficients)
        return f"{self.kind} on the {self.joint}{', ' + self.detail if self.detail else ''}, {size}"


def _size(fam: Family, c: list[float]) -> str:
    f0 = fam.features[0]
    if f0.shape == "harmonic":
        return f"{math.hypot(*c):.2g} V-equivalent"
    if f0.shape == "stribeck":
        return f"{c[0]:.2g} V-equivalent at rest"
    if f0.shape == "saturation":
        return f"coefficient {c[0]:.2f} (1 is a hard clip)"
    unit = {"drag": "(rad/s)^2", "cube": "(unit)^3", "product": "unit^2"}[f0.shape]
    return f"{c[0]:.3g} V-equivalent per {unit}"


def _harmonics(x: str, joint: str, n_max: int, start: int = 1) -> list[Family]:
    return [Family("periodic in " + x, joint,
                   (Feature("harmonic", x, joint, a=n), Feature("harmonic", x, joint, a=n,
                                                               b=math.pi / 2)),
                   f"{n} per turn") for n in range(start, n_max + 1)]


def _speed(x: str, joint: str) -> list[Family]:
    return ([Family("Stribeck friction", joint, (Feature("stribeck", x, joint, a=vs),),
                    f"vs = {vs:g} rad/s") for vs in (0.25, 0.5, 1.0, 2.0)]
            + [Family("drag", joint, (Feature("drag", x, joint),), f"{x}|{x}|"),
               Family("cubic damping", joint, (Feature("cube", x, joint),), f"{x}^3")])


def dictionary(v_max: float) -> list[Family]:
    """The families (docs/design/model.md) for an input whose largest magnitude is `v_max` [V]."""
    arm = (_harmonics("q1", "arm", 16) + _speed("q1d", "arm")
           + [Family("cubic spring", "arm", (Feature("cube", "q1", "arm"),), "q1^3")]
           + [Family("saturation", "arm", (Feature("saturation", "v", "arm", a=f * v_max),),
                     f"at +-{f * v_max:.3g} V") for f in np.arange(0.25, 0.951, 0.05)]
           + [Family("gain nonlinearity", "arm", (Feature("product", "v", "arm", other="v"),),
                     "v|v|"),
              Family("gain nonlinearity", "arm", (Feature("cube", "v", "arm"),), "v^3"),
              Family("speed-dependent gain", "arm",
                     (Feature("product", "v", "arm", other="q1d"),), "v|q1d|"),
              Family("pendulum drag on the arm", "arm",
                     (Feature("product", "q1d", "arm", other="q2d"),), "q1d|q2d|")])
    pendulum = (_harmonics("q2", "pendulum", 4) + _speed("q2d", "pendulum")
                + [Family("arm drag on the pendulum", "pendulum",
                          (Feature("product", "q2d", "pendulum", other="q1d"),), "q2d|q1d|")])
    families = arm + pendulum
    if any(len(f.features) > SLOTS for f in families):  # pragma: no cover - a table check
        raise AssertionError("a family has more features than a ResidualTorque holds")
    return families


__all__ = ["Family", "dictionary"]
