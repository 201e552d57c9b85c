"""Designed excitation against the standard signals, at equal duration, voltage limit and arm
range: the worst-parameter relative std predicted and measured by Monte Carlo refits, the
design time, and the Coulomb-friction / deadzone separation by the diagnosis.

Parts (`--part`, default all):

- `design`: `sj.design_excitation` for the QUBE-Servo 2 preset, 10 s at 1 kHz, 5 V, arm range
  1.5 rad: the default ("designed": criterion "worst" for both fits) and the D-optimal design for
  the shooting fit alone; wall time of each (the first in a fresh process: compilation
  included).
- `mc`: each input (the designs; the swing, multisine, chirp and PRBS, each scaled to the
  largest gain that keeps the arm within range in simulation, clipped at the voltage limit)
  is simulated from rest perturbed by up to 10 mrad, rounded to 2048 counts with random grid
  offsets (`--seeds` of them), and refitted by the energy fit (defaults) and by shooting
  (single shooting, `segment=None`, and the default multiple shooting). Reported: the sample
  std of each parameter over the refits, relative to its true value, and the prediction
  (`design.predict`: the trajectory fit under rounding, and the energy fit's linearisation).
- `separate`: the D-optimal design for the six parameters with coulomb_arm and deadzone in its
  criterion (the shooting fit's information: the diagnosis fits by shooting);
  data with one of the two at its reference size (`REFERENCE_MAGNITUDE`), `--separate-seeds`
  rounding seeds each, diagnosed with all built-in candidates; counted: verdicts naming the
  right one alone (not in a group with the other). Baseline: the best standard signal's data.

- `robust`: on a rig that is not the model (issue 29): a twin whose damping is 2.4x (arm) and
  17x (pendulum) the preset's. The standard inputs (multisines of several bands, chirps of
  several ranges, PRBS of several periods) each get the largest amplitude that keeps the twin's
  arm within range (bisection in simulation of the twin itself: a baseline tuned on the rig,
  stronger than any the user could play blind); the best is the baseline. Against it: the
  design from the preset with the model alone (nominal) and with the default spread
  (`Spread.box()`, robust), and the design from a pilot fit (a 10 s multisine recorded on the
  twin, energy fit, spread from its std; and again with the energy criterion for the pilot
  fit's own velocity estimator), and the ceiling: the design for the twin's own parameters
  and the energy fit alone. Each input is recorded on the twin with `--seeds` encoder grid
  offsets and start angles, 2048 counts/rev, and fitted by the energy
  fit with the velocity estimator `choose_velocity` picks on the first record (as
  `sysid-jax fit` does). Reported: the worst parameter's RMS relative error over the refits,
  and the energy fit's predicted scatter (`design.predict`, Savitzky-Golay linearisation).
  And on the preset itself: the robust design against the nominal design.

Run: `python benchmarks/bench_design.py [--part P] [--seeds 20] [--out FILE]` (about 40 min
for design, mc and separate on 2 cores, about 25 min for robust); one JSON line per case and a
summary line.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time
import warnings

import numpy as np

SECONDS, RATE, VOLTS, ARM = 10.0, 1000.0, 5.0, 1.5
STEP = 2 * np.pi / 2048


def standard_inputs(sj, t):
    """The standard signals' shapes (unit gain)."""
    return {
        "swing": sj.excitation.swing(t, amplitude=1.0, limit=np.inf),
        "multisine": sj.excitation.multisine(t, amplitude=1.0),
        "chirp": sj.excitation.chirp(t, amplitude=1.0),
        "prbs": sj.excitation.prbs(t, amplitude=1.0),
    }


def _largest(ok, hi, iters):
    """The largest gain in [0, `hi`) that `ok` accepts, by `iters` bisections from 0."""
    lo = 0.0
    for _ in range(iters):
        g = 0.5 * (lo + hi)
        lo, hi = (g, hi) if ok(g) else (lo, g)
    return lo


def scaled(sj, t, base, limits, iters=14):
    """`base` times the largest gain whose simulation keeps the arm within range, clipped at
    the voltage limit (bisection)."""
    def clipped(g):
        return np.clip(g * base, -limits.voltage, limits.voltage)

    def ok(g):
        v = clipped(g)
        return not limits.violations(t, np.asarray(sj.simulate(sj.qube_servo2(), t, v).q), v)

    g = _largest(ok, 4 * limits.voltage / np.max(np.abs(base)), iters)
    return clipped(g), g


