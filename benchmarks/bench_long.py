"""Long records at the command line: `simulate --seconds 2000` at 1 kHz, and the energy fit of
the 2,000,001-sample file it writes (angles only, 2048 counts/rev: velocities estimated, the
velocity filter chosen by held-out prediction), each timed as a whole command in its own
process, with its peak resident memory (`ru_maxrss` of the child).

Baseline in the same run: the lab's algorithm (`lab_baseline.lab_numpy`: cumulative
trapezoid rows and `numpy.linalg.lstsq`, in plain NumPy) on the same angles, with
Savitzky-Golay velocities, in its own process too.

Goals (issue "Real rigs, part 2"): simulate <= 60 s; fit <= 60 s and <= 2 GB peak.

Run: `python benchmarks/bench_long.py [--seconds 2000] [--out-dir DIR]`. One JSON line per
case to `benchmarks/results/bench_long.jsonl`, and a summary on stdout.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "bench_long.jsonl"
CLI = [sys.executable, "-m", "sysid_jax.cli", "--quiet"]

BASELINE = """
import sys, time, numpy as np, jax
jax.config.update("jax_enable_x64", True)
import sysid_jax as sj
from sysid_jax._signals.velocity import velocity
sys.path.insert(0, sys.argv[2])
from lab_baseline import lab_numpy
tr = sj.read_trajectory(sys.argv[1]).to_lab()
t, q, v = (np.asarray(a) for a in (tr.t, tr.q, tr.v))
qd = velocity(t, q, "savgol", window=0.02)
theta = lab_numpy(t, q, qd, v)
print(" ".join(repr(float(x)) for x in theta))
"""


# A fresh wrapper per case, so that its RUSAGE_CHILDREN peak is that case's alone.
WRAP = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
        "print('peak', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr);"
        " sys.exit(r.returncode)")


def _child(cmd: list[str]) -> dict:
    """Run `cmd` to the end: its wall time, peak resident memory [MiB] and stdout."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", WRAP, *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    peak = int(proc.stderr.strip().splitlines()[-1].split()[-1])  # KiB on Linux
    return {"wall_s": wall, "peak_rss_mib": peak / 1024.0, "stdout": proc.stdout}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2000.0)
    parser.add_argument("--out-dir", type=Path, default=None)
    args = parser.parse_args()
    work = Path(args.out_dir or tempfile.mkdtemp(prefix="bench_long_"))
    work.mkdir(parents=True, exist_ok=True)
    data = work / "long.npz"
    fit_json = work / "fit.json"
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    common = {"date": stamp, "machine": platform.machine(), "cpus": os.cpu_count(),
              "seconds": args.seconds, "samples": int(round(args.seconds * 1000)) + 1}

    sim = _child([*CLI, "simulate", "--out", str(data), "--seconds", str(args.seconds),
                  "--counts-per-rev", "2048", "--no-velocities"])
    base = _child([sys.executable, "-c", BASELINE, str(data), str(Path(__file__).parent)])
    fit = _child([*CLI, "fit", str(data), "--json", str(fit_json)])

    import numpy as np

    record = json.loads(fit_json.read_text())
    names = record["names"][:6]
    theta = np.array([record["params"][n] for n in names])
    true = np.array([0.04611958, 0.0266256, 0.026316, 0.3096, 0.142, 0.006])  # qube_servo2()
    lab = np.array([float(x) for x in base["stdout"].split()])
    rows = [
        {**common, "case": "simulate", "wall_s": sim["wall_s"], "peak_rss_mib":
         sim["peak_rss_mib"], "goal_s": 60.0},
        {**common, "case": "fit (energy, velocity chosen)", "wall_s": fit["wall_s"],
         "peak_rss_mib": fit["peak_rss_mib"], "goal_s": 60.0, "goal_mib": 2048.0,
         "worst_rel_error": float(np.max(np.abs(theta / true - 1))),
         "velocity": record.get("velocity"), "physical": record.get("physical")},
        {**common, "case": "baseline: lab's NumPy (savgol)", "wall_s": base["wall_s"],
         "peak_rss_mib": base["peak_rss_mib"],
         "worst_rel_error": float(np.max(np.abs(lab / true - 1)))},
    ]
    RESULTS.parent.mkdir(exist_ok=True)
    with RESULTS.open("a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    print("| case | wall [s] | peak RSS [MiB] | worst rel. error |")
    print("|---|---|---|---|")
    for row in rows:
        err = row.get("worst_rel_error")
        print(f"| {row['case']} | {row['wall_s']:.1f} | {row['peak_rss_mib']:.0f} | "
              + ("-" if err is None else f"{err:.2e}") + " |")
    ok = (rows[0]["wall_s"] <= 60 and rows[1]["wall_s"] <= 60
          and rows[1]["peak_rss_mib"] <= 2048)
    print(f"\nsummary: {common['samples']} samples; simulate {rows[0]['wall_s']:.1f} s, fit "
          f"{rows[1]['wall_s']:.1f} s at {rows[1]['peak_rss_mib']:.0f} MiB peak; goals "
          f"{'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
