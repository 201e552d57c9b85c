"""The errors and warnings that sysid_jax raises, in one place (as `numpy.exceptions`); the
recorder's own are in `sysid_jax.rig`. Each message says what to change."""

from ._data.datasets import DataQualityWarning
from ._design.design import DesignError
from ._estimate.lstsq import IdentifiabilityError, IllConditionedWarning
from ._estimate.result import UnphysicalFitError
from ._estimate.shooting.result import ConvergenceError
from ._judge.conventions import ConventionError

__all__ = [
    "ConventionError",
    "ConvergenceError",
    "DataQualityWarning",
    "DesignError",
    "IdentifiabilityError",
    "IllConditionedWarning",
    "UnphysicalFitError",
]
