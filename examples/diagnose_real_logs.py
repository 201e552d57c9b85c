"""Diagnose the sim-to-real gap of the home-built Furuta pendulum (shared real logs).

Data: the macstepien sine responses (../shared/data/furuta_macstepien): 1 V and 4 V for
fitting, 2 V held out (`diagnose` holds out every third experiment). The nominal model is
fitted by multiple shooting on angles only; every candidate effect is tried and kept only if
it shrinks the held-out 0.2 s-ahead prediction error beyond chance.

Run: `python examples/diagnose_real_logs.py [--out-dir DIR]` (about two minutes on 2 cores);
writes report.json and diagnosis.png, prints the verdict and what it leaves unexplained
(the share of the gap, and the residual torques discovered beyond the candidate effects).
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import jax

LOGS = ("hardware_sin_response_1V_1s", "hardware_sin_response_4V_1s",
        "hardware_sin_response_2V_1s")


def main(out_dir: str | Path = "diagnose_real_logs") -> dict:
    jax.config.update("jax_enable_x64", True)
    from sysid_jax import diagnose, diagnosis_figure
    from sysid_jax.datasets import load_macstepien

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # these logs are complete (no missing first command)
        data = [load_macstepien(name) for name in LOGS]
    diag = diagnose(data, progress=print)
    report = {"logs": list(LOGS), **diag.to_json()}
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    diagnosis_figure(diag, out_dir / "diagnosis.png", title="macstepien sine responses")
    print(f"\nverdict: {diag.verdict}\n{diag.conclusion}")
    for e in diag.effects:
        ev = e["evidence"]
        if not ev["refitted"]:  # screened out: its score at the fit only
            print(f"  {e['name']:17s} score {ev['score']:8.0f}   (not refitted)")
            continue
        print(f"  {e['name']:17s} score {ev['score']:8.0f}   reduction "
              f"{100 * e['reduction']:6.1f} %   z {ev['z']:6.1f}   "
              f"{'selected' if e['selected'] else ''}")
    for line in diag.where["strongest_regions"][:4]:
        print("  where:", line)
    final = diag.final
    print(f"final model: delay {1e3 * final['delay']:.2f} ms, effects {final['effects'] or 'none'}")
    # What no candidate explains: the share of the gap left, and the residual torques found.
    left = diag.unexplained
    print(f"unexplained: {100 * left['gap_share']:.0f} % of the nominal held-out gap "
          "(above the noise floor)")
    if not left["searched"]:
        print("  the remaining gap is within noise (not searched)")
    elif not left["discovered"]:
        print(f"  nothing significant left ({len(left['tried'])} tried)")
        for t in left["tried"]:
            print(f"    tried {t['joint']}: {t['description']}: reduction "
                  f"{100 * t['reduction']:.0f} %, z {t['z']:.1f}")
    for d in left["discovered"]:
        print(f"  {d['joint']:8s} {d['description']}: removes {100 * d['reduction']:.0f} % of "
              f"the remaining gap (depends on {', '.join(d['features'])})")
        for term in d["terms"]:
            std = "" if term["std"] is None else f" +- {term['std']:.3g}"
            print(f"           {term['name']:20s} {term['coefficient']:+.3g}{std}")
    # The report is complete whatever the verdict, and the figure was drawn.
    assert {e["name"] for e in diag.effects} >= {"coulomb_arm", "input_delay", "deadzone"}
    assert (out_dir / "diagnosis.png").stat().st_size > 10_000
    assert diag.nominal["converged"], "the nominal fit on the real logs did not converge"
    # The nominal model has neither delay nor effects; the final one holds what was selected.
    assert diag.nominal["delay"] == 0.0 and diag.nominal["effects"] == {}
    assert ("input_delay" in diag.verdict) == (diag.final["delay"] != 0.0)
    assert set(diag.final["effects"]) <= set(diag.verdict)
    # The unexplained part is reported (issue 14): a share of the gap, and on these logs, where
    # the candidates leave most of it, a search of the residual torque.
    assert "unexplained" in report and 0.0 <= left["gap_share"] <= 1.0
    assert left["searched"] or not left["discovered"]
    for d in left["discovered"]:
        assert d["joint"] in ("arm", "pendulum") and d["terms"], d
        assert set(d["features"]) <= {"q1", "q2", "q1d", "q2d", "v"}, d
        assert 0.0 < d["reduction"] <= 1.0, d
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default="diagnose_real_logs", type=Path)
    main(parser.parse_args().out_dir)
