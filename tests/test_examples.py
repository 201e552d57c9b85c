"""Every example runs and its own assertions hold."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.statistical  # end to end, on the shared real logs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# Examples that take minutes run only with the slow marker. The real-log diagnosis (about two
# minutes) runs by default: issue 14 asks the suite to report its unexplained part. The
# shooting fit of the real logs (its default logs) is `test_shooting_converges_on_every_real_log`'s
# subset, kept for `-m slow` with it.
SLOW: set[str] = {"shooting_real_logs.py"}


@pytest.mark.parametrize(
    "script",
    [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW else p
     for p in sorted(EXAMPLES.glob("*.py"))],
    ids=lambda p: p.name,
)
def test_example_runs(script, tmp_path):
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                         text=True, timeout=900, env={**os.environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]


@pytest.mark.slow
def test_shooting_converges_on_every_real_log(tmp_path):
    # Issue 11, acceptance 4: `fit_shooting` converges on every shared log with a non-zero
    # input (the example's `--all` asserts it).
    script = EXAMPLES / "shooting_real_logs.py"
    out = subprocess.run([sys.executable, str(script), "--all"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=1800,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-4000:]
