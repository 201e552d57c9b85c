"""Names the command line's help lists, here without JAX, NumPy or SciPy.

The one list of each: `sysid_jax._signals.velocity` takes its estimators from
`VELOCITY_METHODS`, and `sysid_jax._model.effects` builds `EFFECTS` in the order of
`EFFECT_NAMES` (and fails at import if an effect is missing from it). The command line's
help imports only this module.
"""

#: The velocity estimators (`sysid_jax.estimate_velocities`).
VELOCITY_METHODS: tuple[str, ...] = ("savgol", "butter", "kalman", "diff")

#: The built-in effects (`sysid_jax.effects.EFFECTS`), in the order `sysid-jax diagnose` tries them.
EFFECT_NAMES: tuple[str, ...] = ("coulomb_arm", "coulomb_pendulum", "input_delay", "deadzone",
                                 "input_offset", "arm_spring", "pendulum_inertia")
