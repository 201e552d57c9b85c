"""Cold start: each command in a fresh process, with an empty compilation cache and again with
the cache the first run left, the compile time and the run time apart.

A user pays for compilation on every new machine and on every new shape of data. Each case
runs twice in its own process with `SYSID_JAX_CACHE` pointing at a new, empty folder: "cold"
(empty) and then "warm" (what the cold run stored). A listener on `jax.monitoring` sums the
time of the programs the command needs (compiled, or read from the persistent cache) and counts
them, and those read from the cache (`loaded`); the rest of the wall time is run time
(imports, tracing, Python and the work itself).

Goals (issue "Cold start and scale"), on the 2-core machine: energy fit <= 5 s cold and
<= 1.5 s warm; shooting fit <= 20 s cold and <= 3 s warm; diagnose <= 45 s cold and <= 20 s
warm; design <= 40 s cold. This script measures; it does not assert them.

`--programs on,off` runs each case also with `SYSID_JAX_PROGRAMS=off` (JAX's compilation cache
alone, every program traced again: the baseline for `sysid_jax._jit.persistent`), each with a
cache folder of its own, the two interleaved so that a change in the machine's load hits both;
each line records `programs_cache` ("on" or "off"). The kept programs are keyed by the package's
source, so each line also records `source`, a digest of the package's files when it ran: a
cold and warm pair whose sources differ (the tree edited meanwhile) is no warm measurement.

Run: `python benchmarks/bench_cold.py [--cases fit,shooting,diagnose,design] [--programs on,off]`.
One JSON line per case, state and setting to `benchmarks/results/bench_cold.jsonl`, and a table
on stdout.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "bench_cold.jsonl"

# The child: register the listener before the command imports anything of its own, run the
# command through the CLI's own entry point, report what JAX compiled.
CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import jax.monitoring as mon
stats = {"compile_s": 0.0, "programs": 0, "loaded": 0}
def on_duration(event, seconds, **_):
    if event == "/jax/core/compile/backend_compile_duration":  # compiled, or read from cache
        stats["compile_s"] += seconds
        stats["programs"] += 1
def on_event(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        stats["loaded"] += 1
mon.register_event_duration_secs_listener(on_duration)
mon.register_event_listener(on_event)
from sysid_jax import cli
try:
    rc = cli.main(sys.argv[1:])
except SystemExit as e:
    rc = e.code
stats["wall_s"] = time.perf_counter() - t0
stats["rc"] = rc
print("BENCH " + json.dumps(stats), file=sys.stderr)
"""


def cases(data: Path, out: Path) -> dict[str, list[str]]:
    return {
        "fit": ["--quiet", "fit", str(data), "-o", str(out / "fit.json")],
        "shooting": ["--quiet", "fit", str(data), "--method", "shooting",
                     "-o", str(out / "shooting.json")],
        "diagnose": ["--quiet", "diagnose", str(data), "-o", str(out / "diagnosis.json")],
        "design": ["--quiet", "design", "--seconds", "10", "--rate", "1000", "--limit", "5",
                   "--arm-range", "1.5", "-o", str(out / "excitation.csv")],
    }


def source() -> str:
    """A digest of the package's Python files, where the child processes import them from
    (found without importing the package)."""
    root = Path(importlib.util.find_spec("sysid_jax").origin).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


def run(args: list[str], cache: Path, programs: str) -> dict:
    env = {**os.environ, "SYSID_JAX_CACHE": str(cache), "SYSID_JAX_PROGRAMS": programs}
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], env=env, capture_output=True,
                          text=True, stdin=subprocess.DEVNULL)
    line = next((x for x in proc.stderr.splitlines() if x.startswith("BENCH ")), None)
    if line is None:
        raise RuntimeError(f"{args}: no report; stderr ends {proc.stderr[-2000:]}")
    stats = json.loads(line[6:])
    if stats["rc"] not in (0, None):
        raise RuntimeError(f"{args} exited {stats['rc']}: {proc.stderr[-2000:]}")
    stats["run_s"] = stats["wall_s"] - stats["compile_s"]
    return stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="fit,shooting,diagnose,design")
    ap.add_argument("--programs", default="on",
                    help="comma-separated settings of SYSID_JAX_PROGRAMS to run, of on,off")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    settings = args.programs.split(",")
    if not settings or any(x not in ("on", "off") for x in settings):
        ap.error(f"--programs takes 'on', 'off' or 'on,off', not {args.programs!r}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = tmp / "run.csv"  # 10 s at 1 kHz, 2048 counts/rev, angles only
        subprocess.run([sys.executable, "-m", "sysid_jax.cli", "--quiet", "simulate",
                        "--seconds", "10", "--rate", "1000", "--counts-per-rev", "2048",
                        "--no-velocities", "-o", str(data)], check=True,
                       env={**os.environ, "SYSID_JAX_CACHE": "off"})
        meta = {"date": datetime.date.today().isoformat(), "machine": platform.machine(),
                "cpus": os.cpu_count(), "python": platform.python_version()}
        print(f"{'case':10s} {'state':5s} {'kept':4s} {'wall s':>7s} {'compile s':>9s} "
              f"{'run s':>6s} {'programs':>8s} {'loaded':>6s}")
        for name, argv in cases(data, tmp).items():
            if name not in args.cases.split(","):
                continue
            for state in ("cold", "warm"):
                for programs in settings:
                    s = run(argv, tmp / f"cache-{name}-{programs}", programs)
                    row = {"case": name, "state": state, "programs_cache": programs,
                           "source": source(),
                           **{k: round(v, 2) if isinstance(v, float) else v
                              for k, v in s.items()}, **meta}
                    print(f"{name:10s} {state:5s} {programs:4s} {s['wall_s']:7.1f} "
                          f"{s['compile_s']:9.1f} {s['run_s']:6.1f} {s['programs']:8d} "
                          f"{s['loaded']:6d}", flush=True)
                    with open(args.out, "a") as f:
                        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
