"""Continuous inputs (Simulink-style data): the energy fit's worst relative parameter error, ours
against the lab's trapezoid on the same data, and the hold read from the data.

Cases (10 s at 1 kHz, `sj.simulate_input`: the input evaluated wherever the solver steps):

- exact velocities, the smooth swing (two sines, 4.5 V peak), and the swing through a +-4 V
  saturation;
- angles quantised to 2048 counts/rev (3 seeds): continuous read as continuous, the same input
  held and read as held, and continuous read as held;
- the hold share beta (`sj.detect_hold`) over 10 seeds, continuous and held.

Run: `python benchmarks/bench_continuous.py [--out FILE]` (about a minute); prints one JSON line
per case and a summary.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import warnings

import jax
import jax.numpy as jnp
import numpy as np


def smooth(t):
    return 3.0 * jnp.sin(2 * jnp.pi * 1.6 * t) + 1.5 * jnp.sin(2 * jnp.pi * 0.23 * t + 1.0)


def saturated(t):
    raw = 6.0 * jnp.sin(2 * jnp.pi * 1.6 * t) + 3.0 * jnp.sin(2 * jnp.pi * 0.23 * t + 1.0)
    return jnp.clip(raw, -4.0, 4.0)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="also append the JSON lines here")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import sysid_jax as sj

    warnings.simplefilter("ignore")
    params = sj.qube_servo2()
    truth = np.asarray(params.to_vector())
    t = np.arange(10001) / 1000.0
    step = 2 * np.pi / 2048

    def worst(fit):
        return float(np.max(np.abs(np.asarray(fit.theta) - truth) / truth))

    out = []
    plants = {name: sj.simulate_input(params, t, u) for name, u in
              (("smooth", smooth), ("saturated", saturated))}
    for name, tr in plants.items():
        out.append({"case": f"exact velocities, {name}", "ours": worst(sj.fit_energy(tr)),
                    "lab_trapezoid": worst(sj.fit_energy(tr, quadrature="trapezoid"))})
    tr = plants["saturated"]
    held = sj.simulate(params, t, np.asarray(tr.v), hold="zoh")
    rows = {"continuous": [], "held": [], "continuous read as held": []}
    for seed in range(3):
        rng = np.random.default_rng(seed)
        q = sj.quantise(tr.q, step, offset=rng.uniform(0, step, 2))
        qh = sj.quantise(held.q, step, offset=rng.uniform(0, step, 2))
        rows["continuous"].append(worst(sj.fit_energy(sj.Trajectory(t, q, tr.v,
                                                                     hold="continuous"))))
        rows["held"].append(worst(sj.fit_energy(sj.Trajectory(t, qh, held.v, hold="zoh"))))
        rows["continuous read as held"].append(worst(sj.fit_energy(sj.Trajectory(t, q, tr.v))))
    for name, errs in rows.items():
        out.append({"case": f"2048 counts/rev, {name}", "ours_range": [min(errs), max(errs)]})
    betas = {"continuous": [], "held": []}
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        for name, src in (("continuous", tr), ("held", held)):
            q = sj.quantise(src.q, step, offset=rng.uniform(0, step, 2))
            betas[name].append(sj.detect_hold(sj.Trajectory(t, q, src.v)).beta)
    for name, b in betas.items():
        out.append({"case": f"hold share beta, {name} (10 seeds)", "beta_range": [min(b), max(b)],
                    "read_as_continuous": sum(x > 0.5 for x in b)})
    out.append({"summary": True, "date": datetime.date.today().isoformat(),
                "machine": f"{platform.machine()}, {jax.local_device_count()} device(s)"})
    for row in out:
        line = json.dumps(row)
        print(line)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(line + "\n")
    return out


if __name__ == "__main__":
    main()
