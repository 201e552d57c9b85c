"""The shooting fit on records that a controller holds near an unstable point, and on a rig
far from the preset: the acceptance of "Real rigs, part 3".

Cases (one JSON line per seed and case to `benchmarks/results/closed_loop.jsonl`, a summary
line per case, and a table on stdout):

- `swingup`: `sysid_jax.datasets.swingup_twin` (QUBE-Servo 2 preset, Coulomb friction and a cable
  spring on the arm, a 1-3 ms delay, 2048 counts/rev, 500 Hz, energy pumping then LQR
  balance under quantised feedback), written as a CSV without a convention line and fitted
  from the command line as a new user would: `fit RUN --pendulum-zero up --method shooting
  --estimate-delay --effects coulomb_arm,arm_spring`, and the same without `--effects` and
  `--estimate-delay`. Errors against the twin's truth, the delay, the effects, the status, the
  time, and the 0.2 s-ahead fit % of another run of the same rig (held out) against the true
  model's.
- `balance`: `sysid_jax.datasets.balance_twin` (a noisy policy at ~500 Hz with jittered stamps, a
  0.65 V deadband), no convention flag: `fit RUN --method shooting --effects deadzone`. The
  ratio g a4 / a2, and each parameter's error in its own reported standard deviations
  (parameters reported as barely determined are counted apart).
- `bangbang`: 10 runs of `sysid_jax.datasets.qube_twin` with a motor gain 6 times below the preset's
  (125 Hz, bang-bang 7 V), `fit_shooting(runs, effects=("coulomb_arm",),
  solver=MultipleShooting(estimate_delay=True))`
  from the default start and from the preset.
- `conventions`: convention detection with no flag on 20 records of each closed-loop twin.
- `logs`: every shared log (`../shared/data/furuta_macstepien`) through `fit FILE --columns
  ... --method shooting`; where the command warns that the log lacks its first command,
  again with each way out it names (`--crop T:`, and `--backfill-command` for a step).
- `timing`: the swing-up command line in new processes: with an empty compilation cache
  (cold), again on the same file (warm), on another run of the same size (warm, a new
  file); and `diagnose` of two runs, twice (the second warm). Wall times of the whole
  command. Seed 0 only.

Run: `python benchmarks/bench_closed_loop.py [--seeds 20] [--cases swingup,balance,...]`.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import platform
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import sysid_jax as sj  # noqa: E402
from sysid_jax import cli  # noqa: E402
from sysid_jax._model.model import G  # noqa: E402
from sysid_jax._simulate.predict import cut_windows, kstep_errors, nrmse  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT = HERE / "results" / "closed_loop.jsonl"


def foreign_csv(path: Path, traj) -> Path:
    """`traj` as a CSV with no convention or hold line (a file sysid_jax did not write)."""
    data = np.column_stack([np.asarray(traj.t), np.asarray(traj.q), np.asarray(traj.v)])
    np.savetxt(path, data, delimiter=",", header="t,q1,q2,v", comments="")
    return path


def run_cli(argv: list[str]) -> tuple[int, str]:
    """The command line in this process (its compiled programs stay warm): status, stderr."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, err.getvalue()


def held_out_fit(model, traj) -> list[float]:
    """0.2 s-ahead fit % (100 (1 - NRMSE)) per joint on `traj` (another run of the rig)."""
    windows = cut_windows([traj.to_lab()], horizon=0.2, observe=0.05, margin=30)
    return [float(x) for x in 100 * (1 - nrmse(kstep_errors(model, windows), windows))]


def errors(record: dict, truth) -> dict:
    theta = np.array([record["params"][n] for n in sj.PARAM_NAMES])
    true = np.asarray(truth.params.to_vector())
    std = np.array([record["std"][n] or np.inf for n in sj.PARAM_NAMES])
    return {"rel_error": list(map(float, theta / true - 1)),
            "z": list(map(float, (theta - true) / std)), "theta": list(map(float, theta))}


def model_of(record: dict):
    from sysid_jax._report.fit_json import model_from_json

    return model_from_json(record)


