"""Diagnose the sim-to-real gap of the home-built Furuta pendulum (shared real logs).

Data: the macstepien sine responses (../shared/data/furuta_macstepien): 1 V and 4 V for
fitting, 2 V held out (`diagnose` holds out every third experiment). The nominal model is
fitted by multiple shooting on angles only; every candidate effect is tried and kept only if
it shrinks the held-out 0.2 s-ahead prediction error beyond chance.

Run: `python examples/diagnose_real_logs.py [--out-dir DIR]` (about two minutes on 2 cores);
writes report.json and diagnosis.png, prints the verdict.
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
    from sysid_jax import diagnose, diagnosis_figure, load_macstepien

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
        print(f"  {e['name']:17s} reduction {100 * e['reduction']:6.1f} %   "
              f"z {e['evidence']['z']:6.1f}   {'selected' if e['selected'] else ''}")
    for line in diag.where["strongest_regions"][:4]:
        print("  where:", line)
    final = diag.final
    print(f"final model: delay {1e3 * final['delay']:.2f} ms, effects {final['effects'] or 'none'}")
    # The report is complete whatever the verdict, and the figure was drawn.
    assert {e["name"] for e in diag.effects} >= {"coulomb_arm", "input_delay", "deadzone"}
    assert (out_dir / "diagnosis.png").stat().st_size > 10_000
    assert diag.nominal["converged"], "the nominal fit on the real logs did not converge"
    # The nominal model has neither delay nor effects; the final one holds what was selected.
    assert diag.nominal["delay"] == 0.0 and diag.nominal["effects"] == {}
    assert ("input_delay" in diag.verdict) == (diag.final["delay"] != 0.0)
    assert set(diag.final["effects"]) <= set(diag.verdict)
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default="diagnose_real_logs", type=Path)
    main(parser.parse_args().out_dir)
