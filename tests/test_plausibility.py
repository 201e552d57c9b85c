"""The physical-plausibility gate: which laws a parameter set breaks, and why."""

from __future__ import annotations

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._model.plausibility import check_physical, convention_flips

TRUE = np.asarray(sj.qube_servo2().to_vector())


def test_the_preset_is_physical():
    report = check_physical(TRUE)
    assert report.physical and report.violations == () and report.causes == ()


# Each convention mistake negates a fixed set of the energy regressor's columns (and, for the
# arm, its right-hand side), so an otherwise exact fit returns these signs.
FLIPS = {
    "arm_sign": np.array([-1, -1, 1, -1, -1, -1]),
    "pendulum_sign": np.array([1, 1, -1, 1, 1, 1]),
    "pendulum_zero": np.array([1, 1, -1, -1, 1, 1]),
}


@pytest.mark.parametrize("mistakes", [("arm_sign",), ("pendulum_sign",), ("pendulum_zero",),
                                      ("arm_sign", "pendulum_zero"),
                                      ("pendulum_sign", "pendulum_zero"),
                                      ("arm_sign", "pendulum_sign", "pendulum_zero")])
def test_sign_patterns_name_the_mistake(mistakes):
    signs = np.prod([FLIPS[m] for m in mistakes], axis=0)
    theta = TRUE * signs
    assert convention_flips(theta) == {k: k in mistakes for k in FLIPS}
    report = check_physical(theta)
    assert not report.physical
    text = report.describe()
    for m, flag in (("arm_sign", "--arm-sign"), ("pendulum_sign", "--pendulum-sign"),
                    ("pendulum_zero", "--pendulum-zero")):
        assert (flag in text) == (m in mistakes), (m, text)


def test_the_signs_come_from_a_real_fit_on_misread_data():
    # Simulated, then read with the pendulum's sign flipped: the energy fit is the same
    # least-squares problem with one column negated, so the coupling alone turns negative.
    t = np.linspace(0.0, 4.0, 4001)
    v = 3.0 * np.sign(np.sin(2 * np.pi * 0.7 * t))
    traj = sj.simulate(sj.qube_servo2(), t, v, q0=(0.0, np.pi - 0.2))
    q, qd = np.asarray(traj.q), np.asarray(traj.qd)
    flip = np.array([[1.0, -1.0]])
    wrong = sj.Trajectory(traj.t, q * flip + np.array([[0.0, 2 * np.pi]]), traj.v, qd * flip)
    with pytest.raises(sj.UnphysicalFitError, match=r"coupling = -.*--pendulum-sign -1"):
        sj.fit_energy(wrong)
    fit = sj.fit_energy(wrong, allow_unphysical=True)
    assert not fit.physical and fit.to_json()["physical"] is False
    assert fit.to_json()["violations"][0].startswith("coupling")
    theta = np.asarray(fit.theta)
    assert convention_flips(theta) == {"arm_sign": False, "pendulum_zero": False,
                                       "pendulum_sign": True}
    # exact velocities: the magnitudes are the truth's to the fit's accuracy
    assert np.allclose(np.abs(theta), TRUE, rtol=1e-4)


def test_damping_within_noise_of_zero_passes():
    theta = TRUE.copy()
    theta[5] = -1e-6
    assert not check_physical(theta).physical
    assert check_physical(theta, std=np.full(6, 1e-6)).physical  # one standard error below
    assert not check_physical(theta, std=np.full(6, 1e-7)).physical  # ten below
    report = check_physical(theta, std=np.full(6, 1e-7))
    assert "unmodelled effect" in report.describe() and "diagnose" in report.describe()


def test_mass_matrix_checked_at_the_visited_angles():
    theta = TRUE.copy()
    theta[2] = 1.01 * np.sqrt(theta[0] * theta[1])  # det M < 0 where cos^2 q2 = 1 only
    assert not check_physical(theta).physical
    assert check_physical(theta, q2=np.linspace(1.2, 1.9, 50)).physical  # near horizontal
    assert check_physical(theta, q2=np.array([0.0, 1.5])).violations[0].quantity == "mass matrix"


def test_a_delay_near_minus_half_a_sample_names_hold_continuous():
    # The diagnosis's signature of a continuous input read as held (-dt/2), said in flags.
    from sysid_jax._judge.diagnose import _hold_note

    row = lambda d: [{"name": "input_delay", "params": {"delay": {"value": d, "std": 1e-5}}}]  # noqa: E731
    assert "--hold continuous" in _hold_note(row(-0.49e-3), 1e-3, True)
    assert _hold_note(row(+2e-3), 1e-3, True) == "" and _hold_note(row(-2e-3), 1e-3, True) == ""
    assert _hold_note(row(-0.5e-3), 1e-3, False) == ""  # read as continuous already
