"""Diagnosis benchmark: detection rate against effect magnitude, false-positive rate, run time.

For each effect of the library, data with that effect withheld (`withheld.py`: 10 s at 1 kHz,
2048 counts/rev, angles only) at magnitudes 0.5x, 1x and 2x its reference magnitude (the one
that makes the nominal model's held-out k-step error about 2.5x the true model's; `--quick`
drops 2x), several
seeds (encoder offset and input). A run *detects* the effect when the verdict is exactly that
effect. With nothing withheld, over seeds and two input kinds, the verdict should be empty.

One JSON line per diagnosis, then a summary per effect (smallest magnitude detected in at least
80 % of the seeds) and overall (false-positive rate, median run time).

`--outside`: the discovery benchmark (issue 14). For each effect outside the library
(`outside.py`, at its reference magnitude) over seeds that alternate swing and multisine
inputs (multisine only where `outside.BENCH_INPUTS` says the swing cannot show it), the
diagnosis's `"unexplained"` report is scored: the effect is *discovered* when some
entry of `"discovered"` has the effect's joint, its variable among its `"features"`, and a
`"reduction"` of at least 0.5 (`OUTSIDE_TRUTH`). Nulls, 10 seeds each: nothing withheld, and a
single library effect at its reference magnitude; there `discovered` must be empty (and, for
the library effect, the verdict exactly that effect). A run whose report cannot be read is an
error in its own line, never a crash of the benchmark.

Run time: each line's `"seconds"` is one diagnosis in this process (JAX's compilation cache
and the traced programs kept by `sysid_jax._jit.persistent` on, as the command line has them).
What a user's new process pays comes last, `--outside` only: the first case again, each in a
new process, with the kept programs (`"programs": "on"`) and without them
(`SYSID_JAX_PROGRAMS=off`, the process traces every program: the baseline).

    python benchmarks/bench_diagnose.py [--quick] [--out FILE]
    python benchmarks/bench_diagnose.py --outside [--quick] [--effects a,b] [--out FILE]
    python benchmarks/bench_diagnose.py --table FILE   # Markdown table of --outside lines
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from sysid_jax.cli import use_compilation_cache  # noqa: E402

# As the command line does: JAX's persistent compilation cache, so that only a machine's first
# run compiles (its first diagnosis then takes a minute or two longer; the summary says
# whether the cache was on).
CACHE = use_compilation_cache()
from sysid_jax._jit.persistent import directory  # noqa: E402

PROGRAMS = directory() is not None  # traced programs kept between processes (`_jit/persistent`)

sys.path.insert(0, str(Path(__file__).parent))
import outside  # noqa: E402
from sysid_jax._judge.diagnose import diagnose  # noqa: E402
from sysid_jax.datasets import REFERENCE_MAGNITUDE  # noqa: E402
from sysid_jax.datasets import withheld_data as withheld  # noqa: E402


def run(effect, scale, seed, kind) -> dict:
    data = withheld({effect: REFERENCE_MAGNITUDE[effect]} if effect else None, seed=seed,
                    kind=kind, scale=scale)
    t0 = time.perf_counter()
    try:
        d = diagnose(data)
        out = {"verdict": d.verdict, "groups": d.groups,
               "reduction": d.final["reduction"],
               "discovered": [e["description"] for e in d.unexplained["discovered"]],
               "best": d.effects[0]["name"], "best_z": d.effects[0]["evidence"]["z"]}
    except Exception as e:  # a failed case is reported, not hidden
        out = {"error": f"{type(e).__name__}: {e}"}
    out.update({"effect": effect, "scale": scale, "seed": seed, "input": kind,
                "seconds": round(time.perf_counter() - t0, 1)})
    out["correct"] = out.get("verdict") == ([effect] if effect else [])
    return out


OUTSIDE_TRUTH = outside.TRUTH
INPUTS = ("swing", "multisine")


def is_discovered(entries: list[dict], truth: outside.Truth, min_reduction: float = 0.5) -> bool:
    """Whether a `"discovered"` list names the effect: an entry on its joint, with its variable
    among the features, removing at least `min_reduction` of the remaining gap."""
    return any(e["joint"] == truth.joint and truth.feature in e["features"]
               and e["reduction"] >= min_reduction for e in entries)


def unexplained(report: dict) -> dict:
    """The `"unexplained"` part of a diagnosis report; a clear error when it is missing."""
    if "unexplained" not in report:
        raise KeyError("the diagnosis report has no 'unexplained' entry (is the discovery of "
                       "issue 14 in this checkout?); its keys are " + ", ".join(sorted(report)))
    out = report["unexplained"]
    for key in ("gap_share", "discovered"):
        if key not in out:
            raise KeyError(f"the diagnosis's 'unexplained' lacks {key!r}; it has {sorted(out)}")
    return out


def run_outside(effect, seed, kind, library=None) -> dict:
    """One discovery case: `effect` an outside effect (or None), else `library` a built-in
    effect at its reference magnitude (a null case, like `effect` None)."""
    if effect:
        data = outside.outside_data(effect, seed=seed, input=kind)
    else:
        data = withheld({library: REFERENCE_MAGNITUDE[library]} if library else None,
                        seed=seed, kind=kind)
    out = {"mode": "outside", "effect": effect, "library": library, "seed": seed,
           "input": kind}
    t0 = time.perf_counter()
    try:
        d = diagnose(data)
        out["verdict"] = d.verdict
        found = unexplained(d.to_json())
        out["gap_share"] = found["gap_share"]
        out["discovered"] = found["discovered"]
        if effect:
            out["correct"] = is_discovered(found["discovered"], OUTSIDE_TRUTH[effect])
        else:
            out["correct"] = found["discovered"] == []
            out["verdict_correct"] = d.verdict == ([library] if library else [])
    except Exception as e:  # a failed case is reported, not hidden
        out["error"] = f"{type(e).__name__}: {e}"
        out["correct"] = False
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main_outside(args, emit):
    seeds = range(2) if args.quick else range(6)
    null_seeds = range(4) if args.quick else range(10)
    effects = args.effects.split(",") if args.effects else list(outside.OUTSIDE_MAGNITUDE)
    unknown = sorted(set(effects) - set(outside.OUTSIDE_MAGNITUDE))
    if unknown:
        raise SystemExit(f"--effects: {unknown} are not outside effects; they are "
                         f"{sorted(outside.OUTSIDE_MAGNITUDE)}.")
    results = []
    # Inputs alternate with the seed over the effect's inputs (`outside.BENCH_INPUTS`: half
    # swing, half multisine, except where the swing input cannot show the effect).
    cases = [(e, 200 + s, outside.BENCH_INPUTS[e][s % len(outside.BENCH_INPUTS[e])], None)
             for e in effects for s in seeds]
    cases += [(None, 300 + s, INPUTS[s % 2], None) for s in null_seeds]
    cases += [(None, 400 + s, INPUTS[s % 2], args.library_null) for s in null_seeds]
    for case in cases:
        r = run_outside(*case)
        results.append(r)
        emit(r)
    summary = {"summary": True, "mode": "outside", "date": time.strftime("%Y-%m-%d"),
               "machine": f"{platform.machine()}, {os.cpu_count()} cores",
               "compilation_cache": CACHE, "kept_programs": PROGRAMS,
               "seeds_per_effect": len(seeds), "null_seeds": len(null_seeds),
               "errors": sum("error" in r for r in results)}
    per = {}
    for effect in effects:
        rs = [r for r in results if r["effect"] == effect]
        per[effect] = {"discovered": f"{sum(r['correct'] for r in rs)}/{len(rs)}",
                       "rate": float(np.mean([r["correct"] for r in rs])),
                       "magnitude": outside.OUTSIDE_MAGNITUDE[effect]}
    summary["effects"] = per
    for key, lib in (("null_nothing", None), ("null_library", args.library_null)):
        rs = [r for r in results if r["effect"] is None and r["library"] == lib]
        summary[key] = {"library": lib, "empty": f"{sum(r['correct'] for r in rs)}/{len(rs)}",
                        "verdict_correct": f"{sum(bool(r.get('verdict_correct')) for r in rs)}"
                                           f"/{len(rs)}"}
    secs = [r["seconds"] for r in results]
    summary["median_seconds"], summary["max_seconds"] = float(np.median(secs)), max(secs)
    summary["first_run_seconds"] = {}
    for programs in ("on", "off"):
        r = new_process(cases[0], programs)
        emit(r)
        summary["first_run_seconds"][programs] = r.get("seconds")
    emit(summary)


def new_process(case, programs: str) -> dict:
    """One `run_outside` case in a new process, the kept programs `programs` ("on"/"off")."""
    effect, seed, kind, library = case
    env = dict(os.environ, SYSID_JAX_PROGRAMS=programs)
    spec = json.dumps([effect, seed, kind, library])
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, __file__, "--case", spec], capture_output=True,
                       text=True, env=env, timeout=1800)
    wall = round(time.perf_counter() - t0, 1)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    if r.returncode != 0 or not lines:
        out = {"error": f"exit {r.returncode}: {r.stderr.strip()[-500:]}"}
    else:
        out = json.loads(lines[-1])
    out.update({"mode": "first_run", "programs": programs, "process_seconds": wall})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds per case, 5 per kind for FP")
    ap.add_argument("--out", type=Path, default=None, help="also append the JSON lines here")
    ap.add_argument("--effects", default=None, help="comma-separated subset")
    ap.add_argument("--scales", default=None,
                    help="comma-separated magnitudes relative to the reference (default "
                    "0.5,1,2; --quick: 0.5,1)")
    ap.add_argument("--outside", action="store_true",
                    help="the discovery benchmark: effects outside the library, and nulls")
    ap.add_argument("--library-null", default="coulomb_arm",
                    help="--outside: the library effect of the second null (default "
                    "coulomb_arm)")
    ap.add_argument("--table", type=Path, default=None,
                    help="print the Markdown table of an --outside results file and stop")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # for `new_process`
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(run_outside(*json.loads(args.case))), flush=True)
        return
    if args.table:
        import table

        table.outside(args.table)
        return
    if args.library_null not in REFERENCE_MAGNITUDE:
        raise SystemExit(f"--library-null: {args.library_null!r} is not a library effect; "
                         f"they are {sorted(REFERENCE_MAGNITUDE)}.")
    sink = open(args.out, "a") if args.out else None

    def emit(obj):
        line = json.dumps(obj)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")
            sink.flush()

    if args.outside:
        return main_outside(args, emit)
    seeds = range(2) if args.quick else range(5)
    fp_seeds = range(5) if args.quick else range(10)
    effects = args.effects.split(",") if args.effects else list(REFERENCE_MAGNITUDE)
    scales = (tuple(float(x) for x in args.scales.split(",")) if args.scales
              else (0.5, 1.0) if args.quick else (0.5, 1.0, 2.0))
    results = []
    for kind in ("swing", "multisine"):
        for seed in fp_seeds:
            r = run(None, 0.0, 100 + seed, kind)
            results.append(r)
            emit(r)
    for effect in effects:
        for scale in scales:
            for seed in seeds:
                r = run(effect, scale, seed, "swing")
                results.append(r)
                emit(r)
    summary = {"summary": True, "date": time.strftime("%Y-%m-%d"),
               "machine": f"{platform.machine()}, {os.cpu_count()} cores",
               "compilation_cache": CACHE, "kept_programs": PROGRAMS,
               "seeds_per_case": len(seeds)}
    fp = [r for r in results if r["effect"] is None]
    summary["false_positive_rate"] = float(np.mean([not r["correct"] for r in fp]))
    summary["empty_verdicts"] = f"{sum(r['correct'] for r in fp)}/{len(fp)}"
    per = {}
    for effect in effects:
        rates = {}
        for scale in scales:
            rs = [r for r in results if r["effect"] == effect and r["scale"] == scale]
            rates[scale] = float(np.mean([r["correct"] for r in rs]))
        ok = [s for s, rate in rates.items() if rate >= 0.8]
        per[effect] = {"detection_rate": rates,
                       "smallest_detected_80": (None if not ok else
                                                [m * min(ok) for m in REFERENCE_MAGNITUDE[effect]])}
    summary["effects"] = per
    summary["median_seconds"] = float(np.median([r["seconds"] for r in results]))
    emit(summary)


if __name__ == "__main__":
    main()
