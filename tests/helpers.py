"""Shared problems and comparison helpers for the tests."""

from __future__ import annotations

import contextlib
from functools import cache
from pathlib import Path

import jax
import jaxtyping
import numpy as np

import sysid_jax as sj
from sysid_jax._data import excitation as excitation

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "furuta_macstepien"
COUNTS_PER_REV = 2048
QSTEP = 2 * np.pi / COUNTS_PER_REV


def tree_allclose(a, b, rtol=0.0, atol=0.0) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb)
    )


@contextlib.contextmanager
def spinning_thread():
    """A CPU-bound Python thread in this process while the block runs (it competes for the
    interpreter lock, as a busy notebook kernel's threads would)."""
    import threading

    stop = threading.Event()

    def spin():
        while not stop.is_set():
            pass

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    try:
        yield
    finally:
        stop.set()
        spinner.join()


def pausing_progress(pid: int, who: str, seconds: float = 0.2, after: float = 1.0):
    """A `record` progress callback that, once past `after` s of device time, pauses for
    `seconds` of wall time, as a loaded machine's scheduler may: the device's process `pid`
    alone (`who` = "device": stopped from a thread, the host running on), with the host
    ("machine": the callback waits meanwhile, as on a paused virtual machine), or the host
    alone ("host": the callback waits, `pid` runs on)."""
    import os
    import signal
    import threading
    import time

    def pause():
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            os.kill(pid, signal.SIGCONT)

    done = []

    def progress(rep):
        if rep.seconds > after and not done:
            done.append(rep.seconds)
            if who == "host":
                time.sleep(seconds)
            elif who == "machine":
                pause()
            else:
                threading.Thread(target=pause).start()

    return progress


@contextlib.contextmanager
def unchecked():
    """Run without the test run's jaxtyping/beartype checks (`--jaxtyping-packages` in
    pyproject.toml), as a user runs the library: for the tests of the library's own argument
    validation, whose messages a wrongly shaped or valued argument must reach. Anywhere else
    the annotations are checked."""
    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)


@cache
def reference_rig(seconds: float = 10.0, rate: float = 1000.0, kind: str = "swing"):
    """(true params, exact-velocity Trajectory) for the QUBE-like rig under a ZOH input."""
    params = sj.qube_servo2()
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    v = excitation.make(kind, t)
    return params, sj.simulate(params, t, v)


def quantised(traj: sj.Trajectory, step=QSTEP) -> sj.Trajectory:
    """Angles only, quantised like an encoder."""
    return sj.Trajectory(traj.t, sj.quantise(traj.q, step), traj.v, hold=traj.hold,
                         convention=traj.convention)


def rel_err(theta, true) -> np.ndarray:
    return np.asarray(theta).ravel() / np.asarray(true).ravel() - 1.0


def foreign_csv(path: Path, traj: sj.Trajectory) -> Path:
    """`traj` as a CSV with no convention or hold line: a file sysid_jax did not write, in the
    trajectory's own convention (angles, input; no velocities)."""
    data = np.column_stack([np.asarray(traj.t), np.asarray(traj.q), np.asarray(traj.v)])
    np.savetxt(path, data, delimiter=",", header="t,q1,q2,v", comments="")
    return path


@cache
def swingup(seed: int = 0, run: int = 0) -> sj.datasets.TwinRun:
    """`sj.datasets.swingup_twin`, once per session."""
    return sj.datasets.swingup_twin(seed, run=run)


@cache
def balance(seed: int = 0) -> sj.datasets.TwinRun:
    """`sj.datasets.balance_twin`, once per session."""
    return sj.datasets.balance_twin(seed)
