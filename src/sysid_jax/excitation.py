"""Standard inputs for an experiment (multisine, chirp, PRBS, a pendulum swing), and the
two-column file a rig plays them from."""

from ._data.excitation import chirp, multisine, prbs, read_excitation, swing, write_excitation

__all__ = ["chirp", "multisine", "prbs", "read_excitation", "swing", "write_excitation"]
