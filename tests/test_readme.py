"""The README's code runs as written: every ```python block, in order, in one fresh
interpreter (later blocks use what earlier ones made), and every ```bash block after the two
set-up commands, line by line, in a fresh folder. Blocks that need a rig or the reader's own
files are ```shell and are not run."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.M | re.S)


def blocks(kind: str) -> list[str]:
    return [body for lang, body in FENCE.findall(README.read_text()) if lang == kind]


def test_the_readme_starts_with_the_two_setup_commands():
    setup = blocks("bash")[:2]
    assert "sysid-jax demo" in setup[0] and "python -m pytest" in setup[1]


@pytest.mark.slow
def test_python_blocks_run_as_written(tmp_path):
    code = "\n\n".join(blocks("python"))
    assert "qube_twin" in code  # the blocks make the data they use
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=1500, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "EnergyFit (energy fit): converged" in proc.stdout
    assert (tmp_path / "fit.json").is_file()


@pytest.mark.slow
def test_bash_blocks_run_on_demo_data(tmp_path):
    exe = Path(sys.executable).parent / "sysid-jax"
    lines = [ln.split("#", 1)[0].strip() for body in blocks("bash")[2:]
             for ln in body.splitlines()]
    lines = [ln for ln in lines if ln]
    assert lines and all(ln.startswith("sysid-jax ") for ln in lines), lines
    for line in lines:
        argv = shlex.split(line)
        proc = subprocess.run([str(exe), *argv[1:]], cwd=tmp_path, capture_output=True,
                              text=True, timeout=900, stdin=subprocess.DEVNULL,
                              env={**os.environ, "MPLBACKEND": "Agg"})
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-2000:]}"
    assert (tmp_path / "joint.json").is_file() and (tmp_path / "sysid_demo").is_dir()
