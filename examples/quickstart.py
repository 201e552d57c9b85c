"""Quickstart: simulate a rig, record it like an encoder would, identify it, save the result.

    python examples/quickstart.py [--out-dir DIR]

Ends in assertions, and runs in the test suite.
"""

import argparse
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the estimators' accuracy is quoted in float64

import numpy as np  # noqa: E402

import sysid_jax as sj  # noqa: E402


def main(out_dir: Path) -> dict:
    # 1. A QUBE-Servo 2-like rig driven by a saturated swinging input for 10 s at 1 kHz.
    true = sj.qube_servo2()
    t = np.arange(10_001) * 1e-3
    traj = sj.simulate(true, t, sj.excitation.swing(t))

    # 2. What a rig records: angles from 2048 counts/rev encoders, no velocities, pendulum
    #    angle zero hanging down (as on the QUBE), written to a CSV file.
    step = 2 * np.pi / 2048
    down = traj.in_convention(sj.Convention("down"))
    recorded = sj.Trajectory(down.t, sj.quantise(down.q, step), down.v,
                             convention=down.convention)
    path = sj.write_trajectory(out_dir / "run.csv", recorded)

    # 3. Load and identify. Velocities are estimated (Savitzky-Golay) since the file has none;
    #    the parameters come back in the lab convention (pendulum zero upright).
    data = sj.read_trajectory(path)
    fit = sj.fit_energy(data)
    print(fit)  # each parameter with its standard deviation
    est = fit.params.as_dict()
    errors = {k: est[k] / v - 1 for k, v in true.as_dict().items()}
    for name, err in errors.items():
        print(f"{name:17s} rel. error {err:+.2e}")
    print("condition number", float(fit.solution.condition_number))

    # 4. Save it with the library's writer, and read the model back (also what
    #    `sysid-jax validate --params` and `sysid-jax export` read).
    sj.write_fit(out_dir / "fit.json", fit)
    again = sj.read_fit(out_dir / "fit.json")
    assert again.params.as_dict() == est
    return errors


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out-dir", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out_dir or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        errors = main(out)
    # Foundation acceptance: 0.2 % on 2048 counts/rev, 1 kHz, no velocities.
    assert max(abs(e) for e in errors.values()) < 2e-3, errors
    print("ok")
