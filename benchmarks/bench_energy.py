"""Energy regressor: jitted + vmapped JAX batch against the lab's algorithm in a NumPy loop.

Both sides get the same B trajectories of 10,000 samples with velocities (so the benchmark
times the regressor, not the velocity filter). The NumPy side is the lab's algorithm as a user
would write it: cumulative trapezoid rows (scipy.integrate.cumulative_trapezoid) and
numpy.linalg.lstsq, one trajectory at a time. The JAX side is `sysid_jax.fit_energy(batch,
joint=False)`: one jitted, vmapped call for the whole batch, interval quadrature, the Gram
solver (QR fallback), identifiability checks included. It runs as a user gets it
(`stride="auto"`: a row every 10 ms, every 10th sample here) and with a row at every sample
(`stride=1`, the lab's row count). Compile time is reported apart from the steady state (min
of several repeats).

One JSON line per case; the last line is a summary with "speedup_vs_numpy" (the largest
batch, 256 experiments by default, at the default stride), "speedup_by_batch" (every batch size
at the default stride) and "speedup_vs_numpy_stride1" (the largest batch run at stride 1: 64
with --quick, whose stride-1 case at 256 would take it past a minute). The speed-up grows with
the batch, as the call's fixed cost (about 0.5 ms: dispatch, checks, the small solves) is
shared by more experiments.

    python benchmarks/bench_energy.py [--quick] [--sizes 1,16,64,256] [--rounds N]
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
from lab_baseline import lab_numpy  # noqa: E402
from sysid_jax._data import excitation as excitation  # noqa: E402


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


def run_case(B: int, repeats: int, stride: int | str, rounds: int) -> dict:
    params, exps = make_batch(B)
    batch = sj.stack(exps)
    true = np.asarray(params.to_vector())
    # The baseline gets plain NumPy arrays, as a user of the lab's script would have them.
    arrays = [tuple(np.asarray(x) for x in (e.t, e.q, e.qd, e.v)) for e in exps]

    def jax_fit():
        return jax.block_until_ready(sj.fit_energy(batch, joint=False, stride=stride).theta)

    t0 = time.perf_counter()
    fit = sj.fit_energy(batch, joint=False, stride=stride)
    theta = jax.block_until_ready(fit.theta)
    first_call = time.perf_counter() - t0
    used = fit.stride
    # Paired rounds: in each, `repeats` back-to-back JAX calls (the first wakes XLA's worker
    # threads, which sleep during the NumPy loop; the minimum is the steady state), then the
    # NumPy loop (minimum of a few passes for small batches). This machine's speed drifts by a
    # third over tens of seconds, so the speed-up is the median of the rounds' own ratios,
    # each taken from the two sides measured within a fraction of a second of each other.
    def numpy_loop():
        return [lab_numpy(*a) for a in arrays]

    np_repeats = max(1, 16 // B)
    jax_t, np_t = [], []
    for _ in range(rounds):
        jax_t.append(time_min(jax_fit, repeats))
        np_t.append(time_min(numpy_loop, np_repeats))
    ratios = np.asarray(np_t) / np.asarray(jax_t)
    jax_s, np_s = min(jax_t), min(np_t)
    seed_theta = np.stack([lab_numpy(*a) for a in arrays])
    return {
        "case": f"B={B} stride={stride}" + (f" ({used})" if stride == "auto" else ""),
        "batch": B,
        "samples": exps[0].n_samples,
        "stride": used,
        "jax_compile_s": round(first_call - jax_s, 4),
        "jax_steady_s": round(jax_s, 5),
        "numpy_loop_s": round(np_s, 5),
        "speedup_vs_numpy": round(float(np.median(ratios)), 2),
        "speedup_quartiles": [round(float(x), 2) for x in np.percentile(ratios, [25, 75])],
        "speedup_best_times": round(np_s / jax_s, 2),  # the two sides' fastest rounds
        "rounds": rounds,
        "jax_worst_rel_err": float(np.max(np.abs(np.asarray(theta) / true - 1))),
        "numpy_worst_rel_err": float(np.max(np.abs(seed_theta / true - 1))),
    }


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(sorted({int(b) for b in text.split(",")}))
    except ValueError:
        sizes = ()
    if not sizes or sizes[0] < 1:
        raise argparse.ArgumentTypeError(
            f"expected positive batch sizes like 1,16,64, got {text!r}")
    return sizes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, no stride-1 case at "
                    "the largest batch; finishes in under a minute")
    ap.add_argument("--sizes", type=_sizes, default=(1, 16, 64, 256), metavar="B,B,...",
                    help="batch sizes (default 1,16,64,256)")
    ap.add_argument("--rounds", type=int, default=None, help="paired rounds per case "
                    "(default 12 with --quick, else 30)")
    args = ap.parse_args(argv)
    sizes = args.sizes
    sizes_stride1 = sizes[:-1] if args.quick and len(sizes) > 1 else sizes
    repeats, rounds = 5, args.rounds or (12 if args.quick else 30)
    if rounds < 1:
        ap.error(f"--rounds must be at least 1, got {rounds}")
    results = {}
    for stride, batches in (("auto", sizes), (1, sizes_stride1)):
        for B in batches:
            r = run_case(B, repeats, stride, rounds)
            results[stride, B] = r
            print(json.dumps(r), flush=True)
    head, head1 = results["auto", sizes[-1]], results[1, sizes_stride1[-1]]
    summary = {
        "summary": True,
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "jax": jax.__version__,
        "batch": sizes[-1],
        "stride": head["stride"],
        "speedup_vs_numpy": head["speedup_vs_numpy"],
        "speedup_quartiles": head["speedup_quartiles"],
        "speedup_by_batch": {str(B): results["auto", B]["speedup_vs_numpy"] for B in sizes},
        "speedup_vs_numpy_stride1": head1["speedup_vs_numpy"],
        "stride1_batch": sizes_stride1[-1],
    }
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
