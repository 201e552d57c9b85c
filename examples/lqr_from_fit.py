"""From a fit to a controller: identify a rig, linearise the fitted model about upright, design
an LQR on it with python-control, and check that it balances the nonlinear simulator.

The same linear model at the command line: `sysid-jax export fit.json --linearize up -o
model.py` (or `-o model.mat` for MATLAB). Needs python-control (`pip install control`).

Run: `python examples/lqr_from_fit.py` (about half a minute).
"""

import jax

jax.config.update("jax_enable_x64", True)

import control  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import sysid_jax as sj  # noqa: E402

LIMIT = 10.0  # [V] the amplifier's range


def identify() -> sj.Fit:
    """The energy fit of 10 s of a simulated QUBE-Servo 2 with 2048-count encoders."""
    t = np.arange(0.0, 10.0, 1e-3)
    run = sj.simulate(sj.qube_servo2(), t, sj.excitation.swing(t))
    angles = sj.Trajectory(t, sj.quantise(run.q, counts_per_rev=2048), run.v)
    return sj.fit_energy(angles)


def balance(model: sj.Model, gain: np.ndarray, lin, tilt: float = 0.2, seconds: float = 3.0):
    """The nonlinear model under u = u0 - K (x - x0), clipped to LIMIT, from the pendulum
    `tilt` rad off upright at rest: the states over time."""
    field = jax.jit(lambda x, u: model.vector_field(x, u))

    def rhs(_, x):
        u = float(np.clip(lin.u0 - gain @ (x - lin.x0), -LIMIT, LIMIT))
        return np.asarray(field(np.asarray(x), np.asarray(u)))

    x0 = lin.x0 + np.array([0.0, tilt, 0.0, 0.0])
    return solve_ivp(rhs, (0.0, seconds), x0, max_step=1e-3, rtol=1e-8, atol=1e-10)


def main() -> int:
    fit = identify()
    print(fit)
    lin = sj.linearize(fit.model, "up")
    print("open-loop eigenvalues:", np.round(lin.eigenvalues, 3))
    plant = control.ss(lin.A, lin.B, lin.C, lin.D)
    gain, _, closed = control.lqr(plant, np.diag([5.0, 50.0, 1.0, 1.0]), np.array([[1.0]]))
    gain = np.asarray(gain).ravel()
    print("LQR gain:", np.round(gain, 3), "closed-loop eigenvalues:", np.round(closed, 3))
    # The controller acts on the true rig (the preset), designed on the fitted model.
    out = balance(sj.Model(sj.qube_servo2()), gain, lin)
    tilt = np.abs(out.y[1, -500:]).max()
    print(f"pendulum after 3 s: within {tilt:.2e} rad of upright (started 0.2 rad off)")
    assert out.success and tilt < 1e-3, tilt
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
