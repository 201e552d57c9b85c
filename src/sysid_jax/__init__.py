"""sysid_jax: identify a Furuta pendulum's physics from data, and explain the sim-to-real gap.

The public names are re-exported lazily (PEP 562), so that `sysid-jax --help` and the file and
serial-port modules start without importing JAX.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

# public name -> private module that defines it
_EXPORTS = {
    "FurutaParams": "_model",
    "Model": "_model",
    "PARAM_NAMES": "_model",
    "G": "_model",
    "accelerations": "_model",
    "energy": "_model",
    "energy_basis": "_model",
    "from_physical": "_model",
    "to_physical": "_model",
    "qube_servo2": "_model",
    "Convention": "_trajectory",
    "SEED": "_trajectory",
    "Trajectory": "_trajectory",
    "stack": "_trajectory",
    "simulate": "_simulate",
    "EnergyFit": "_energy",
    "energy_rows": "_energy",
    "fit_energy": "_energy",
    "auto_stride": "_energy",
    "fit_energy_seed": "_energy",
    "seed_numpy": "_energy",
    "shard_batch": "_energy",
    "IdentifiabilityError": "_lstsq",
    "IllConditionedWarning": "_lstsq",
    "estimate_velocities": "_signals",
    "read_trajectory": "_io",
    "write_trajectory": "_io",
    "load_macstepien": "_io",
    "macstepien_logs": "_io",
    "check_arrays": "_io",
    "DataQualityWarning": "_io",
    "choose_velocity": "_signals",
    "VelocityChoice": "_signals",
    "kalman_smooth": "_signals",
    "record": "_hardware",
    "list_ports": "_hardware",
    "RecordReport": "_hardware",
    "RecordError": "_hardware",
    "SimDevice": "_simdevice",
    "ProtocolError": "_protocol",
    "fit_shooting": "_shooting",
    "ShootingFit": "_shooting",
    "ConvergenceError": "_shooting",
    "SHOOTING_NAMES": "_shooting",
    "validate": "_validate",
    "Validation": "_validate",
    "fit_percent": "_validate",
    "validation_figure": "_validate_plot",
    "energy_bootstrap": "_uncertainty",
    "EnergyBootstrap": "_uncertainty",
    "diagnose": "_diagnose",
    "Diagnosis": "_diagnose",
    "diagnosis_figure": "_diagnose_plot",
    "Effect": "_effects",
    "EffectTerms": "_effects",
    "EFFECTS": "_effects",
    "CoulombArm": "_effects",
    "CoulombPendulum": "_effects",
    "InputDelay": "_effects",
    "Deadzone": "_effects",
    "InputOffset": "_effects",
    "ArmSpring": "_effects",
    "PendulumInertia": "_effects",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sysid_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # cache: later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # static checkers and IDEs see the real names
    from ._diagnose import Diagnosis, diagnose
    from ._diagnose_plot import diagnosis_figure
    from ._effects import (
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
    from ._energy import (
        EnergyFit,
        auto_stride,
        energy_rows,
        fit_energy,
        fit_energy_seed,
        seed_numpy,
        shard_batch,
    )
    from ._hardware import RecordError, RecordReport, list_ports, record
    from ._io import (
        DataQualityWarning,
        check_arrays,
        load_macstepien,
        macstepien_logs,
        read_trajectory,
        write_trajectory,
    )
    from ._lstsq import IdentifiabilityError, IllConditionedWarning
    from ._model import (
        PARAM_NAMES,
        FurutaParams,
        G,
        Model,
        accelerations,
        energy,
        energy_basis,
        from_physical,
        qube_servo2,
        to_physical,
    )
    from ._protocol import ProtocolError
    from ._shooting import SHOOTING_NAMES, ConvergenceError, ShootingFit, fit_shooting
    from ._signals import VelocityChoice, choose_velocity, estimate_velocities, kalman_smooth
    from ._simdevice import SimDevice
    from ._simulate import simulate
    from ._trajectory import SEED, Convention, Trajectory, stack
    from ._uncertainty import EnergyBootstrap, energy_bootstrap
    from ._validate import Validation, fit_percent, validate
    from ._validate_plot import validation_figure

try:
    __version__ = version("sysid_jax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
