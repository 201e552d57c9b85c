"""sysid_jax: identify a Furuta pendulum's physics from data, and explain the sim-to-real gap.

The public names are listed once, in `__init__.pyi`, and imported on first use
(`lazy_loader`, scientific Python's SPEC 1), so that the command line's help and the file
and serial-port modules start without importing JAX.
"""

from importlib.metadata import PackageNotFoundError, version

import lazy_loader

__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)

try:
    __version__ = version("sysid_jax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"
