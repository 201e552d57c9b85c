"""Energy regressor: jitted + vmapped JAX batch against the seed's algorithm in a NumPy loop.

Both sides get the same B trajectories of 10,000 samples with velocities (so the benchmark
times the regressor, not the velocity filter). The NumPy side is the seed's algorithm as a user
would write it: cumulative trapezoid rows (scipy.integrate.cumulative_trapezoid) and
numpy.linalg.lstsq, one trajectory at a time. The JAX side is `sysid_jax.fit_energy(batch,
joint=False)`: one jitted, vmapped call for the whole batch, interval quadrature, QR solve,
identifiability checks included. Compile time is reported apart from the steady state (min of
several repeats).

One JSON line per case; the last line is a summary with "speedup_vs_numpy" (largest batch).

    python benchmarks/bench_energy.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sysid_jax as sj  # noqa: E402
from sysid_jax import _excitation as excitation  # noqa: E402


def make_batch(B: int, n: int = 10_000, distinct: int = 4, seed: int = 0):
    """B experiments: `distinct` simulated ones, tiled, each with tiny velocity noise."""
    params = sj.qube_servo2()
    t = np.arange(n) * 1e-3
    sims = [sj.simulate(params, t, excitation.swing(t, f_swing=1.4 + 0.1 * i)) for i in
            range(distinct)]
    rng = np.random.default_rng(seed)
    exps = []
    for b in range(B):
        s = sims[b % distinct]
        qd = np.asarray(s.qd) + 1e-6 * rng.standard_normal(s.qd.shape)
        exps.append(sj.Trajectory(s.t, s.q, s.v, qd=qd))
    return params, exps


def time_min(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run_case(B: int, repeats: int, stride: int) -> dict:
    params, exps = make_batch(B)
    batch = sj.stack(exps)
    true = np.asarray(params.to_vector())
    # The baseline gets plain NumPy arrays, as a user of the seed's script would have them.
    arrays = [tuple(np.asarray(x) for x in (e.t, e.q, e.qd, e.v)) for e in exps]

    def jax_fit():
        return jax.block_until_ready(sj.fit_energy(batch, joint=False, stride=stride).theta)

    t0 = time.perf_counter()
    theta = jax_fit()
    first_call = time.perf_counter() - t0
    # Rounds of `repeats` back-to-back calls of each side, minimum over all: a slow spell of
    # the (shared) machine then hits both sides alike. (Alternating single calls instead lets
    # XLA's worker threads fall asleep during the NumPy loop, which costs the JAX side 30 %:
    # what a first call after other work sees, included in neither side's steady state.)
    jax_s = np_s = np.inf
    for _ in range(3):
        jax_s = min(jax_s, time_min(jax_fit, repeats))
        np_s = min(np_s, time_min(lambda: [sj.seed_numpy(*a) for a in arrays], repeats))
    seed_theta = np.stack([sj.seed_numpy(*a) for a in arrays])
    return {
        "case": f"B={B} stride={stride}",
        "batch": B,
        "samples": exps[0].n_samples,
        "stride": stride,
        "jax_compile_s": round(first_call - jax_s, 4),
        "jax_steady_s": round(jax_s, 5),
        "numpy_loop_s": round(np_s, 5),
        "speedup_vs_numpy": round(np_s / jax_s, 2),
        "jax_worst_rel_err": float(np.max(np.abs(np.asarray(theta) / true - 1))),
        "numpy_worst_rel_err": float(np.max(np.abs(seed_theta / true - 1))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small batches, finishes in < 1 min")
    args = ap.parse_args(argv)
    sizes = (1, 16, 64) if args.quick else (1, 16, 64, 256)
    repeats = 5 if args.quick else 10
    results = []
    for stride in (1, 10):
        for B in sizes:
            r = run_case(B, repeats, stride)
            results.append(r)
            print(json.dumps(r), flush=True)
    largest = [r for r in results if r["batch"] == sizes[-1]]
    summary = {
        "summary": True,
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "jax": jax.__version__,
        "batch": sizes[-1],
        "speedup_vs_numpy": largest[0]["speedup_vs_numpy"],
        "speedup_vs_numpy_stride10": largest[1]["speedup_vs_numpy"],
    }
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