def monte_carlo(sj, t, v, seeds, truth):
    """Relative std over `seeds` rounding seeds of the energy fit, single and multiple
    shooting; and how many refits converged."""
    est = {"energy": [], "single shooting": [], "multiple shooting": []}
    failed = {k: 0 for k in est}
    for data in records(sj, sj.qube_servo2(), t, v, seeds):
        est["energy"].append(np.asarray(sj.fit_energy(data, allow_unphysical=True).theta))
        for name, seg in (("single shooting", None), ("multiple shooting", "auto")):
            fit = sj.fit_shooting(data, solver=sj.MultipleShooting(segment=seg, throw=False))
            if fit.converged:
                est[name].append(np.asarray(fit.theta))
            else:
                failed[name] += 1
    out = {}
    for k, e in est.items():
        rel = (np.std(e, axis=0, ddof=1) / truth if len(e) > 2 else np.full(6, np.nan))
        out[k] = {"relative_std": rel.tolist(), "worst": float(np.max(rel)),
                  "refits": len(e), "failed": failed[k]}
    return out


def part_design(sj, limits, say):
    rows, designs = [], {}
    for label, fits, crit in (("designed", ("shooting", "energy"), "worst"),
                              ("designed, D-optimal for shooting", ("shooting",), "D")):
        began = time.perf_counter()
        d = sj.design_excitation(sj.qube_servo2(), SECONDS, RATE, limits,
                                 method=sj.InputDesign(fits=fits, criterion=crit), progress=say)
        took = time.perf_counter() - began
        designs[label] = d
        rows.append({"part": "design", "input": label, "fits": list(fits), "criterion": crit,
                     "design_seconds": took, "steps": d.steps, "rounds": d.rounds,
                     "arm_max": float(np.max(np.abs(d.q[:, 0]))),
                     "pendulum_max_swing": float(np.max(np.abs(d.q[:, 1] - np.pi))),
                     "v_rms": float(np.sqrt(np.mean(d.v**2)))})
        say(json.dumps(rows[-1]))
    return rows, designs


def part_mc(sj, limits, designs, seeds, say):
    from sysid_jax._design.design import predict
    from sysid_jax._model.model import Model

    truth = np.asarray(sj.qube_servo2().to_vector())
    t = np.arange(int(SECONDS * RATE) + 1) / RATE
    inputs = {k: (d.v, None) for k, d in designs.items()}
    for name, base in standard_inputs(sj, t).items():
        inputs[name] = scaled(sj, t, base, limits)
    rows = []
    for name, (v, gain) in inputs.items():
        q = np.asarray(sj.simulate(sj.qube_servo2(), t, v).q)
        pred = predict(Model(sj.qube_servo2()), t, v, list(sj.PARAM_NAMES))
        began = time.perf_counter()
        mc = monte_carlo(sj, t, v, seeds, truth)
        row = {"part": "mc", "input": name, "gain": gain, "seeds": seeds,
               "v_max": float(np.max(np.abs(v))), "arm_max": float(np.max(np.abs(q[:, 0]))),
               "pendulum_max_swing": float(np.max(np.abs(q[:, 1] - np.pi))),
               "predicted_trajectory": (pred["std"] / truth).tolist(),
               "predicted_white_bound": (pred["std_white"] / truth).tolist(),
               "predicted_energy": (pred["energy_std"] / truth).tolist(),
               "mc": mc, "seconds": time.perf_counter() - began}
        rows.append(row)
        say(f"{name}: worst relative std energy {mc['energy']['worst']:.3g}, single "
            f"shooting {mc['single shooting']['worst']:.3g}, multiple shooting "
            f"{mc['multiple shooting']['worst']:.3g} (predicted "
            f"{max(row['predicted_trajectory']):.3g} trajectory, "
            f"{max(row['predicted_energy']):.3g} energy)")
    return rows


