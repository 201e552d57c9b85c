"""Statistics of the QUBE-Servo-2-like twin (`sysid_jax.datasets.qube_twin`, the real-rig-like
data the
benchmarks and the tests use), and the time to generate it.

Run: `python benchmarks/twin.py [n_runs]` (default 150 runs, seeds 0 and 1).
"""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # the twin needs float64 (see its docstring)

from sysid_jax._simulate.twin import twin_stats  # noqa: E402
from sysid_jax.datasets import qube_twin  # noqa: E402

if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 150
    start = time.perf_counter()
    runs = qube_twin(n)
    first = time.perf_counter() - start
    start = time.perf_counter()
    runs = qube_twin(n, seed=1)
    again = time.perf_counter() - start
    print(f"{n} runs: {first:.2f} s with compilation, {again:.2f} s for another seed")
    for seed in (0, 1):
        stats = twin_stats(qube_twin(n, seed=seed))
        print(f"seed {seed}:")
        for key, value in stats.items():
            print(f"  {key:36s} {value:.3g}" if isinstance(value, float) else
                  f"  {key:36s} {value}")
