"""The lab's Simulink check, end to end: a continuous plant, the swing input through a saturation
block, logged at 1 kHz to a .mat file shaped like Simulink's To Workspace output, read and
fitted by the command line.

The plant is integrated with the input evaluated wherever the solver steps
(`sysid_jax.simulate_input`, as a Simulink model integrates its blocks), so the logged input is
*continuous*: neither held nor linear between the samples. The file has two "Structure With
Time" variables, `q` (the two angles, radians) and `v` (the voltage), and `tout`, as two To
Workspace blocks and the model's time save them; it states no hold, so the command line reads
the hold from the data and says so.

The lab's figure of merit is the parameters to 4 significant figures (their trapezoid rule met
it: error < 0.01 %). Printed beside ours, on the same file:

- with the exact velocities Simulink logs (`w` in the file), and
- from angles quantised to 2048 counts/rev (the real encoders), velocities estimated.

Run: `python examples/simulink_style.py [--out-dir DIR]` (about 30 s).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from pathlib import Path

import jax
import numpy as np


def swing_through_saturation(t, limit: float = 4.0):
    """The lab's input: two sines (6 V at 1.6 Hz, 3 V at 0.23 Hz) through a +-4 V
    saturation block, as a JAX function of time."""
    import jax.numpy as jnp

    raw = 6.0 * jnp.sin(2 * jnp.pi * 1.6 * t) + 3.0 * jnp.sin(2 * jnp.pi * 0.23 * t + 1.0)
    return jnp.clip(raw, -limit, limit)


def saturation_corners(seconds: float, limit: float = 4.0) -> np.ndarray:
    """The times where the unsaturated swing crosses +-limit (the saturation's corners), for
    the solver to step onto (Simulink's zero-crossing detection does the same)."""
    from scipy.optimize import brentq

    def raw(x):
        return 6.0 * np.sin(2 * np.pi * 1.6 * x) + 3.0 * np.sin(2 * np.pi * 0.23 * x + 1.0)

    grid = np.linspace(0.0, seconds, int(seconds * 20000) + 1)
    out = []
    for level in (limit, -limit):
        g = raw(grid) - level
        for i in np.nonzero(np.sign(g[:-1]) != np.sign(g[1:]))[0]:
            out.append(brentq(lambda x, level=level: raw(x) - level, grid[i], grid[i + 1],
                              xtol=1e-14))
    return np.sort(out)


def to_workspace(values: np.ndarray, block: str) -> dict:
    """One To Workspace block's "Structure With Time" signals field."""
    values = values if values.ndim == 2 else values[:, None]
    return {"values": values, "dimensions": values.shape[1], "label": "", "blockName": block}


def write_mat(path: Path, traj, velocities: bool) -> None:
    import scipy.io as sio

    t = np.asarray(traj.t)[:, None]
    data = {"q": {"time": t, "signals": to_workspace(np.asarray(traj.q), "furuta/To Workspace")},
            "v": {"time": t, "signals": to_workspace(np.asarray(traj.v), "furuta/To Workspace1")},
            "tout": t}
    if velocities:
        data["w"] = {"time": t, "signals": to_workspace(np.asarray(traj.qd),
                                                        "furuta/To Workspace2")}
    sio.savemat(path, data)


def cli_fit(path: Path, out: Path, *flags: str) -> tuple[dict, str]:
    """`sysid-jax fit FILE --json OUT` (the file's own angle convention stated): the JSON and
    what it printed on stderr."""
    from sysid_jax.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["fit", str(path), "--json", str(out), "--pendulum-zero", "up",
                     "--arm-sign", "1", "--pendulum-sign", "1", *flags])
    assert code == 0, err.getvalue()
    return json.loads(out.read_text()), err.getvalue()


def main(out_dir: str | Path = "simulink_style") -> dict:
    jax.config.update("jax_enable_x64", True)
    import sysid_jax as sj

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    truth_params = sj.qube_servo2()
    truth = np.asarray(truth_params.to_vector())
    t = np.arange(10001) / 1000.0
    plant = sj.simulate_input(truth_params, t, swing_through_saturation,
                              kinks=saturation_corners(10.0))
    exact, angles = out_dir / "simulink_exact.mat", out_dir / "simulink_angles.mat"
    write_mat(exact, plant, velocities=True)
    step = 2 * np.pi / 2048
    quantised = sj.Trajectory(plant.t, sj.quantise(plant.q, step, offset=np.array([0.3, 0.6]) *
                                                   step), plant.v, hold="continuous")
    write_mat(angles, quantised, velocities=False)

    results = {}
    for name, path, flags in (("exact velocities", exact, ["--columns", "qd=w"]),
                              ("angles, 2048 counts/rev", angles, [])):
        ours, said = cli_fit(path, out_dir / "ours.json", *flags)
        assert "hold continuous" in said, said  # read from the data: the file does not say
        # The lab's rule: the trapezoid over the same file (velocities as given).
        tr = sj.read_trajectory(path, pendulum_zero="up", hold="continuous",
                                columns={"qd": "w"} if flags else None,
                                use_velocities=bool(flags))
        lab_fit = sj.fit_energy(tr, quadrature="trapezoid")
        theta_ours = np.array([ours["params"][n] for n in sj.PARAM_NAMES])
        theta_lab = np.asarray(lab_fit.theta)
        results[name] = {"ours": theta_ours, "lab": theta_lab,
                         "err_ours": np.abs(theta_ours - truth) / truth,
                         "err_lab": np.abs(theta_lab - truth) / truth, "said": said.strip()}

    print("Simulink-style .mat (continuous plant, swing through a +-4 V saturation, 10 s at "
          "1 kHz), fitted by `sysid-jax fit`:")
    for name, r in results.items():
        print(f"\n{name}: {r['said'].splitlines()[0].split(': ', 1)[1]}")
        print(f"  {'':16s} {'truth':>10s} {'lab (trapezoid)':>16s} {'ours':>10s}   "
              f"{'lab error':>10s} {'our error':>10s}")
        for i, n in enumerate(sj.PARAM_NAMES):
            print(f"  {n:16s} {truth[i]:10.4g} {r['lab'][i]:16.4g} {r['ours'][i]:10.4g}   "
                  f"{100 * r['err_lab'][i]:9.2g}% {100 * r['err_ours'][i]:9.2g}%")
        print(f"  worst: lab {100 * r['err_lab'].max():.2g} %, ours "
              f"{100 * r['err_ours'].max():.2g} %")
    # Acceptance of the issue "Simulink-style data": exact velocities through the saturation
    # block within 1e-6; angles only as good as a held input (0.2 %).
    assert results["exact velocities"]["err_ours"].max() <= 1e-6, results
    assert results["angles, 2048 counts/rev"]["err_ours"].max() <= 2e-3, results
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default="simulink_style", type=Path)
    main(parser.parse_args().out_dir)