def part_separate(sj, limits, seeds, baseline, say):
    from sysid_jax._simulate.withheld import REFERENCE_MAGNITUDE

    t = np.arange(int(SECONDS * RATE) + 1) / RATE
    began = time.perf_counter()
    d = sj.design_excitation(sj.qube_servo2(), SECONDS, RATE, limits,
                             method=sj.InputDesign(effects=("coulomb_arm", "deadzone"),
                                                   fits=("shooting",), criterion="D"),
                             progress=say)
    took = time.perf_counter() - began
    inputs = {"designed to separate": d.v}
    if baseline is not None:
        inputs[baseline[0]] = baseline[1]
    rows = []
    pair = ("coulomb_arm", "deadzone")
    for name, v in inputs.items():
        rep = sj.identifiability(None, (t, v))
        dist = next(p.distance for p in rep.pairs if {p.first, p.second} == set(pair))
        for effect in pair:
            other = pair[1 - pair.index(effect)]
            right = 0
            verdicts = []
            n = seeds if name == "designed to separate" else max(seeds // 2, 1)
            for seed in range(n):
                rng = np.random.default_rng(2000 + seed)
                tr = sj.simulate(sj.qube_servo2(), t, v,
                                 effects=[(effect, REFERENCE_MAGNITUDE[effect])],
                                 q0=(rng.uniform(-0.01, 0.01), np.pi + rng.uniform(-0.01, 0.01)))
                q = sj.quantise(tr.q, STEP, offset=rng.uniform(0, STEP, 2))
                diag = sj.diagnose(sj.Trajectory(tr.t, q, tr.v))
                grouped = any(effect in g and other in g for g in diag.groups)
                ok = effect in diag.verdict and other not in diag.verdict and not grouped
                right += ok
                verdicts.append({"verdict": diag.verdict, "groups": diag.groups,
                                 "seconds": diag.seconds})
            rows.append({"part": "separate", "input": name, "effect": effect, "seeds": n,
                         "named_alone": right, "verdicts": verdicts,
                         "predicted_distance": dist,
                         "design_seconds": took if name == "designed to separate" else None})
            say(f"separate, {name}, {effect}: named alone in {right}/{n}")
    return rows


#: The twin of the `robust` part: factors on the preset's arm and pendulum damping.
TWIN_DAMPING = (2.4, 17.0)


def twin_params(sj):
    """The QUBE-Servo 2 preset with the twin's damping (`TWIN_DAMPING`)."""
    theta = np.asarray(sj.qube_servo2().to_vector()).copy()
    theta[4:] *= TWIN_DAMPING
    return sj.FurutaParams.from_vector(theta)


def band_multisine(t, f_lo, f_hi, seed=0):
    """Unit-peak sum of equal sines at every harmonic of 1/T from `f_lo` to `f_hi` [Hz],
    random phases."""
    T = t[-1] - t[0] + (t[1] - t[0])
    f = np.arange(max(1, round(f_lo * T)), round(f_hi * T) + 1) / T
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, f.size)
    v = np.sin(2 * np.pi * f[None, :] * t[:, None] + phase[None, :]).sum(axis=1)
    return v / np.max(np.abs(v))


def standard_candidates(sj, t):
    """Standard inputs of several frequency contents (unit peak), for the `robust` part."""
    out = {}
    for lo, hi in ((0.1, 2.0), (0.5, 4.0), (0.5, 8.0), (1.0, 10.0)):
        out[f"multisine {lo:g}-{hi:g} Hz"] = band_multisine(t, lo, hi)
    for seed in range(3):
        out[f"multisine (built-in, seed {seed})"] = sj.excitation.multisine(
            t, amplitude=1.0, seed=seed) / 2.0
    for f0, f1 in ((0.2, 5.0), (0.5, 8.0), (0.5, 12.0), (1.0, 20.0)):
        out[f"chirp {f0:g}-{f1:g} Hz"] = sj.excitation.chirp(t, amplitude=1.0, f0=f0, f1=f1)
    for period in (0.01, 0.02, 0.05):
        out[f"prbs {period:g} s"] = sj.excitation.prbs(t, amplitude=1.0, period=period)
    return out


def largest_within(sj, rig, t, base, limits, iters=12):
    """`base` (unit peak) times the largest gain up to the voltage limit whose simulation on
    `rig` keeps every limit (bisection); and the gain."""
    def ok(g):
        v = g * base
        return not limits.violations(t, np.asarray(sj.simulate(rig, t, v).q), v)

    if ok(limits.voltage):
        return limits.voltage * base, limits.voltage
    g = _largest(ok, limits.voltage, iters)
    return g * base, g


def records(sj, rig, t, v, seeds):
    """`seeds` records of `v` on `rig`: start angles within 10 mrad of rest, 2048 counts/rev
    with a random grid offset per joint."""
    out = []
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        q0 = (rng.uniform(-0.01, 0.01), np.pi + rng.uniform(-0.01, 0.01))
        tr = sj.simulate(rig, t, v, q0=q0)
        q = sj.quantise(tr.q, STEP, offset=rng.uniform(0, STEP, 2))
        out.append(sj.Trajectory(tr.t, q, tr.v))
    return out