def case_swingup(seed: int, tmp: Path) -> dict:
    run, other = sj.datasets.swingup_twin(seed), sj.datasets.swingup_twin(seed, run=1)
    path = foreign_csv(tmp / f"swingup_{seed}.csv", run.traj)
    out = {"case": "swingup", "seed": seed, "delay_true_ms": 1e3 * float(run.model.delay),
           "catch_s": run.catch, "true_fit": held_out_fit(run.model, other.traj)}
    for label, extra in (("effects", ["--estimate-delay", "--effects",
                                      "coulomb_arm,arm_spring"]), ("nominal", [])):
        js = tmp / f"swingup_{seed}_{label}.json"
        t0 = time.perf_counter()
        rc, err = run_cli(["fit", str(path), "--pendulum-zero", "up", "--method", "shooting",
                           "--json", str(js), *extra])
        row = {"rc": rc, "seconds": time.perf_counter() - t0}
        if rc == 0:
            rec = json.loads(js.read_text())
            d = rec["details"]
            row.update(errors(rec, run.model), converged=rec["converged"],
                       message=d["message"], objective=d["objective"], start=d["start"],
                       delay_ms=1e3 * rec["delay"], effects=rec["effects"],
                       held_out=d["held_out"], fit=held_out_fit(model_of(rec), other.traj),
                       barely=d["barely_determined"])
        else:
            row["error"] = err.strip().splitlines()[-1] if err.strip() else ""
        out[label] = row
    return out


def case_balance(seed: int, tmp: Path) -> dict:
    run = sj.datasets.balance_twin(seed)
    path = foreign_csv(tmp / f"balance_{seed}.csv", run.traj)
    js = tmp / f"balance_{seed}.json"
    t0 = time.perf_counter()
    rc, err = run_cli(["fit", str(path), "--method", "shooting", "--effects", "deadzone",
                       "--json", str(js)])
    out = {"case": "balance", "seed": seed, "rc": rc, "seconds": time.perf_counter() - t0}
    p = run.model.params
    out["ratio_true"] = float(p.gravity_moment / p.pendulum_inertia) * G
    if rc == 0:
        rec = json.loads(js.read_text())
        d = rec["details"]
        out.update(errors(rec, run.model), converged=rec["converged"], message=d["message"],
                   start=d["start"], barely=d["barely_determined"],
                   deadzone=rec["effects"].get("deadzone", {}).get("deadzone"),
                   ratio=G * rec["params"]["gravity_moment"]
                   / rec["params"]["pendulum_inertia"])
    else:
        out["error"] = err.strip().splitlines()[-1] if err.strip() else ""
    return out


def case_bangbang(seed: int, tmp: Path) -> dict:
    gain = 1 / 6
    runs = sj.datasets.qube_twin(10, seed=seed, gain=gain)
    truth = np.asarray(sj.qube_servo2().to_vector()) / gain
    out = {"case": "bangbang", "seed": seed, "gain": gain}
    for label, start in (("default", None), ("preset", sj.qube_servo2())):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = sj.fit_shooting(runs, start, effects=("coulomb_arm",),
                                  solver=sj.MultipleShooting(estimate_delay=True, throw=False))
        out[label] = {"seconds": time.perf_counter() - t0, "converged": fit.converged,
                      "message": fit.message, "start": fit.start,
                      "rel_error": list(map(float, np.asarray(fit.theta) / truth - 1)),
                      "delay_ms": 1e3 * float(fit.delay)}
    return out


def case_conventions(seed: int, tmp: Path) -> dict:
    from sysid_jax._judge.conventions import ConventionError, detect_convention

    out = {"case": "conventions", "seed": seed}
    twins = (("swingup", sj.datasets.swingup_twin), ("balance", sj.datasets.balance_twin))
    for name, make in twins:
        tr = make(seed).traj
        raw = sj.Trajectory(tr.t, tr.q, tr.v)
        try:
            found = detect_convention(raw).convention
            out[name] = "right" if found == tr.convention else "wrong"
        except ConventionError:
            out[name] = "refused"
    return out


