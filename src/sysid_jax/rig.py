"""Record a rig: drive the motor over a serial port and log the encoders (`record`), or stand
in for a rig with a simulated one (`SimDevice`). Imports no JAX."""

from ._rig.protocol import ProtocolError
from ._rig.record import RecordError, RecordReport, list_ports, record
from ._rig.simdevice import SimDevice

__all__ = ["ProtocolError", "RecordError", "RecordReport", "SimDevice", "list_ports", "record"]
