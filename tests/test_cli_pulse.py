"""No silence over 5 s on a terminal, from a cold compilation cache: the commands that compile
the most (`fit --method shooting`, `diagnose`, `design`) under a pseudo-terminal, every gap
between two writes measured."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import sys
import time

import numpy as np
import pytest

from sysid_jax._data.files import write_trajectory
from sysid_jax._model.trajectory import Trajectory

EXE = [sys.executable, "-m", "sysid_jax.cli"]


def _gaps(argv: list[str], cwd, env) -> tuple[int, float, str]:
    """Run `argv` on a pty: its status, the longest time between two writes (from the
    start to the exit) and what it wrote."""
    master, slave = pty.openpty()
    last = time.monotonic()
    proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    longest, out = 0.0, b""
    while True:
        ready, _, _ = select.select([master], [], [], 0.1)
        if ready:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            now = time.monotonic()
            longest, last, out = max(longest, now - last), now, out + chunk
        elif proc.poll() is not None:
            break
    longest = max(longest, time.monotonic() - last)
    os.close(master)
    return proc.wait(timeout=60), longest, out.decode(errors="replace")


@pytest.fixture
def run_csv(tmp_path):
    import sysid_jax as sj

    t = np.arange(1500) * 2e-3
    sim = sj.simulate(sj.qube_servo2(), t, sj.excitation.swing(t))
    return write_trajectory(tmp_path / "run.csv", Trajectory(
        t, sj.quantise(sim.q, counts_per_rev=2048), np.asarray(sim.v), hold="zoh"))


@pytest.mark.slow
@pytest.mark.parametrize("command", [
    ["fit", "run.csv", "--method", "shooting", "-o", "fit.json"],
    ["diagnose", "run.csv", "-o", "diag.json"],
    ["design", "--seconds", "2", "--rate", "500", "--limit", "5", "--arm-range", "1.5"]],
    ids=lambda c: c[0] + ("-shooting" if "shooting" in c else ""))
def test_no_silence_over_5_s_on_a_cold_terminal(command, run_csv, tmp_path):
    env = {**os.environ, "SYSID_JAX_CACHE": str(tmp_path / "empty-cache"),
           "MPLBACKEND": "Agg"}
    rc, longest, out = _gaps([*EXE, *command], tmp_path, env)
    assert rc == 0, out[-3000:]
    assert "starting" in out
    # The heartbeat speaks after 4 s of silence (pulse.EVERY); 5 s is the promise.
    assert longest <= 5.0, (longest, out[-3000:])
    if "compiling " in out:  # a named compilation, with the time it has taken
        assert "later runs load it from the cache" in out
