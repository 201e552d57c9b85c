import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

# The command line keeps JAX's compiled programs between runs (`sysid_jax.cli.cache_dir`); the
# suite's command lines (in-process and subprocesses) share one cache of their own, never the
# user's, so a later subprocess loads what an earlier one compiled.
os.environ.setdefault("SYSID_JAX_CACHE", tempfile.mkdtemp(prefix="sysid_jax_test_cache_"))
