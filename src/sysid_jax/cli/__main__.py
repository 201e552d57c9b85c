"""`python -m sysid_jax.cli`: the console script `sysid-jax`."""

import sys

from . import main

sys.exit(main())
