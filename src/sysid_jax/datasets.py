"""Data to try the tools on: digital twins of a QUBE-Servo-like rig (open-loop records,
closed-loop swing-up and balance), records with a withheld unmodelled effect, and the shared
real logs of a home-built pendulum."""

from ._data.datasets import load_macstepien, macstepien_logs
from ._simulate.closed_loop import TwinRun, balance_twin, swingup_twin
from ._simulate.twin import qube_twin
from ._simulate.withheld import REFERENCE_MAGNITUDE, withheld_data

__all__ = [
    "REFERENCE_MAGNITUDE",
    "TwinRun",
    "balance_twin",
    "load_macstepien",
    "macstepien_logs",
    "qube_twin",
    "swingup_twin",
    "withheld_data",
]
