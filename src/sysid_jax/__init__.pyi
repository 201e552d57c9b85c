# The public names of sysid_jax: this list is the only one. `__init__.py` reads it
# (`lazy_loader.attach_stub`) to import each name on first use, and static checkers read it
# as the package's interface. tests/test_package.py checks it both ways.
from . import datasets, effects, exceptions, excitation, rig
from ._data.files import read_trajectory, write_trajectory
from ._design.design import Design, design_excitation
from ._design.identifiability import Identifiability, identifiability
from ._design.settings import InputDesign, Limits, Spread
from ._estimate.energy import EnergyFit, fit_energy, shard_batch
from ._estimate.result import Fit
from ._estimate.shooting import fit_shooting
from ._estimate.shooting.result import ShootingFit
from ._estimate.shooting.settings import MultipleShooting
from ._judge.bootstrap import EnergyBootstrap, energy_bootstrap
from ._judge.conventions import ConventionReport, detect_convention
from ._judge.diagnose import Diagnosis, diagnose
from ._judge.hold_choice import HoldReport, detect_hold
from ._judge.search import EffectSearch
from ._judge.validate import Validation, validate
from ._judge.velocity_choice import VelocityChoice, choose_velocity
from ._model.linear import LinearModel, linearize
from ._model.model import (
    PARAM_NAMES,
    FurutaParams,
    Model,
    energy,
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
from ._signals.quantise import quantise
from ._signals.velocity import VelocitySetting, estimate_velocities
from ._simulate.continuous import simulate_input
from ._simulate.simulate import simulate

__version__: str
