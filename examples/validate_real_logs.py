"""Identify the home-built Furuta pendulum from two real logs and validate on a third.

Data: the shared macstepien logs (../shared/data/furuta_macstepien, loaded with
`sysid_jax.datasets.load_macstepien`): sine responses at 1 V and 4 V for fitting, the 2 V sine
response held out. Both estimators are fitted (the energy regressor, then multiple shooting
from it) and each is judged on the held-out log: fit % of the free run and of the 0.2 s-ahead
prediction (MATLAB `compare`), and the residual tests of MATLAB `resid` (99 % band, lags +-25).
The figure overlays measured, simulated and predicted angles with the residuals beneath.

Run: `python examples/validate_real_logs.py [--out-dir DIR]`; the test suite runs `main`.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import jax

FIT_LOGS = ("hardware_sin_response_1V_1s", "hardware_sin_response_4V_1s")
HELD_OUT = "hardware_sin_response_2V_1s"


def main(out_dir: str | Path = "validate_real_logs") -> dict:
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from sysid_jax import (
        MultipleShooting,
        fit_energy,
        fit_shooting,
        validate,
        validation_figure,
    )
    from sysid_jax.datasets import load_macstepien

    out_dir = Path(out_dir)
    with warnings.catch_warnings():
        # The loader warns about logs whose first command is missing; these ones are complete.
        warnings.simplefilter("ignore")
        fitting = [load_macstepien(name) for name in FIT_LOGS]
        held_out = load_macstepien(HELD_OUT)

    # The energy fit of these logs is not physical (a negative pendulum damping: the arm's
    # friction, unmodelled, is absorbed there). Kept, labelled, as the shooting fit's start and
    # as the comparison it is.
    energy = fit_energy(fitting, allow_unphysical=True)
    shooting = fit_shooting(fitting, energy, solver=MultipleShooting(throw=False))
    report = {"fitted_on": list(FIT_LOGS), "validated_on": HELD_OUT,
              "shooting_converged": shooting.converged, "shooting_message": shooting.message,
              "energy": energy.params.as_dict(), "energy_physical": energy.physical,
              "shooting": shooting.params.as_dict(), "shooting_physical": shooting.physical,
              "shooting_delay_s": float(shooting.model.delay),
              "shooting_effects": shooting.model.effect_values()}
    vals = {}
    for name, model in (("energy", energy), ("shooting", shooting)):
        val = validate(model, held_out)
        vals[name] = val
        report[f"validation_{name}"] = val.to_json()
        validation_figure(val, out_dir / f"validation_{name}.png",
                          title=f"{name} fit on {', '.join(FIT_LOGS)}; held out: {HELD_OUT}")
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")

    s, e = vals["shooting"], vals["energy"]
    print(f"shooting: {shooting.n_steps} LM steps, {shooting.message}")
    for name, val in vals.items():
        print(f"{name:9s} held-out fit %  free run {val.fit_simulation.round(1)}  "
              f"{val.horizon:.3g} s ahead {val.fit_prediction.round(1)}  "
              f"white {val.white}  independent of input {val.independent}")
    # What this data shows (measured on these logs; see report.json):
    assert shooting.converged, shooting.message
    # The shooting model predicts the held-out log 0.2 s ahead well on both joints ...
    assert np.all(s.fit_prediction > 85.0), s.fit_prediction
    # ... and better than the energy regressor on the pendulum, whose velocities are
    # differentiated from the encoder angles (measured: 92.8 % against 85.9 % 0.2 s ahead, and
    # 78.7 % against 25.8 % in free run).
    assert s.fit_prediction[1] > e.fit_prediction[1] + 3.0
    assert s.fit_simulation[1] > e.fit_simulation[1] + 20.0
    # The residual tests still reject the model (it lacks friction and the drive's dynamics):
    # they detect a bad model, they do not say what is missing.
    assert not np.all(s.white) and not np.all(s.independent)
    for name in ("energy", "shooting"):
        assert (out_dir / f"validation_{name}.png").stat().st_size > 10_000
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default="validate_real_logs", type=Path)
    main(parser.parse_args().out_dir)
