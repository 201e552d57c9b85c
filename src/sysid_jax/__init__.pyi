# The public names of sysid_jax: this list is the only one. `__init__.py` reads it
# (`lazy_loader.attach_stub`) to import each name on first use, and static checkers read it
# as the package's interface. tests/test_package.py checks it both ways.
from ._data.datasets import DataQualityWarning, load_macstepien, macstepien_logs
from ._data.excitation import chirp, multisine, prbs, read_excitation, swing, write_excitation
from ._data.files import check_arrays, read_trajectory, write_trajectory
from ._design.design import Design, DesignError, Limits, design_excitation
from ._design.identifiability import Identifiability, identifiability
from ._estimate.energy import (
    EnergyFit,
    auto_stride,
    energy_rows,
    fit_energy,
    fit_energy_lab,
    lab_numpy,
    shard_batch,
)
from ._estimate.lstsq import IdentifiabilityError, IllConditionedWarning
from ._estimate.result import Fit, UnphysicalFitError
from ._estimate.shooting import fit_shooting
from ._estimate.shooting.result import SHOOTING_NAMES, ConvergenceError, ShootingFit
from ._judge.bootstrap import EnergyBootstrap, energy_bootstrap
from ._judge.conventions import ConventionError, ConventionReport, detect_convention
from ._judge.demo import DemoResult, run_demo
from ._judge.diagnose import Diagnosis, diagnose
from ._judge.hold_choice import HoldReport, detect_hold, hold_share
from ._judge.validate import Validation, fit_percent, validate
from ._judge.velocity_choice import VelocityChoice, choose_velocity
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
from ._model.linear import LinearModel, linearize
from ._model.model import (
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
from ._model.plausibility import Plausibility, check_physical
from ._model.trajectory import LAB, Convention, Trajectory, stack
from ._report.design_figure import design_figure
from ._report.diagnosis_figure import diagnosis_figure
from ._report.fit_json import read_fit, write_fit
from ._report.validation_figure import validation_figure
from ._rig.protocol import ProtocolError
from ._rig.record import RecordError, RecordReport, list_ports, record
from ._rig.simdevice import SimDevice
from ._signals.quantise import quantise
from ._signals.velocity import VelocitySetting, estimate_velocities, kalman_smooth, velocity
from ._simulate.closed_loop import TwinRun, balance_twin, swingup_twin
from ._simulate.continuous import simulate_input
from ._simulate.simulate import simulate
from ._simulate.twin import qube_twin
from ._simulate.withheld import REFERENCE_MAGNITUDE, withheld_data

__version__: str
