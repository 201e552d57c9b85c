"""Every example runs and its own assertions hold."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# Examples that take minutes run only with the slow marker.
SLOW = {"diagnose_real_logs.py"}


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