def energy_errors(sj, rig, t, v, seeds):
    """RMS relative error per parameter of the energy fit over `seeds` records (the velocity
    estimator chosen on the first, as `sysid-jax fit` chooses it), and the choice."""
    data = records(sj, rig, t, v, seeds)
    choice = sj.choose_velocity(data[0])
    theta = np.asarray(sj.fit_energy(data, joint=False, velocity=choice,
                                     allow_unphysical=True).theta)
    truth = np.asarray(rig.to_vector())
    rel = np.sqrt(np.mean(((theta - truth) / truth) ** 2, axis=0))
    return rel, f"{choice.method} {dict(choice.options)}"


def pilot_model(sj, rig, t, limits):
    """The pilot of the sequential design: the built-in multisine at the largest amplitude
    within the limits on the twin, one record, the energy fit; its model and std."""
    v, _ = largest_within(sj, rig, t, sj.excitation.multisine(t, amplitude=1.0) / 2.0, limits)
    data = records(sj, rig, t, v, 1)[0]
    fit = sj.fit_energy(data, velocity=sj.choose_velocity(data), allow_unphysical=True)
    return fit


def part_robust(sj, limits, seeds, say):
    from sysid_jax._design.design import predict
    from sysid_jax._design.settings import Spread, velocity_of_fit

    t = np.arange(int(SECONDS * RATE) + 1) / RATE
    rig = twin_params(sj)
    rows = []

    def evaluate(name, v, on, gain=None, **extra):
        q = np.asarray(sj.simulate(on, t, v).q)
        truth = np.asarray(on.to_vector())
        pred = predict(sj.Model(on), t, v, list(sj.PARAM_NAMES))["energy_std"] / truth
        began = time.perf_counter()
        rel, velocity = energy_errors(sj, on, t, v, seeds)
        row = {"part": "robust", "input": name, "on": "twin" if on is rig else "preset",
               "gain": gain, "seeds": seeds, "v_max": float(np.max(np.abs(v))),
               "arm_max": float(np.max(np.abs(q[:, 0] - q[0, 0]))),
               "relative_rms_error": rel.tolist(), "worst": float(np.max(rel)),
               "worst_parameter": sj.PARAM_NAMES[int(np.argmax(rel))], "velocity": velocity,
               "predicted_relative_std": pred.tolist(), "predicted_worst": float(np.max(pred)),
               "seconds": time.perf_counter() - began, **extra}
        rows.append(row)
        say(f"robust, {name} on the {row['on']}: worst RMS relative error {row['worst']:.3g} "
            f"({row['worst_parameter']}; predicted scatter {row['predicted_worst']:.3g}), "
            f"|v| <= {row['v_max']:.2f} V, arm "
            f"{row['arm_max']:.2f} rad")
        return row

    for name, base in standard_candidates(sj, t).items():
        v, g = largest_within(sj, rig, t, base, limits)
        evaluate(name, v, rig, gain=g, standard=True)

    def design(label, model, spread, **method):
        began = time.perf_counter()
        d = sj.design_excitation(model, SECONDS, RATE, limits,
                                 method=sj.InputDesign(spread=spread, **method), progress=say)
        took = time.perf_counter() - began
        spread_rel = {k: list(r) for k, r in d.relative_spread().items()}
        say(f"{label}: designed in {took:.0f} s; expected relative std over the spread "
            + ", ".join(f"{k} {a:.2g}-{b:.2g}" for k, (a, b) in spread_rel.items()))
        return d, {"design_seconds": took, "spread": d.spread.source,
                   "members": d.spread.size, "expected_relative_std_range": spread_rel,
                   "spread_arm": np.asarray(d.spread_arm).tolist()}

    preset = sj.qube_servo2()
    nominal, info_n = design("designed from the preset, nominal", preset, None)
    robust, info_r = design("designed from the preset, robust", preset, Spread.box())
    pilot = pilot_model(sj, rig, t, limits)
    spread = Spread.of_std(np.asarray(pilot.theta), np.asarray(pilot.std))
    piloted, info_p = design("designed from a pilot fit", pilot.params, spread)
    # The same, its energy criterion for the pilot fit's own velocity estimator.
    own, info_v = design("designed from a pilot fit, for its velocity estimator",
                         pilot.params, spread, energy_velocity=velocity_of_fit(pilot))
    # The ceiling: the design for the twin's own parameters and the energy fit alone.
    oracle, info_o = design("designed for the twin itself, energy fit", rig, None,
                            fits=("energy",))
    for name, d, info in (("designed from the preset, nominal", nominal, info_n),
                          ("designed from the preset, robust", robust, info_r),
                          ("designed from a pilot fit", piloted, info_p),
                          ("designed from a pilot fit, for its velocity estimator", own,
                           info_v),
                          ("designed for the twin itself, energy fit", oracle, info_o)):
        evaluate(name, d.v, rig, **info)
    for name, d, info in (("designed from the preset, nominal", nominal, info_n),
                          ("designed from the preset, robust", robust, info_r)):
        evaluate(name, d.v, preset, **info)
    return rows