def _timed(cmd: list[str], cache: Path) -> tuple[float, int]:
    import os
    import subprocess

    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "sysid_jax.cli", "--quiet", *cmd],
                          env={**os.environ, "SYSID_JAX_CACHE": str(cache)},
                          capture_output=True, text=True)
    return time.perf_counter() - t0, done.returncode


def case_timing(seed: int, tmp: Path) -> dict:
    if seed:
        return {"case": "timing", "seed": seed, "skipped": True}
    cache = tmp / "cache"
    runs = [foreign_csv(tmp / f"time_{i}.csv", sj.datasets.swingup_twin(seed, run=i).traj)
            for i in (0, 1)]
    fit = ["fit", "--pendulum-zero", "up", "--method", "shooting", "--estimate-delay",
           "--effects", "coulomb_arm,arm_spring"]
    out = {"case": "timing", "seed": seed}
    for label, path in (("fit_cold", runs[0]), ("fit_warm", runs[0]),
                        ("fit_warm_new_file", runs[1])):
        out[label], out[label + "_rc"] = _timed([fit[0], str(path), *fit[1:]], cache)
    diag = ["diagnose", *map(str, runs), "--pendulum-zero", "up", "--json",
            str(tmp / "diag.json")]
    for label in ("diagnose_first", "diagnose_warm"):
        out[label], out[label + "_rc"] = _timed(diag, cache)
    return out


LOGS = HERE.parent.parent / "shared" / "data" / "furuta_macstepien"
COLUMNS = "q1=theta_arm,q2=theta_pend,v=u_effort"


def case_logs(seed: int, tmp: Path) -> dict:
    """Every shared log with a non-zero input through the command line as the README shows
    it (and `hardware_signal_response` with its corrected input column too)."""
    if seed:
        return {"case": "logs", "seed": seed, "skipped": True}
    out = {"case": "logs", "seed": seed, "files": {}}
    runs = [(p.name, COLUMNS) for p in sorted(LOGS.glob("*.csv.gz"))
            if "oscillations" not in p.name]  # the two logs with u = 0 throughout
    runs.append(("hardware_signal_response.csv.gz",
                 COLUMNS.replace("u_effort", "u_effort_corrected")))
    for name, columns in runs:
        row = _log_fit(LOGS / name, columns, [], tmp)
        err = row.pop("stderr")
        crop = re.search(r"--crop (\S+:)", err)
        if crop:  # the warning's ways out, as a user would take them
            row["cropped"] = _log_fit(LOGS / name, columns, ["--crop", crop[1]], tmp)
            row["cropped"].pop("stderr")
        if "--backfill-command" in err:
            row["backfilled"] = _log_fit(LOGS / name, columns, ["--backfill-command"], tmp)
            row["backfilled"].pop("stderr")
        out["files"][f"{name} ({columns.rsplit('=', 1)[1]})"] = row
    return out


def _log_fit(path: Path, columns: str, extra: list[str], tmp: Path) -> dict:
    js = tmp / "log.json"
    js.unlink(missing_ok=True)
    t0 = time.perf_counter()
    rc, err = run_cli(["fit", str(path), "--columns", columns, "--method", "shooting",
                       "--json", str(js), *extra])
    row = {"flags": extra, "rc": rc, "seconds": time.perf_counter() - t0, "stderr": err,
           "missing_first_command": "lacks the command that moved it" in err}
    if rc == 0:
        rec = json.loads(js.read_text())
        row.update(converged=rec["converged"], message=rec["details"]["message"],
                   objective=rec["details"]["objective"], params=rec["params"],
                   barely=rec["details"]["barely_determined"])
    else:
        row["error"] = err.strip().splitlines()[-1] if err.strip() else ""
    return row


CASES = {"swingup": case_swingup, "balance": case_balance, "bangbang": case_bangbang,
         "conventions": case_conventions, "timing": case_timing, "logs": case_logs}


