"""How the shooting fit scales with the number of runs, beside a scipy prediction-error baseline.

Data: `sysid_jax.datasets.qube_twin` runs (QUBE-Servo-2-like: 125 Hz, 4 s, bang-bang 7 V, 4 ms input
delay, Coulomb arm friction 0.02 V, 2048 counts/rev, angles only), the first N of one seed for
every size N, so that the sizes are nested.

Per size, two child processes (`--case shooting`, `--case scipy`), so that each one's peak
resident memory (`ru_maxrss`) is its own:

- shooting: `fit_shooting(runs, effects=("coulomb_arm",), solver=MultipleShooting(
  estimate_delay=True, throw=False))`
  from its default start (the energy fit), timed as the first call (compilation and run) and
  again on the same data in the same process ("steady");
- scipy: `scipy_pem.fit_pem` (0.2 s RK4 windows from Savitzky-Golay states; six parameters,
  friction and delay) from the same start the shooting fit uses, `sj.fit_energy(runs,
  velocity="savgol")`, with non-positive parameters clipped (dampings to 1e-3 x arm_inertia,
  others to the datasheet value `sj.qube_servo2()`; the clipped names are reported). When the
  previous sizes predict more than `--scipy-budget` seconds, it runs on the first
  `--scipy-cap` runs only (reported as `scipy.runs`).

Accuracy: worst relative error of the six parameters against the twin's true ones
(`sysid_jax.qube_servo2()`), delay error [ms] and the friction found. One JSON line per size
to `benchmarks/results/bench_scale.jsonl` (`bench_scale_quick.jsonl` with `--quick`), a
markdown table and a summary line on stdout.

Run: `python benchmarks/bench_scale.py [--sizes 1,10,50,150] [--quick] [--no-scipy]
[--dry-run]`. `--dry-run` replaces the shooting fit by the energy fit alone (to test the
harness).

Across devices: `python benchmarks/bench_scale.py --devices 1,2,4 [--runs 150]` fits the first
`--runs` twin runs (the same data, default 150: 75,150 samples) with the same call and
`MultipleShooting(devices=...)`, once per device count, each in a fresh child process started
with `XLA_FLAGS=--xla_force_host_platform_device_count=N` (N host devices; N = 1 is the default
`devices=None`, the others "all"). Each child times its first call (`first_s`: compilation and
run) with the compile time apart (`compile_s`, summed from a `jax.monitoring` listener on
`/jax/core/compile/backend_compile_duration`), and a second call on the same data (`steady_s`:
the compiled programs reused). Each line also holds the worst relative difference of the six
parameters (and of the friction, and the delay's in ms) to the one-device fit of the same run.
One JSON line per device count appended to `benchmarks/results/bench_scale_devices.jsonl`, and
a table on stdout. Host devices share the machine's cores: on a machine with fewer cores than
devices, more devices cannot be faster.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

LAB = 0
DELAY = 0.004
FRICTION = 0.02


# --------------------------------------------------------------------------- child side


def _peak_rss_kib() -> int:
    # Linux reports ru_maxrss in KiB (macOS in bytes; converted so the field means one thing).
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss // 1024) if sys.platform == "darwin" else int(rss)


def _save_runs(path: str, runs) -> None:
    """The runs' arrays in one file, for the children (`_load_runs`)."""
    import numpy as np

    np.savez(path, **{k: np.stack([np.asarray(getattr(r, k)) for r in runs])
                      for k in ("t", "q", "v")})


def _load_runs(path: str, n: int):
    import numpy as np

    import sysid_jax as sj

    data = np.load(path)
    return [sj.Trajectory(data["t"][i], data["q"][i], data["v"][i]) for i in range(n)]


def _errors(theta, delay, friction) -> dict:
    import numpy as np

    import sysid_jax as sj

    true = np.asarray(sj.qube_servo2().to_vector())  # the twin's true parameters
    rel = np.abs(np.asarray(theta, dtype=float) / true - 1.0)
    return {
        "worst_rel_error": float(rel.max()),
        "rel_errors": [float(x) for x in rel],
        "delay_error_ms": None if delay is None else float((delay - DELAY) * 1e3),
        "friction": None if friction is None else float(friction),
    }


def _energy_start(runs):
    """The shooting fit's default start, clipped to positive values for the log-parameterised
    baseline."""
    import numpy as np

    import sysid_jax as sj

    theta = np.array(sj.fit_energy(runs, velocity="savgol").params.to_vector(), dtype=float)
    datasheet = np.asarray(sj.qube_servo2().to_vector())
    clipped = []
    for i, name in enumerate(sj.PARAM_NAMES):
        if not theta[i] > 0:
            clipped.append(name)
            theta[i] = 1e-3 * theta[0] if name.endswith("_damping") and theta[0] > 0 \
                else datasheet[i]
    return theta, clipped