def robust_summary(rows) -> dict:
    """The `robust` part's ratios (issue 29's acceptance)."""
    twin = [r for r in rows if r["part"] == "robust" and r["on"] == "twin"]
    if not twin:
        return {}
    best = min((r for r in twin if r.get("standard")), key=lambda r: r["worst"])
    by = {r["input"]: r for r in twin}
    pre = {r["input"]: r for r in rows if r["part"] == "robust" and r["on"] == "preset"}
    out = {"robust: best standard on the twin": [best["input"], best["worst"]]}
    for name in ("designed from the preset, nominal", "designed from the preset, robust",
                 "designed from a pilot fit",
                 "designed from a pilot fit, for its velocity estimator",
                 "designed for the twin itself, energy fit"):
        out[f"robust: {name} / best standard"] = by[name]["worst"] / best["worst"]
        out[f"robust: {name} / best standard, predicted scatter"] = (
            by[name]["predicted_worst"] / best["predicted_worst"])
        out[f"robust: {name}, arm on the twin"] = by[name]["arm_max"]
    out["robust: on the preset, robust / nominal design"] = (
        pre["designed from the preset, robust"]["worst"]
        / pre["designed from the preset, nominal"]["worst"])
    return out


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("design", "mc", "separate", "robust", "all"),
                    default="all")
    ap.add_argument("--seeds", type=int, default=20, help="rounding seeds of the Monte Carlo")
    ap.add_argument("--separate-seeds", type=int, default=10)
    ap.add_argument("--out", help="also append the JSON lines here")
    ap.add_argument("--plot", help="with the mc part: the README's figure (the designed input, "
                    "and the measured relative stds of it and the best standard signal)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import sysid_jax as sj

    warnings.simplefilter("ignore")

    def say(line):
        print(line, flush=True)

    limits = sj.Limits(VOLTS, ARM)
    rows, designs = [], {}
    if args.part in ("design", "mc", "all"):
        r, designs = part_design(sj, limits, say)
        rows += r
    if args.part in ("mc", "all"):
        rows += part_mc(sj, limits, designs, args.seeds, say)
    if args.part in ("separate", "all"):
        t = np.arange(int(SECONDS * RATE) + 1) / RATE
        base = scaled(sj, t, sj.excitation.chirp(t, amplitude=1.0), limits)[0]
        rows += part_separate(sj, limits, args.separate_seeds, ("chirp", base), say)
    if args.part in ("robust", "all"):
        rows += part_robust(sj, limits, args.seeds, say)
    summary = {"summary": True, "date": datetime.date.today().isoformat(),
               "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores",
               "seconds": SECONDS, "rate": RATE, "limit": VOLTS, "arm_range": ARM}
    mc = [r for r in rows if r["part"] == "mc"]
    if mc:
        standard = [r for r in mc if not r["input"].startswith("designed")]
        for fit in ("energy", "single shooting", "multiple shooting"):
            best = min(standard, key=lambda r: r["mc"][fit]["worst"])
            summary[f"best standard, {fit}"] = [best["input"], best["mc"][fit]["worst"]]
            for r in mc:
                if r["input"].startswith("designed"):
                    summary[f"{r['input']} / best standard, {fit}"] = (
                        r["mc"][fit]["worst"] / best["mc"][fit]["worst"])
    summary.update(robust_summary(rows))
    for r in rows:
        if r["part"] == "design":
            summary[f"design seconds, {r['input']}"] = r["design_seconds"]
    if mc and args.plot:
        best = min(standard, key=lambda r: r["mc"]["single shooting"]["worst"])
        ours = next(r for r in mc if r["input"] == "designed")
        others = {f"designed, measured ({fit})": ours["mc"][fit]["relative_std"]
                  for fit in ("single shooting", "energy")}
        others.update({f"{best['input']}, measured ({fit})": best["mc"][fit]["relative_std"]
                       for fit in ("single shooting", "energy")})
        sj.design_figure(designs["designed"], args.plot, others=others)
    rows.append(summary)
    for r in rows:
        print(json.dumps(r))
    if args.out:
        with open(args.out, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    return rows


if __name__ == "__main__":
    main()