def summary(case: str, rows: list[dict]) -> dict:
    out = {"case": case, "summary": True, "seeds": len(rows)}
    if case == "swingup":
        eff = [r["effects"] for r in rows]
        ok = [r for r in eff if r["rc"] == 0 and r["converged"]]
        out["effects_converged"] = len(ok)
        out["effects_within"] = sum(
            max(map(abs, r["rel_error"])) <= 0.03
            and abs(r["delay_ms"] - row["delay_true_ms"]) <= 0.5
            and _effects_within(r["effects"], 0.10) for r, row in zip(eff, rows, strict=True)
            if r["rc"] == 0 and r["converged"])
        out["nominal_stationary"] = sum(r["nominal"]["rc"] == 0 and r["nominal"]["converged"]
                                        for r in rows)
        out["fit_points_below_true"] = max(
            (max(t - f for t, f in zip(row["true_fit"], row["effects"]["fit"], strict=True))
             for row in rows if row["effects"]["rc"] == 0), default=None)
        out["negative_delays"] = sum(r["effects"].get("delay_ms", 0) < 0 for r in rows)
        out["success_worse_than_start"] = sum(
            _worse(r[k]) for r in rows for k in ("effects", "nominal") if r[k]["rc"] == 0)
        out["seconds_median"] = float(np.median([r["effects"]["seconds"] for r in rows]))
    elif case == "balance":
        ok = [r for r in rows if r["rc"] == 0 and r["converged"]]
        out["converged"] = len(ok)
        out["ratio_within_5pc"] = sum(abs(r["ratio"] / r["ratio_true"] - 1) <= 0.05 for r in ok)
        out["within_3_std"] = sum(all(abs(z) <= 3 for n, z in zip(sj.PARAM_NAMES, r["z"],
                                                                   strict=True)
                                      if n not in r["barely"]) for r in ok)
        out["barely"] = sorted({n for r in ok for n in r["barely"]})
    elif case == "bangbang":
        for k in ("default", "preset"):
            out[f"{k}_converged"] = sum(r[k]["converged"] for r in rows)
            out[f"{k}_within_2pc"] = sum(r[k]["converged"] and max(map(abs, r[k]["rel_error"]))
                                         <= 0.02 for r in rows)
    elif case == "timing":
        out.update({k: v for r in rows for k, v in r.items() if k not in ("case", "seed")
                    and not r.get("skipped")})
    elif case == "logs":
        files = rows[0]["files"]
        out["runs"] = len(files)
        out["converged"] = sorted(k for k, r in files.items() if r.get("converged"))
        for way in ("cropped", "backfilled"):
            out[f"converged_{way}"] = sorted(k for k, r in files.items()
                                             if r.get(way, {}).get("converged"))
        out["not_converged"] = sorted(
            k for k, r in files.items()
            if not any(x.get("converged") for x in (r, r.get("cropped", {}),
                                                    r.get("backfilled", {}))))
    elif case == "conventions":
        for k in ("swingup", "balance"):
            out[k] = {v: sum(r[k] == v for r in rows) for v in ("right", "refused", "wrong")}
    return out


def _effects_within(effects: dict, rel: float) -> bool:
    truth = {"friction_arm": 0.03, "stiffness": 0.02, "rest_angle_times_stiffness": 0.002}
    got = {k: v for e in effects.values() for k, v in e.items()}
    return all(abs(got[k] / v - 1) <= rel for k, v in truth.items())


def _worse(r: dict) -> bool:
    held = r.get("held_out") or {}
    if not r.get("converged") or not held:
        return False
    return held["result"]["score"] > held["start"]["score"] * 1.05 and held.get(
        "z_worse", 0) > 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    meta = {"date": datetime.date.today().isoformat(), "machine": platform.machine(),
            "jax": jax.__version__}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, open(args.out, "a") as log:
        for case in args.cases.split(","):
            rows = []
            for seed in range(1 if case in ("timing", "logs") else args.seeds):
                row = {**CASES[case](seed, Path(tmp)), **meta}
                rows.append(row)
                _write(log, row)
            total = {**summary(case, rows), **meta}
            _write(log, total)
            print(json.dumps(total), file=sys.stderr, flush=True)
    return 0


def _write(log, row: dict) -> None:
    """One row to stdout and to the results file at once (an interrupted run keeps its rows)."""
    print(json.dumps(row), flush=True)
    log.write(json.dumps(row) + "\n")
    log.flush()


if __name__ == "__main__":
    raise SystemExit(main())
