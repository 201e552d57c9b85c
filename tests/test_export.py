"""A model to take away: `sj.linearize` and `sysid-jax export` (the linear model as JSON, a
MATLAB struct and a Python module; the physical quantities with their uncertainty)."""

from __future__ import annotations

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._model.effects import EFFECTS, with_values
from sysid_jax.cli import main

PRESET = sj.qube_servo2()


def _model() -> sj.Model:
    """The preset with a cable spring, an input offset (both linear) and Coulomb friction
    (left out of the linear model)."""
    effects = (with_values(EFFECTS["arm_spring"], {"stiffness": 0.02,
                                                   "rest_angle_times_stiffness": 0.002}),
               with_values(EFFECTS["input_offset"], {"offset": 0.05}),
               with_values(EFFECTS["coulomb_arm"], {"friction_arm": 0.03}))
    return sj.Model(PRESET, 0.002, effects)


@pytest.mark.parametrize("where", ["up", "down"])
def test_the_linearisation_is_the_vector_fields_derivative(where):
    model = _model()
    lin = sj.linearize(model, where)
    assert lin.left_out == ("coulomb_arm",) and lin.delay == 0.002
    # The state is at rest under u0 (the offset and the spring's rest angle need a voltage).
    smooth = sj.Model(PRESET, 0.0, model.effects[:2])
    f = lambda x, u: np.asarray(smooth.vector_field(jnp.asarray(x), jnp.asarray(u)))  # noqa: E731
    np.testing.assert_allclose(f(lin.x0, lin.u0), 0.0, atol=1e-12)
    # Central differences, h = 1e-5: their truncation error is O(h^2 f''') ~ 1e-8 here.
    h = 1e-5
    A = np.column_stack([(f(lin.x0 + h * e, lin.u0) - f(lin.x0 - h * e, lin.u0)) / (2 * h)
                         for e in np.eye(4)])
    B = (f(lin.x0, lin.u0 + h) - f(lin.x0, lin.u0 - h)) / (2 * h)
    np.testing.assert_allclose(lin.A, A, rtol=0, atol=1e-8 * max(1.0, np.abs(A).max()))
    np.testing.assert_allclose(lin.B.ravel(), B, rtol=0, atol=1e-8 * max(1.0, np.abs(B).max()))
    # Upright falls (one positive eigenvalue), hanging is stable.
    assert lin.unstable == (where == "up")


def test_linearize_names_its_argument():
    with pytest.raises(ValueError, match="`equilibrium` must be 'up' or 'down'"):
        sj.linearize(PRESET, "sideways")


def _fit_file(tmp_path, params=PRESET, std=1e-4):
    """A fit's JSON file for `params` (as `sysid-jax fit -o` writes it, the parts export reads),
    each parameter with a relative std of `std`."""
    theta = np.asarray(params.to_vector(), dtype=float)
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({
        "method": "energy", "names": list(sj.PARAM_NAMES),
        "params": dict(zip(sj.PARAM_NAMES, theta.tolist(), strict=True)),
        "covariance": np.diag((std * theta) ** 2).tolist()}))
    return path


def test_physical_gives_back_the_presets_quantities(tmp_path, capsys):
    # Quanser's motor constants (Rm 8.4 ohm, kt = km = 0.042): every quantity that built the
    # preset and that the six parameters determine comes back to rounding (1e-9 relative).
    path = _fit_file(tmp_path)
    assert main(["export", str(path), "--physical", "--Rm", "8.4", "--kt", "0.042",
                 "--km", "0.042"]) == 0
    doc = json.loads(capsys.readouterr().out)
    got = doc["physical"]["values"]
    truth = {"pendulum_mass": 0.024, "arm_length": 0.085, "pendulum_length": 0.129,
             "pendulum_com": 0.129 / 2, "arm_inertia_own": 0.095 * 0.085**2 / 12,
             "arm_viscous_friction": 5e-4, "pendulum_damping": 3e-5,
             "motor_gain": 0.042 / 8.4, "pendulum_inertia_pivot": 0.024 * 0.129**2 / 3}
    for name, value in truth.items():
        assert got[name] == pytest.approx(value, rel=1e-9), name
    assert "arm_mass" in doc["physical"]["undetermined"]  # only its inertia enters
    # The uncertainty goes through to first order: the arm length is coupling / gravity
    # moment, so with independent relative errors of 1e-4 its relative std is sqrt(2) 1e-4.
    std = doc["physical"]["std"]
    assert std["arm_length"] / got["arm_length"] == pytest.approx(np.sqrt(2) * 1e-4, rel=1e-3)


def test_the_mat_file_holds_the_model(tmp_path, capsys):
    from scipy.io import loadmat

    path = _fit_file(tmp_path)
    out = tmp_path / "model.mat"
    assert main(["export", str(path), "--linearize", "down", "-o", str(out)]) == 0
    assert "hanging" in capsys.readouterr().out
    sysid = loadmat(out, simplify_cells=True)["sysid"]
    lin = sj.linearize(PRESET, "down")
    for key in ("A", "B", "C", "D"):
        np.testing.assert_allclose(np.atleast_2d(sysid["linear"][key]),
                                   np.atleast_2d(getattr(lin, key)).reshape(
                                       np.atleast_2d(sysid["linear"][key]).shape), rtol=1e-14)
    np.testing.assert_allclose(sysid["linear"]["x0"], [0, np.pi, 0, 0])
    assert sysid["linear"]["equilibrium"] == "down"
    assert sysid["params"]["gravity_moment"] == pytest.approx(PRESET.gravity_moment)


@pytest.mark.statistical  # end to end: an exported module in a subprocess
def test_the_python_module_gives_a_statespace(tmp_path):
    control = pytest.importorskip("control")
    path = _fit_file(tmp_path)
    out = tmp_path / "model.py"
    proc = subprocess.run([sys.executable, "-m", "sysid_jax.cli", "export", str(path), "-o",
                           str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    space: dict = {}
    exec(compile(out.read_text(), str(out), "exec"), space)  # noqa: S102
    assert isinstance(space["sys"], control.StateSpace)
    np.testing.assert_allclose(space["A"], sj.linearize(PRESET, "up").A, rtol=1e-14)


def test_export_errors_speak_in_flags(tmp_path, capsys):
    path = _fit_file(tmp_path)
    assert main(["export", str(path), "--physical"]) == 2
    assert "--physical needs the motor's --Rm OHM and --kt NM_PER_A" in capsys.readouterr().err
    assert main(["export", str(path), "--format", "mat"]) == 2
    assert "give -o FILE.mat" in capsys.readouterr().err
    bad = tmp_path / "not_a_fit.json"
    bad.write_text("[1, 2]")
    assert main(["export", str(bad)]) == 2
    assert "not a fit's JSON file" in capsys.readouterr().err
