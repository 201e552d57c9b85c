"""The physical-plausibility gate: which laws a parameter set breaks, and why."""

from __future__ import annotations

import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._model.advice import Cause, Setting
from sysid_jax._model.plausibility import check_physical, convention_flips
from sysid_jax.cli.flags import cause_in_flags, plausibility_in_flags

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
    # Python users read the library's argument names; the command line the same causes as flags.
    text, flags = report.describe(), plausibility_in_flags(report)
    for m, words, flag in (("arm_sign", "`arm_sign=-1` of `read_trajectory`", "`--arm-sign -1`"),
                           ("pendulum_sign", "`pendulum_sign=-1` of `read_trajectory`",
                            "`--pendulum-sign -1`"),
                           ("pendulum_zero", "the other `pendulum_zero` of `read_trajectory`",
                            "the other `--pendulum-zero`")):
        assert (words in text) == (m in mistakes), (m, text)
        assert (flag in flags) == (m in mistakes), (m, flags)
    assert "--" not in text
    assert all(isinstance(c, Cause) for c in report.causes)


def test_a_cause_keeps_its_settings_apart_from_its_text():
    theta = TRUE.copy()
    theta[[2, 4]] *= -1  # negative coupling and arm damping: swapped columns, among others
    report = check_physical(theta, std=np.full(6, 1e-9))
    (columns,) = [c for c in report.causes if "swapped" in c.text]
    assert columns.settings == ((Setting("columns", function="read_trajectory"),),)
    assert str(columns).endswith("check `columns` of `read_trajectory`")
    assert cause_in_flags(columns).endswith("check `--columns`")
    text, flags = report.describe(), plausibility_in_flags(report)
    assert "`diagnose`, or `fit_shooting` with the effects `input_delay` and `coulomb_arm`" in text
    assert ("`sysid-jax diagnose FILE`, or `fit --method shooting --estimate-delay --effects "
            "coulomb_arm`") in flags
    assert "try `fit_shooting`" in text and "try `--method shooting`" in flags
    with pytest.raises(ValueError, match="groups of `settings`"):
        Cause("two {} and {}", ((Setting("columns"),),))


@pytest.mark.statistical  # end to end: a real fit
def test_the_signs_come_from_a_real_fit_on_misread_data():
    # Simulated, then read with the pendulum's sign flipped: the energy fit is the same
    # least-squares problem with one column negated, so the coupling alone turns negative.
    t = np.linspace(0.0, 4.0, 4001)
    v = 3.0 * np.sign(np.sin(2 * np.pi * 0.7 * t))
    traj = sj.simulate(sj.qube_servo2(), t, v, q0=(0.0, np.pi - 0.2))
    q, qd = np.asarray(traj.q), np.asarray(traj.qd)
    flip = np.array([[1.0, -1.0]])
    wrong = sj.Trajectory(traj.t, q * flip + np.array([[0.0, 2 * np.pi]]), traj.v, qd * flip)
    words = r"coupling = -.*`pendulum_sign=-1` of `read_trajectory`"
    with pytest.raises(sj.exceptions.UnphysicalFitError, match=words) as e:
        sj.fit_energy(wrong)
    assert "`--pendulum-sign -1`" in plausibility_in_flags(e.value.plausibility)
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


def test_a_delay_near_minus_half_a_sample_suggests_a_continuous_input():
    # The diagnosis's signature of a continuous input read as held (-dt/2): a finding whose
    # setting the command line says as a flag, Python as an argument.
    from types import SimpleNamespace

    from sysid_jax._judge.findings import READ_CONTINUOUS, continuous_input

    def tests(delay):
        return [SimpleNamespace(name="input_delay",
                                params={"delay": {"value": delay, "std": 1e-5}})]

    found = continuous_input(tests(-0.49e-3), 1e-3, True)
    assert found is not None and found.setting == READ_CONTINUOUS
    assert continuous_input(tests(+2e-3), 1e-3, True) is None
    assert continuous_input(tests(-2e-3), 1e-3, True) is None
    assert continuous_input(tests(-0.5e-3), 1e-3, False) is None  # read as continuous already
