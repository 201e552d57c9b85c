"""One way into the data: every public entry point that takes data gives the same error for
the same malformed input (`sysid_jax._model.experiments`).

Run in a plain subprocess, as a user's session is: the test run's jaxtyping/beartype hook
(pyproject.toml) would otherwise answer a wrong type before the function's own check."""

import json
import subprocess
import sys

SCRIPT = r"""
import json
import jax
import numpy as np
import sysid_jax as sj

jax.config.update("jax_enable_x64", True)

p = sj.qube_servo2()
t = np.arange(200) * 1e-3
good = sj.simulate(p, t, np.sin(20 * t), q0=[0.0, np.pi])
short = sj.Trajectory(t[:5], np.zeros((5, 2)), np.ones(5))
malformed = {
    "empty list": [],
    "an array": np.zeros((100, 3)),
    "a list with a file name": [good, "run.csv"],
    "five samples": short,
}
entry = {
    "fit_energy": lambda d: sj.fit_energy(d),
    "fit_shooting": lambda d: sj.fit_shooting(d),
    "diagnose": lambda d: sj.diagnose(d),
    "validate": lambda d: sj.validate(p, d),
    "identifiability": lambda d: sj.identifiability(p, d),
    "energy_bootstrap": lambda d: sj.energy_bootstrap(d),
    "choose_velocity": lambda d: sj.choose_velocity(d),
    "detect_hold": lambda d: sj.detect_hold(d),
    "detect_convention": lambda d: sj.detect_convention(d),
}
out = {}
for case, data in malformed.items():
    for name, call in entry.items():
        try:
            call(data)
            out.setdefault(case, {})[name] = "no error"
        except Exception as e:  # noqa: BLE001
            out.setdefault(case, {})[name] = f"{type(e).__name__}: {e}"
print(json.dumps(out))
"""


def test_every_entry_point_gives_the_same_error_for_the_same_mistake():
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    expected = {
        "empty list": "ValueError: `data` holds no experiments.",
        "an array": "TypeError: `data` must be a Trajectory or a list of them, got a ndarray",
        "a list with a file name": "TypeError: experiment 1 of `data` is a str, not a "
                                   "Trajectory.",
        "five samples": "ValueError: experiment 0 of `data` has 5 samples; at least 10 are "
                        "needed.",
    }
    for case, start in expected.items():
        errors = out[case]
        assert len(errors) == 9
        wrong = {name: e for name, e in errors.items() if not e.startswith(start)}
        assert not wrong, (case, wrong)
        assert len(set(errors.values())) == 1, (case, errors)  # the same words from each


def test_detect_hold_ignores_the_hold_the_experiments_were_read_with():
    # detect_hold reads the hold from the data, so experiments read with different holds are
    # its input, not a mistake: the normaliser's one-hold rule is off there.
    import jax
    import numpy as np

    import sysid_jax as sj

    jax.config.update("jax_enable_x64", True)
    t = np.arange(2000) * 1e-3
    tr = sj.simulate(sj.qube_servo2(), t, 2.0 * np.sin(12 * t), q0=(0.0, np.pi))
    a = sj.Trajectory(tr.t, tr.q, tr.v, hold="zoh")
    b = sj.Trajectory(tr.t, tr.q, tr.v, hold="continuous")
    assert sj.detect_hold([a, b]) == sj.detect_hold([a, a])