def child_shooting(path: str, n: int, dry_run: bool) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    runs = _load_runs(path, n)
    out = {"rss_before_fit_kib": _peak_rss_kib(), "device": jax.devices()[0].device_kind}
    if dry_run:
        import sysid_jax as sj

        def fit_once():
            fit = sj.fit_energy(runs, velocity="savgol")
            jax.block_until_ready(fit.params.to_vector())
            return fit
    else:
        from sysid_jax import MultipleShooting, fit_shooting

        def fit_once():
            fit = fit_shooting(runs, effects=("coulomb_arm",),
                               solver=MultipleShooting(estimate_delay=True, throw=False))
            jax.block_until_ready(jax.tree_util.tree_leaves(fit.params))
            return fit

    start = time.perf_counter()
    fit = fit_once()
    out["first_s"] = time.perf_counter() - start
    start = time.perf_counter()
    fit = fit_once()
    out["steady_s"] = time.perf_counter() - start
    out["peak_rss_kib"] = _peak_rss_kib()
    theta = np.asarray(fit.params.to_vector())
    if dry_run:
        out.update(method="energy (dry run)", converged=None, n_steps=None,
                   **_errors(theta, None, None))
    else:
        friction = fit.model.effect_values()["coulomb_arm"]["friction_arm"]
        out.update(method="fit_shooting", converged=bool(fit.converged),
                   n_steps=int(fit.n_steps), **_errors(theta, float(fit.delay), friction))
    return out


def child_scipy(path: str, n: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from scipy_pem import fit_pem

    runs = _load_runs(path, n)
    start_theta, clipped = _energy_start(runs)
    out = {"rss_before_fit_kib": _peak_rss_kib(), "start_clipped": clipped,
           "start_worst_rel_error": _errors(start_theta, None, None)["worst_rel_error"]}
    fit = fit_pem(runs, start_theta)
    out.update(method="scipy_pem", seconds=fit["seconds"], nfev=fit["nfev"],
               success=fit["success"], message=fit["message"], rms_rad=fit["rms"],
               n_windows=fit["n_windows"], peak_rss_kib=_peak_rss_kib(),
               **_errors(fit["theta"], fit["delay"], fit["friction"]))
    return out


def child_devices(path: str, n: int, n_devices: int) -> dict:
    import jax
    import jax.monitoring as mon

    compiled = {"s": 0.0, "programs": 0}

    def on_duration(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled["s"] += seconds
            compiled["programs"] += 1

    mon.register_event_duration_secs_listener(on_duration)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from sysid_jax import MultipleShooting, fit_shooting

    if jax.device_count() != n_devices:
        raise RuntimeError(f"asked for {n_devices} host devices, JAX has {jax.device_count()}")
    runs = _load_runs(path, n)
    solver = MultipleShooting(estimate_delay=True, throw=False,
                              devices=None if n_devices == 1 else "all")

    def fit_once():
        fit = fit_shooting(runs, effects=("coulomb_arm",), solver=solver)
        jax.block_until_ready(jax.tree_util.tree_leaves(fit.params))
        return fit

    start = time.perf_counter()
    fit_once()
    out = {"first_s": time.perf_counter() - start, "compile_s": compiled["s"],
           "programs": compiled["programs"]}
    start = time.perf_counter()
    fit = fit_once()
    out["steady_s"] = time.perf_counter() - start
    out["steady_compile_s"] = compiled["s"] - out["compile_s"]
    friction = fit.model.effect_values()["coulomb_arm"]["friction_arm"]
    out.update(devices=n_devices, device_kind=jax.devices()[0].device_kind,
               converged=bool(fit.converged), n_steps=int(fit.n_steps),
               segments=int(np.asarray(fit.segment_states).shape[0]),
               theta=[float(x) for x in np.asarray(fit.params.to_vector())],
               delay=float(fit.delay), peak_rss_kib=_peak_rss_kib(),
               **_errors(np.asarray(fit.params.to_vector()), float(fit.delay), friction))
    return out


# -------------------------------------------------------------------------- parent side


def _spawn(case: str, path: str, n: int, timeout: float, dry_run: bool = False,
           n_devices: int | None = None) -> dict:
    cmd = [sys.executable, __file__, "--case", case, "--data", path, "--n", str(n)]
    env = None
    if dry_run:
        cmd.append("--dry-run")
    if n_devices is not None:
        cmd += ["--n-devices", str(n_devices)]
        env = {**os.environ, "XLA_FLAGS": " ".join(
            [os.environ.get("XLA_FLAGS", ""),
             f"--xla_force_host_platform_device_count={n_devices}"]).strip()}
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    wall = time.perf_counter() - start
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"error": f"exit {proc.returncode}: {proc.stderr.strip()[-2000:]}"}
    out = json.loads(lines[-1])
    out["process_wall_s"] = wall
    return out


def _machine() -> dict:
    import jax
    import numpy as np
    import scipy

    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def _markdown(head: str, cells: list[list[str]]) -> str:
    """A markdown table: `head` (its header line) and one row per list of cells."""
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in cells])


