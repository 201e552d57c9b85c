"""Render the README's benchmark tables (Markdown) from the JSON lines the scripts wrote.

    python benchmarks/table.py fits benchmarks/results/bench_fits_full.jsonl
    python benchmarks/table.py energy benchmarks/results/bench_energy.jsonl
    python benchmarks/table.py diagnose benchmarks/results/diagnose_quick.jsonl
    python benchmarks/table.py outside benchmarks/results/diagnose_outside.jsonl
    python benchmarks/table.py design benchmarks/results/design.jsonl
"""

from __future__ import annotations

import json
import sys


def rows(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def fits(path):
    print("| data | method | worst rel. error | held-out 0.2 s fit % (arm, pend.) | "
          "steady s | compile s | converged |")
    print("|---|---|---|---|---|---|---|")
    for r in rows(path):
        if "method" not in r:
            continue
        fit = r.get("heldout_kstep_fit_percent") or ["", ""]
        print(f"| {r['data']} | {r['method']} | {r['worst_rel_error']:.2g} | "
              f"{fit[0]}, {fit[1]} | {r['steady_s']:.3g} | {r.get('compile_s', 0):.3g} | "
              f"{'' if 'converged' not in r else ('yes' if r['converged'] else 'no')} |")


def energy(path):
    print("| batch B x 10,000 samples | rows every | JAX steady s | compile s | NumPy loop s | "
          "speed-up (quartiles) | JAX worst rel. err | NumPy (seed) worst rel. err |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows(path):
        if r.get("summary"):
            print(f"\nMeasured {r['date']} on {r['machine']}, JAX {r['jax']}.")
            continue
        print(f"| {r['batch']} | {r['stride']} | {r['jax_steady_s']:.3g} | "
              f"{r['jax_compile_s']:.2g} | {r['numpy_loop_s']:.3g} | "
              f"{r['speedup_vs_numpy']:.1f}x ({r['speedup_quartiles'][0]:.1f}-"
              f"{r['speedup_quartiles'][1]:.1f}) | {r['jax_worst_rel_err']:.1e} | "
              f"{r['numpy_worst_rel_err']:.1e} |")


def diagnose(path):
    data = rows(path)
    summary = next((r for r in data if r.get("summary")), None)
    runs = [r for r in data if not r.get("summary")]
    fp = [r for r in runs if r["effect"] is None]
    print(f"Nothing withheld: {sum(r['correct'] for r in fp)} of {len(fp)} verdicts empty "
          f"({', '.join(sorted({r['input'] for r in fp}))} inputs).\n")
    scales = sorted({r["scale"] for r in runs if r["effect"]})
    print("| effect | reference magnitude | " + " | ".join(
        f"detected at {s:g}x" for s in scales) + " | smallest detected in 80 % |")
    print("|---|---|" + "---|" * len(scales) + "---|")
    from sysid_jax.datasets import REFERENCE_MAGNITUDE

    for effect in REFERENCE_MAGNITUDE:
        rs = [r for r in runs if r["effect"] == effect]
        if not rs:
            continue
        cells, first = [], None
        for s in scales:
            sel = [r for r in rs if r["scale"] == s]
            ok = sum(r["correct"] for r in sel)
            cells.append(f"{ok}/{len(sel)}")
            if first is None and sel and ok / len(sel) >= 0.8:
                first = s
        mag = REFERENCE_MAGNITUDE[effect]
        print(f"| {effect} | {mag[0]:g} | " + " | ".join(cells) + " | "
              + (f"{first * mag[0]:g}" if first is not None else "not reached") + " |")
    with_key = [r for r in runs if "discovered" in r]
    if with_key:
        print(f"\nThe dictionary search (issue 14) discovered nothing in "
              f"{sum(not r['discovered'] for r in with_key)} of {len(with_key)} of these runs "
              "(every one has a library effect or nothing withheld).")
    secs = sorted(r["seconds"] for r in runs)
    print(f"\nRun time per diagnosis (10 s, 1 kHz): median {secs[len(secs) // 2]:.0f} s, "
          f"max {secs[-1]:.0f} s" + (f"; measured {summary['date']} on {summary['machine']}."
                                     if summary else "."))


def outside(path):
    """The discovery benchmark (`bench_diagnose.py --outside`): per outside effect, how often
    it was discovered (right joint, its variable among the features, reduction >= 0.5), per
    input; then the nulls (how often nothing was discovered)."""
    from outside import OUTSIDE_MAGNITUDE, TRUTH

    data = rows(path)
    summary = next((r for r in data if r.get("summary") and r.get("mode") == "outside"), None)
    runs = [r for r in data if r.get("mode") == "outside" and not r.get("summary")]
    inputs = sorted({r["input"] for r in runs}, reverse=True)  # swing, multisine

    def cell(sel):
        return f"{sum(r['correct'] for r in sel)}/{len(sel)}" if sel else "-"

    print("| effect | joint, variable | magnitude | " + " | ".join(
        f"discovered ({k})" for k in inputs) + " | all | median best reduction | errors |")
    print("|---|---|---|" + "---|" * len(inputs) + "---|---|---|")
    for effect, truth in TRUTH.items():
        rs = [r for r in runs if r["effect"] == effect]
        if not rs:
            continue
        best = [max([e["reduction"] for e in r.get("discovered", []) if e["joint"] == truth.joint]
                    or [0.0]) for r in rs if "error" not in r]
        med = f"{sorted(best)[len(best) // 2]:.2f}" if best else "-"
        print(f"| {effect} | {truth.joint}, {truth.feature} | {OUTSIDE_MAGNITUDE[effect]:g} | "
              + " | ".join(cell([r for r in rs if r["input"] == k]) for k in inputs)
              + f" | {cell(rs)} | {med} | {sum('error' in r for r in rs)} |")
    for lib in sorted({r["library"] or "" for r in runs if r["effect"] is None}):
        rs = [r for r in runs if r["effect"] is None and (r["library"] or "") == lib]
        name = f"null: {lib} (library)" if lib else "null: nothing withheld"
        print(f"| {name} | - | - | " + " | ".join(
            cell([r for r in rs if r["input"] == k]) for k in inputs)
            + f" | {cell(rs)} (nothing discovered) | - | {sum('error' in r for r in rs)} |")
    secs = sorted(r["seconds"] for r in runs)
    if secs:
        print(f"\nRun time per diagnosis (10 s, 1 kHz): median {secs[len(secs) // 2]:.0f} s, "
              f"max {secs[-1]:.0f} s" + (f"; measured {summary['date']} on "
                                         f"{summary['machine']}." if summary else "."))
    for r in (r for r in data if r.get("mode") == "first_run"):
        how = ("its programs kept from earlier runs" if r["programs"] == "on"
               else "tracing every program (`SYSID_JAX_PROGRAMS=off`)")
        took = f"{r['seconds']:.0f} s" if "seconds" in r and "error" not in r else r.get("error")
        print(f"The first case in a new process, {how}: {took}.")


def design(path):
    """The designed input against the standard signals (`bench_design.py`): worst relative
    std of the six parameters, predicted and measured, per fit; and the separation counts."""
    rs = rows(path)
    print("| input | arm max rad | pendulum max swing rad | energy fit: predicted | measured | "
          "single shooting: predicted | measured | multiple shooting: measured |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rs:
        if r.get("part") != "mc":
            continue
        mc = r["mc"]
        print(f"| {r['input']} | {r['arm_max']:.2f} | {r['pendulum_max_swing']:.2f} | "
              f"{max(r['predicted_energy']):.2g} | {mc['energy']['worst']:.2g} | "
              f"{max(r['predicted_trajectory']):.2g} | {mc['single shooting']['worst']:.2g} | "
              f"{mc['multiple shooting']['worst']:.2g} |")
    sep = [r for r in rs if r.get("part") == "separate"]
    if sep:
        print()
        print("| input | effect in the data | named alone (not grouped) | predicted distance |")
        print("|---|---|---|---|")
        for r in sep:
            print(f"| {r['input']} | {r['effect']} | {r['named_alone']} / {r['seeds']} | "
                  f"{r['predicted_distance']:.0f} |")


if __name__ == "__main__":
    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    {"fits": fits, "energy": energy, "diagnose": diagnose,
     "outside": outside, "design": design}[sys.argv[1]](sys.argv[2])
