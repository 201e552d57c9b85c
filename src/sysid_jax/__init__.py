"""sysid_jax: identify a Furuta pendulum's physics from data, on JAX."""

from importlib.metadata import PackageNotFoundError, version

from ._energy import EnergyFit as EnergyFit
from ._energy import energy_rows as energy_rows
from ._energy import fit_energy as fit_energy
from ._energy import fit_energy_seed as fit_energy_seed
from ._energy import shard_batch as shard_batch
from ._lstsq import IdentifiabilityError as IdentifiabilityError
from ._lstsq import IllConditionedWarning as IllConditionedWarning
from ._model import G as G
from ._model import PARAM_NAMES as PARAM_NAMES
from ._model import FurutaParams as FurutaParams
from ._model import accelerations as accelerations
from ._model import energy as energy
from ._model import energy_basis as energy_basis
from ._model import from_physical as from_physical
from ._model import qube_servo2 as qube_servo2
from ._model import to_physical as to_physical
from ._signals import estimate_velocities as estimate_velocities
from ._simulate import simulate as simulate
from ._trajectory import SEED as SEED
from ._trajectory import Convention as Convention
from ._trajectory import Trajectory as Trajectory
from ._trajectory import stack as stack

try:
    __version__ = version("sysid_jax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