def _table(rows: list[dict]) -> str:
    head = ("| runs | shooting first [s] | steady [s] | peak RSS [MiB] | converged | steps "
            "| worst rel err | delay err [ms] | friction [V] | scipy runs | scipy [s] "
            "| scipy worst rel err | scipy delay err [ms] | scipy friction [V] |")
    cells = []
    for r in rows:
        s, p = r.get("shooting", {}), r.get("scipy") or {}
        rss = s.get("peak_rss_kib")
        cells.append([
            str(r["runs"]),
            _fmt(s.get("first_s"), ".1f"), _fmt(s.get("steady_s"), ".1f"),
            _fmt(None if rss is None else rss / 1024, ".0f"),
            str(s.get("converged", s.get("error", "-")))[:40],
            _fmt(s.get("n_steps"), "d"),
            _fmt(s.get("worst_rel_error"), ".2e"), _fmt(s.get("delay_error_ms"), "+.3f"),
            _fmt(s.get("friction"), ".4f"),
            _fmt(p.get("runs"), "d"), _fmt(p.get("seconds"), ".1f"),
            _fmt(p.get("worst_rel_error"), ".2e"), _fmt(p.get("delay_error_ms"), "+.3f"),
            _fmt(p.get("friction"), ".4f"),
        ])
    return _markdown(head, cells)


def _devices_table(rows: list[dict]) -> str:
    head = ("| host devices | segments | first call [s] | compile [s] | steady [s] | steps "
            "| converged | max rel. diff to 1 device (6 params) | friction rel. diff "
            "| delay diff [ms] |")
    cells = []
    for r in rows:
        d = r.get("vs_one_device") or {}
        cells.append([
            str(r["requested_devices"]), _fmt(r.get("segments"), "d"),
            _fmt(r.get("first_s"), ".1f"), _fmt(r.get("compile_s"), ".1f"),
            _fmt(r.get("steady_s"), ".1f"), _fmt(r.get("n_steps"), "d"),
            str(r.get("converged", r.get("error", "-")))[:40],
            _fmt(d.get("max_rel_diff"), ".1e"), _fmt(d.get("friction_rel_diff"), ".1e"),
            _fmt(d.get("delay_diff_ms"), ".1e"),
        ])
    return _markdown(head, cells)


