"""Diagnosis benchmark: detection rate against effect magnitude, false-positive rate, run time.

For each effect of the library, data with that effect withheld (`withheld.py`: 10 s at 1 kHz,
2048 counts/rev, angles only) at magnitudes 0.5x, 1x and 2x its reference magnitude (the one
that makes the nominal model's held-out k-step error about 2.5x the true model's; `--quick`
drops 2x), several
seeds (encoder offset and input). A run *detects* the effect when the verdict is exactly that
effect. With nothing withheld, over seeds and two input kinds, the verdict should be empty.

One JSON line per diagnosis, then a summary per effect (smallest magnitude detected in at least
80 % of the seeds) and overall (false-positive rate, median run time).

    python benchmarks/bench_diagnose.py [--quick] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from sysid_jax import REFERENCE_MAGNITUDE  # noqa: E402
from sysid_jax import withheld_data as withheld  # noqa: E402
from sysid_jax._judge.diagnose import diagnose  # noqa: E402


def run(effect, scale, seed, kind) -> dict:
    data = withheld({effect: REFERENCE_MAGNITUDE[effect]} if effect else None, seed=seed,
                    kind=kind, scale=scale)
    t0 = time.perf_counter()
    try:
        d = diagnose(data)
        out = {"verdict": d.verdict, "groups": d.groups,
               "reduction": d.final["reduction"],
               "best": d.effects[0]["name"], "best_z": d.effects[0]["evidence"]["z"]}
    except Exception as e:  # a failed case is reported, not hidden
        out = {"error": f"{type(e).__name__}: {e}"}
    out.update({"effect": effect, "scale": scale, "seed": seed, "input": kind,
                "seconds": round(time.perf_counter() - t0, 1)})
    out["correct"] = out.get("verdict") == ([effect] if effect else [])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds per case, 5 per kind for FP")
    ap.add_argument("--out", type=Path, default=None, help="also append the JSON lines here")
    ap.add_argument("--effects", default=None, help="comma-separated subset")
    ap.add_argument("--scales", default=None,
                    help="comma-separated magnitudes relative to the reference (default "
                    "0.5,1,2; --quick: 0.5,1)")
    args = ap.parse_args(argv)
    seeds = range(2) if args.quick else range(5)
    fp_seeds = range(5) if args.quick else range(10)
    effects = args.effects.split(",") if args.effects else list(REFERENCE_MAGNITUDE)
    scales = (tuple(float(x) for x in args.scales.split(",")) if args.scales
              else (0.5, 1.0) if args.quick else (0.5, 1.0, 2.0))
    sink = open(args.out, "a") if args.out else None

    def emit(obj):
        line = json.dumps(obj)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")
            sink.flush()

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
