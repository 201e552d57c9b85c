"""Multiple shooting on every shared real log, and the effect the diagnosis recommends.

Data: the shared macstepien logs (../shared/data/furuta_macstepien): a home-built pendulum
(brushless gimbal motor on an ODrive), logged at about 500 Hz with jittered time stamps. Logs
whose first command is missing are loaded from their first logged command
(`load_macstepien(name, start="command")`, the loader's own advice).

1. `fit_shooting` (the nominal model, default start) on every log with a non-zero input. The
   staircase, the sines and the 0.575 V step must converge; the other steps are reported,
   not asserted: from their first logged command the arm already spins at a steady speed
   under a constant input, and the fit there either runs a parameter away or is refused
   (README, "Closed-loop and unstable records").
2. On the sine responses, as `examples/diagnose_real_logs.py` diagnoses them (1 V and 4 V
   fitted, 2 V held out): the nominal model against the model with the effect the diagnosis
   selects there (Coulomb friction on the arm, as `sysid-jax fit --method shooting --effects
   coulomb_arm` fits it), judged by the held-out 0.2 s-ahead fit % (MATLAB `compare`).

Run: `python examples/shooting_real_logs.py [--all]`; the suite runs part 2 by default and
part 1 with the slow checks (`pytest -m slow`).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import jax

FIT_LOGS = ("hardware_sin_response_1V_1s", "hardware_sin_response_4V_1s")
HELD_OUT = "hardware_sin_response_2V_1s"
MUST_CONVERGE = ("hardware_signal_response", "hardware_sin_response_1V_1s",
                 "hardware_sin_response_2V_1s", "hardware_sin_response_4V_1s",
                 "hardware_step_response_0575")
EFFECT = "coulomb_arm"  # what `diagnose` selects on these logs (README, diagnose_real_logs.py)


def every_log() -> list[dict]:
    """Part 1: the nominal shooting fit on every log with a non-zero input."""
    import numpy as np

    import sysid_jax as sj

    rows = []
    for name in sj.datasets.macstepien_logs():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # undetermined directions are reported below
            traj = sj.datasets.load_macstepien(name, start="command")
            if not np.any(np.asarray(traj.v) != 0):
                continue
            t0 = time.perf_counter()
            try:
                fit = sj.fit_shooting(traj, solver=sj.MultipleShooting(throw=False))
            except sj.exceptions.IdentifiabilityError as e:  # a constant first command
                rows.append({"log": name, "samples": traj.n_samples, "converged": False,
                             "steps": 0, "seconds": round(time.perf_counter() - t0, 1),
                             "undetermined": [], "message": str(e)})
                print(f"{name:36s} {traj.n_samples:6d} samples  refused: {e}", flush=True)
                continue
        rows.append({"log": name, "samples": traj.n_samples, "converged": fit.converged,
                     "steps": fit.n_steps, "seconds": round(time.perf_counter() - t0, 1),
                     "undetermined": list(fit.weak), "message": fit.message})
        print(f"{name:36s} {traj.n_samples:6d} samples  "
              f"{'converged' if fit.converged else 'FAILED':9s} {fit.n_steps:4d} steps "
              f"{rows[-1]['seconds']:6.1f} s  undetermined: {len(fit.weak)}", flush=True)
    return rows


def with_effect() -> dict:
    """Part 2: nominal against the recommended effect, on the held-out sine response."""
    import sysid_jax as sj

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitting = [sj.datasets.load_macstepien(n, start="command") for n in FIT_LOGS]
        held = sj.datasets.load_macstepien(HELD_OUT, start="command")
        lenient = sj.MultipleShooting(throw=False)
        nominal = sj.fit_shooting(fitting, solver=lenient)
        extended = sj.fit_shooting(fitting, effects=(EFFECT,), solver=lenient)
    out = {"fitted_on": list(FIT_LOGS), "held_out": HELD_OUT, "effect": EFFECT}
    for label, fit in (("nominal", nominal), ("with_" + EFFECT, extended)):
        val = sj.validate(fit, held)
        out[label] = {"converged": fit.converged, "params": fit.params.as_dict(),
                      "effects": fit.model.effect_values(),
                      "fit_prediction_percent": val.to_json()["fit_prediction_percent"]}
        pct = out[label]["fit_prediction_percent"]
        print(f"{label:18s} held-out 0.2 s-ahead fit %: arm {pct['arm']:.2f}, "
              f"pendulum {pct['pendulum']:.2f}  {fit.model.effect_values() or ''}")
    return out


def main(all_logs: bool = False) -> dict:
    jax.config.update("jax_enable_x64", True)
    report = {"with_effect": with_effect()}
    nominal = report["with_effect"]["nominal"]
    extended = report["with_effect"]["with_" + EFFECT]
    assert nominal["converged"] and extended["converged"], report
    # The effect acts on the arm: the arm's prediction improves, the pendulum's stays within
    # half a point (its 0.2 s-ahead fit % moves by 0.1-0.3 points between fits of these logs).
    got, base = extended["fit_prediction_percent"], nominal["fit_prediction_percent"]
    assert got["arm"] > base["arm"] + 1.0, report
    assert got["pendulum"] > base["pendulum"] - 0.5, report
    if all_logs:
        report["every_log"] = every_log()
        failed = [r["log"] for r in report["every_log"] if not r["converged"]]
        assert not set(failed) & set(MUST_CONVERGE), failed
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--all", action="store_true", help="also fit every log (part 1)")
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args()
    rep = main(args.all)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rep, f, indent=2)
