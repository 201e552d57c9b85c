"""Unmodelled effects that a model can carry (`Model(params, delay, effects)`), each a final
equinox module with its own parameters; `EFFECTS` maps the names that the fits, the diagnosis
and the design take to their classes."""

from ._model.effects import (
    EFFECTS,
    ArmSpring,
    CoulombArm,
    CoulombPendulum,
    Deadzone,
    Effect,
    EffectTerms,
    InputDelay,
    InputOffset,
    PendulumInertia,
)

__all__ = [
    "EFFECTS",
    "ArmSpring",
    "CoulombArm",
    "CoulombPendulum",
    "Deadzone",
    "Effect",
    "EffectTerms",
    "InputDelay",
    "InputOffset",
    "PendulumInertia",
]