def run_devices(args) -> None:
    """The shooting fit of `args.runs` runs on each of `args.devices` host-device counts."""
    import jax
    import numpy as np

    counts = [int(c) for c in args.devices.split(",")]
    if not counts or any(c < 1 for c in counts):
        raise SystemExit(f"--devices: expected positive device counts, got {args.devices!r}")
    counts = sorted(set(counts) | {1})  # the one-device fit is the reference
    jax.config.update("jax_enable_x64", True)  # the twin needs float64 (see its docstring)
    from sysid_jax.datasets import qube_twin

    runs = qube_twin(args.runs, seed=LAB, delay=DELAY, friction=FRICTION)
    out_path = Path(args.out) if args.out else HERE / "results" / "bench_scale_devices.jsonl"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    machine = _machine()
    rows, ref = [], None
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "runs.npz")
        _save_runs(path, runs)
        for n_dev in counts:
            print(f"[{n_dev} host devices] shooting fit of {len(runs)} runs ...", flush=True)
            res = _spawn("devices", path, len(runs), args.timeout, n_devices=n_dev)
            row = {"case": "devices", "requested_devices": n_dev, "runs": len(runs),
                   "samples": len(runs) * runs[0].n_samples, "rate_hz": 125.0,
                   "seconds_per_run": 4.0, "seed": LAB, **machine, **res}
            if n_dev == 1 and "theta" in res:
                ref = res
            if ref is not None and "theta" in res:
                theta, base = np.asarray(res["theta"]), np.asarray(ref["theta"])
                row["vs_one_device"] = {
                    "max_rel_diff": float(np.max(np.abs(theta / base - 1))),
                    "friction_rel_diff": abs(res["friction"] / ref["friction"] - 1),
                    "delay_diff_ms": abs(res["delay"] - ref["delay"]) * 1e3}
            rows.append(row)
            with open(out_path, "a") as fh:
                fh.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    print()
    print(f"QUBE twin, {len(runs)} runs, seed {LAB}; {machine['machine']}, "
          f"{machine['cpu_count']} CPUs, jax {machine['jax']}, {machine['date']}")
    print(_devices_table(rows))
    print(f"(appended to {out_path})")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,10,50,150")
    parser.add_argument("--quick", action="store_true", help="sizes 1,10")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--dry-run", action="store_true",
                        help="energy fit in place of the shooting fit (tests the harness)")
    parser.add_argument("--scipy-cap", type=int, default=40)
    parser.add_argument("--scipy-budget", type=float, default=180.0,
                        help="seconds the scipy baseline may take before it is capped")
    parser.add_argument("--timeout", type=float, default=3600.0, help="per child [s]")
    parser.add_argument("--out", default=None)
    parser.add_argument("--devices", default=None,
                        help="host-device counts, e.g. 1,2,4: the fit across devices instead")
    parser.add_argument("--runs", type=int, default=150, help="runs of the --devices fit")
    # child side
    parser.add_argument("--case", choices=("shooting", "scipy", "devices"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--n-devices", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.case == "devices":
        print(json.dumps(child_devices(args.data, args.n, args.n_devices)))
        return
    if args.case:
        out = (child_shooting(args.data, args.n, args.dry_run) if args.case == "shooting"
               else child_scipy(args.data, args.n))
        print(json.dumps(out))
        return
    if args.devices is not None:
        run_devices(args)
        return

    sizes = [1, 10] if args.quick else [int(s) for s in args.sizes.split(",")]
    out_path = Path(args.out) if args.out else (
        HERE / "results" / ("bench_scale_quick.jsonl" if args.quick else "bench_scale.jsonl"))
    out_path.parent.mkdir(parents=True, exist_ok=True)

    import jax

    jax.config.update("jax_enable_x64", True)  # the twin needs float64 (see its docstring)
    from sysid_jax.datasets import qube_twin

    start = time.perf_counter()
    runs = qube_twin(max(sizes), seed=LAB, delay=DELAY, friction=FRICTION)
    gen_s = time.perf_counter() - start
    print(f"generated {len(runs)} twin runs in {gen_s:.1f} s", flush=True)
    machine = _machine()
    rows = []
    scipy_rate = None  # seconds per run of the last scipy case
    with tempfile.TemporaryDirectory() as tmp, open(out_path, "w") as fh:
        path = os.path.join(tmp, "runs.npz")
        _save_runs(path, runs)
        for n in sizes:
            row = {"runs": n, "samples": n * runs[0].n_samples, "rate_hz": 125.0,
                   "seconds_per_run": 4.0, "seed": LAB, "true_delay_ms": DELAY * 1e3,
                   "true_friction": FRICTION, **machine}
            print(f"[{n} runs] shooting ...", flush=True)
            row["shooting"] = _spawn("shooting", path, n, args.timeout, args.dry_run)
            if not args.no_scipy:
                n_scipy = n
                note = None
                predicted = None if scipy_rate is None else scipy_rate * n
                if n > args.scipy_cap and (predicted is None or predicted > args.scipy_budget):
                    n_scipy = args.scipy_cap
                    note = (f"capped at {n_scipy} runs: predicted "
                            + ("unknown" if predicted is None else f"{predicted:.0f} s")
                            + f" > {args.scipy_budget:.0f} s")
                print(f"[{n} runs] scipy on {n_scipy} runs ...", flush=True)
                res = _spawn("scipy", path, n_scipy, args.timeout)
                res["runs"] = n_scipy
                if note:
                    res["note"] = note
                if "seconds" in res:
                    scipy_rate = res["seconds"] / n_scipy
                row["scipy"] = res
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            rows.append(row)
            print(json.dumps(row), flush=True)

    print()
    print(f"QUBE twin, seed {LAB}; {machine['machine']}, {machine['cpu_count']} CPUs, "
          f"jax {machine['jax']}, {machine['date']}")
    print(_table(rows))
    for r in rows:
        note = (r.get("scipy") or {}).get("note")
        if note:
            print(f"note ({r['runs']} runs): scipy {note}")
        clipped = (r.get("scipy") or {}).get("start_clipped")
        if clipped:
            print(f"note ({r['runs']} runs): energy start clipped for scipy: {clipped}")
    by_n = {r["runs"]: r.get("shooting", {}) for r in rows}
    big = max(by_n)
    parts = [f"{big} runs: steady {_fmt(by_n[big].get('steady_s'), '.1f')} s, "
             f"peak RSS {_fmt((by_n[big].get('peak_rss_kib') or 0) / 1024, '.0f')} MiB"]
    if 50 in by_n and 150 in by_n and by_n[50].get("peak_rss_kib") \
            and by_n[150].get("peak_rss_kib"):
        parts.append(f"peak RSS 150/50 = "
                     f"{by_n[150]['peak_rss_kib'] / by_n[50]['peak_rss_kib']:.2f}")
    print("summary: " + "; ".join(parts) + f" (results in {out_path})")


if __name__ == "__main__":
    main()
