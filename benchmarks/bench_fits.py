"""Energy regressor against multiple shooting on the same simulated rigs (one JSON line a case).

Rig: QUBE-Servo 2 preset, saturated swing input (zero-order hold), hanging start. Data
variants: exact angles (and, for the regressor, exact velocities) at 1 kHz; 2048 counts/rev at
1 kHz; 2048 counts/rev at 250 Hz. Per case: worst relative parameter error, the held-out k-step
(0.2 s) fit % on a different experiment (multisine input, same quantisation), compile time and
steady-state wall time (min of repeats, `jax.block_until_ready`). Methods:

- `energy/<velocity>`: `fit_energy` with savgol, butter and diff velocities (exact: the true ones);
- `shooting/energy-start`: `fit_shooting` from the energy fit (the default);
- `shooting/50%-off`: from every parameter 50 % too large (with the short-segment warm-up);
- `single-shooting/...`: one segment over the whole 10 s (`segment=None`), same starts;
- `scipy/energy-start`: the baseline a user would write: `scipy.optimize.least_squares`
  (trust-region reflective, finite differences with the block sparsity of the Jacobian) over
  `scipy.integrate.solve_ivp` (RK45, rtol 1e-8, at most one sample interval per step,
  vectorised over the segments; finite differences with relative step 1e-6), on the same
  data, the same 0.25 s segments, the same unknowns, residuals and penalty, from the same
  start, given 20x the steady-state time of our fit (the best point reached is reported).

Run: `python benchmarks/bench_fits.py [--quick] [--out results.jsonl] [--data 2048cpr-1kHz]
[--no-single]`. `--quick` uses 4 s records and one repeat (a few minutes on 2 cores); the full
run uses 10 s records.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import sysid_jax as sj  # noqa: E402
from sysid_jax._data import excitation as excitation  # noqa: E402
from sysid_jax._estimate.shooting import fit_shooting  # noqa: E402
from sysid_jax._judge.validate import validate  # noqa: E402
from sysid_jax._model.model import G  # noqa: E402

COUNTS = 2048
STEP = 2 * math.pi / COUNTS


def make_data(seconds: float, rate: float, quantised: bool, kind: str = "swing", seed: int = 0):
    params = sj.qube_servo2()
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    opts = {"seed": seed, "amplitude": 3.0} if kind == "multisine" else {}
    v = excitation.make(kind, t, **opts)
    # Simulate at 1 kHz-or-finer with the same held input, then sample.
    traj = sj.simulate(params, t, v)
    q = np.asarray(traj.q)
    if quantised:
        off = np.random.default_rng(seed).uniform(-0.5, 0.5, 2) * STEP
        q = sj.quantise(q, STEP, offset=-off)
        return params, sj.Trajectory(t, q, v), None
    return params, sj.Trajectory(t, q, v), np.asarray(traj.qd)


def timed(fn, repeats: int):
    start = time.perf_counter()
    out = fn()
    jax.block_until_ready(jax.tree_util.tree_leaves(out))
    first = time.perf_counter() - start
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(jax.tree_util.tree_leaves(out))
        best = min(best, time.perf_counter() - start)
    if repeats == 0:
        best = first
    return out, best, max(first - best, 0.0)


# ------------------------------------------------------------------- the scipy baseline


def _rhs_numpy(theta, x, u):
    """Vectorised equations of motion: x (4, S), u (S,) -> (4, S)."""
    a1, a2, a3, a4, a5, a6 = theta
    q2, w1, w2 = x[1], x[2], x[3]
    s, c = np.sin(q2), np.cos(q2)
    m11 = a1 + a2 * s**2
    m12 = a3 * c
    f1 = u - a5 * w1 - 2 * a2 * s * c * w1 * w2 + a3 * s * w2**2
    f2 = -a6 * w2 + a2 * s * c * w1**2 + a4 * G * s
    det = m11 * a2 - m12**2
    return np.stack([w1, w2, (a2 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det])


def scipy_shooting(traj: sj.Trajectory, start: np.ndarray, segment: float = 0.25,
                   continuity_weight: float = 10.0, max_nfev: int = 200,
                   time_budget: float | None = None):
    """The baseline: same segments, unknowns (log-parameters, scaled states), residuals.

    With `time_budget` [s] the solve is stopped once that much time has passed and the best
    point evaluated so far is returned (`sol` is then None).
    """
    from scipy.integrate import solve_ivp
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    from sysid_jax._signals.velocity import velocity

    t, q, v = (np.asarray(a) for a in (traj.t, traj.q, traj.v))
    dt = float(np.mean(np.diff(t)))
    L = int(round(segment / dt))
    S = (t.size - 1) // L
    qd = velocity(t, q)
    starts = np.arange(S) * L
    X0 = np.concatenate([q[starts], qd[starts]], axis=1)  # (S, 4)
    xscale = np.array([1e-3, 1e-3, 1e-2, 1e-2])
    cw = continuity_weight * np.sqrt(L) * np.array([1, 1, L * dt, L * dt])
    U = v[starts[:, None] + np.arange(L)[None, :]]  # (S, L): held inputs per step
    Q = q[starts[:, None] + np.arange(L + 1)[None, :]]  # (S, L+1, 2)
    W = np.ones((S, L + 1))
    W[:-1, -1] = 0.0  # shared boundary samples count once

    tau = np.arange(L + 1) * dt  # local time of each segment's samples

    def simulate(theta, x0):
        # All segments at once (4 S states), the held input looked up per time: the adaptive
        # solver's error control finds the input's jumps (max_step keeps it from skipping any).
        def rhs(time_, y):
            k = min(int(time_ / dt * (1 + 1e-12)), L - 1)
            return _rhs_numpy(theta, y.reshape(4, S), U[:, k]).ravel()

        sol = solve_ivp(rhs, (0.0, tau[-1]), x0.T.ravel(), method="RK45", t_eval=tau,
                        max_step=dt, rtol=1e-8, atol=1e-10)
        return sol.y.reshape(4, S, L + 1).transpose(0, 2, 1)  # (4, L+1, S)

    best = {"cost": math.inf, "y": np.zeros(6 + 4 * S), "nfev": 0}
    t_start = time.perf_counter()

    def residuals(y):
        if time_budget is not None and time.perf_counter() - t_start > time_budget:
            raise _OutOfTime
        best["nfev"] += 1
        theta = start * np.exp(y[:6])
        x0 = X0 + y[6:].reshape(S, 4) * xscale
        xs = simulate(theta, x0)
        r_ang = (np.moveaxis(xs[:2], 0, -1).transpose(1, 0, 2) - Q) * W[..., None]
        defect = (xs[:, -1, :-1].T - x0[1:]) * cw
        r = np.concatenate([r_ang.ravel(), defect.ravel()])
        cost = float(r @ r)
        if cost < best["cost"]:
            best.update(cost=cost, y=y.copy())
        return r

    # Block sparsity: angle rows of segment s depend on the 6 parameters and its own 4 states;
    # continuity rows of link j on the parameters and the states of segments j and j+1.
    n_ang = S * (L + 1) * 2
    sp = lil_matrix((n_ang + (S - 1) * 4, 6 + 4 * S), dtype=int)
    sp[:, :6] = 1
    for s in range(S):
        sp[s * (L + 1) * 2:(s + 1) * (L + 1) * 2, 6 + 4 * s: 10 + 4 * s] = 1
    for j in range(S - 1):
        rows = slice(n_ang + 4 * j, n_ang + 4 * j + 4)
        sp[rows, 6 + 4 * j: 14 + 4 * j] = 1
    try:
        # diff_step: finite-difference steps of 1e-6 (relative) sit well above the integrator's
        # noise (rtol 1e-8); scipy's default (~1.5e-8) would differentiate that noise.
        sol = least_squares(residuals, np.zeros(6 + 4 * S), jac_sparsity=sp, method="trf",
                            x_scale="jac", xtol=1e-8, ftol=1e-8, gtol=1e-8, max_nfev=max_nfev,
                            diff_step=1e-6)
        y = sol.x
    except _OutOfTime:
        sol, y = None, best["y"]
    return start * np.exp(y[:6]), sol, best["nfev"]


class _OutOfTime(Exception):
    pass


# ------------------------------------------------------------------------------ driver


def run(quick: bool, out, only=None, single=True):
    seconds = 4.0 if quick else 10.0
    repeats = 1 if quick else 2
    variants = [("exact-1kHz", 1000.0, False), ("2048cpr-1kHz", 1000.0, True),
                ("2048cpr-250Hz", 250.0, True)]
    if only:
        unknown = set(only) - {v[0] for v in variants}
        if unknown:
            raise SystemExit(f"--data: unknown {sorted(unknown)}; choose from "
                             f"{[v[0] for v in variants]}")
        variants = [v for v in variants if v[0] in only]
    for name, rate, quant in variants:
        params, data, qd_true = make_data(seconds, rate, quant)
        _, held, _ = make_data(seconds, rate, quant, kind="multisine", seed=1)
        true = np.asarray(params.to_vector())
        base = {"data": name, "seconds": seconds, "rate_hz": rate, "samples": data.n_samples}

        def emit(method, theta, wall, compile_s, extra=None, held=held, base=base, true=true):
            theta = np.asarray(theta)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                kfit = validate(sj.FurutaParams.from_vector(theta), held).fit_prediction
            rec = {**base, "method": method,
                   "worst_rel_error": float(np.max(np.abs(theta / true - 1))),
                   "heldout_kstep_fit_percent": [round(float(x), 3) for x in kfit],
                   "steady_s": round(wall, 4), "compile_s": round(compile_s, 3), **(extra or {})}
            line = json.dumps(rec)
            print(line, flush=True)
            if out is not None:
                out.write(line + "\n")
                out.flush()
            return rec

        vel_methods = ["exact"] if not quant else ["savgol", "butter", "diff"]
        for vel in vel_methods:
            d = data.with_velocities(qd_true) if vel == "exact" else data
            opts = {} if vel == "exact" else {"velocity": vel}
            fit, wall, comp = timed(lambda d=d, opts=opts: sj.fit_energy(d, **opts), repeats)
            emit(f"energy/{vel}", fit.theta, wall, comp)

        energy_start = np.asarray(sj.fit_energy(data).theta)
        off = sj.FurutaParams.from_vector(1.5 * true)
        for label, start, kw in (("energy-start", None, {"warmup": None}),
                                 ("50%-off", off, {})):
            solver = sj.MultipleShooting(throw=False, **kw)
            fit, wall, comp = timed(
                lambda start=start, solver=solver, data=data: fit_shooting(data, start,
                                                                           solver=solver),
                repeats)
            emit(f"shooting/{label}", fit.theta, wall, comp,
                 {"converged": fit.converged, "n_steps": fit.n_steps,
                  "max_rel_std": float(np.max(np.asarray(fit.std)[:6] / true))})
            if label == "energy-start":
                ours_wall = wall
        for label, start in (("energy-start", None), ("50%-off", off)) if single else ():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit, wall, comp = timed(
                    lambda start=start, data=data: fit_shooting(
                        data, start, solver=sj.MultipleShooting(segment=None, warmup=None,
                                                                throw=False)), 0)
            emit(f"single-shooting/{label}", fit.theta, wall, comp,
                 {"converged": fit.converged, "n_steps": fit.n_steps,
                  "residual_rms_rad": float(fit.residual_rms)})
        if name == "2048cpr-1kHz":
            # Given 20x the steady-state time of our fit from the same start: if it is still
            # less accurate then, ours is > 20x faster at better accuracy.
            budget = 20.0 * ours_wall
            start = time.perf_counter()
            theta, sol, nfev = scipy_shooting(data, energy_start, time_budget=budget)
            wall = time.perf_counter() - start
            emit("scipy/energy-start", theta, wall, 0.0,
                 {"converged": bool(sol is not None and sol.success), "nfev": nfev,
                  "time_budget_s": round(budget, 2),
                  "message": "stopped at the time budget" if sol is None else sol.message})


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="4 s records, one repeat")
    p.add_argument("--out", default=None, help="also append the JSON lines to this file")
    p.add_argument("--data", default=None,
                   help="comma-separated data variants to run (default: all three)")
    p.add_argument("--no-single", action="store_true", help="skip the single-shooting cases")
    args = p.parse_args(argv)
    out = open(args.out, "a") if args.out else None
    try:
        run(args.quick, out, only=args.data.split(",") if args.data else None,
            single=not args.no_single)
    finally:
        if out is not None:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
