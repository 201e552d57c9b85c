"""The shooting fit split over devices (`MultipleShooting(devices=...)`): the settings' checks,
the padding of the segments to a multiple of the devices, and the fit on 3 and 4 host devices
against the one-device fit, in a child process (the device count is fixed at JAX's start)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import sysid_jax as sj
from sysid_jax._estimate.shooting.layout import bucket, cut, segment_layout
from sysid_jax._estimate.shooting.sharding import segment_mesh
from sysid_jax._signals.velocity import as_setting

# The child: 8 twin runs of 1 s at 125 Hz (no delay, no friction: the six parameters alone),
# fitted from 5 % off on fixed 0.25 s linked segments, one solve (no warm-up, no restarts, no
# held-out windows) so that each device count compiles one set of programs. JAX's compilation
# cache is on, so that `persistent_jit` is live: the sharded calls must take its fallback
# (`eqx.filter_jit`) and keep no program of their own.
CHILD = r"""
import json, sys, tempfile
from pathlib import Path
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="sysid_jax_shard_"))
import numpy as np
import sysid_jax as sj
from sysid_jax._jit.persistent import directory

runs = sj.datasets.qube_twin(8, seconds=1.0, delay=0.0, friction=0.0)
start = sj.FurutaParams.from_vector(1.05 * np.asarray(sj.qube_servo2().to_vector()))
out = []
for n in [int(c) for c in sys.argv[1].split(",")]:
    solver = sj.MultipleShooting(segment=0.25, warmup=None, restarts=0, objective="linked",
                                 holdout=0.0, substeps=1, throw=False,
                                 devices=None if n == 1 else jax.devices()[:n])
    fit = sj.fit_shooting(runs, start, solver=solver)
    kept = sorted(p.name for p in directory().rglob("*.bin"))
    out.append({"devices": n, "theta": [float(x) for x in fit.theta],
                "cost": float(fit.cost), "continuity_rms": float(fit.continuity_rms),
                "states": np.asarray(fit.segment_states).tolist(), "steps": int(fit.n_steps),
                "converged": bool(fit.converged), "programs": kept})
print("RESULT " + json.dumps(out))
"""


def _child(counts: str) -> list[dict]:
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_ENABLE_X64": "1"}
    proc = subprocess.run([sys.executable, "-c", CHILD, counts], env=env, capture_output=True,
                          text=True, timeout=600)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    assert proc.returncode == 0 and line is not None, proc.stderr[-3000:]
    return json.loads(line[7:])


def _agree(one: dict, many: dict) -> None:
    # Each device does the one-device fit's arithmetic on its own segments; only the order of
    # the sums over segments (the parameter-sized Gauss-Newton blocks, the cost) differs, by a
    # round-off of ~1e-15 relative, which each of the 10 Levenberg-Marquardt steps (a solve
    # of the reduced system) may amplify by its conditioning. Measured: 6e-15 (4 devices)
    # and 9e-15 (3) in the parameters. 1e-10 leaves that amplification a wide margin, while
    # a mistake in the padding or the sums (a lost segment, a doubled link) moves the
    # parameters by far more.
    assert many["steps"] == one["steps"] and many["converged"] == one["converged"]
    theta, ref = np.asarray(many["theta"]), np.asarray(one["theta"])
    assert np.max(np.abs(theta / ref - 1)) < 1e-10, (theta, ref)
    assert many["cost"] == pytest.approx(one["cost"], rel=1e-10)  # measured 2e-14 to 5e-14
    # The defects (4e-5 rad) are differences of states ~1 rad: the cancellation makes their
    # round-off ~1e5 times larger relative (measured 1e-11 to 1.2e-10).
    assert many["continuity_rms"] == pytest.approx(one["continuity_rms"], rel=1e-8)
    # The states of the layout's segments, none of the padding's (angles ~1 rad, velocities
    # ~10 rad/s: measured 3e-14 apart).
    assert np.shape(many["states"]) == np.shape(one["states"])
    np.testing.assert_allclose(many["states"], one["states"], rtol=0, atol=1e-9)
    # The sharded calls went through `eqx.filter_jit`: no program kept beyond the first fit's.
    assert many["programs"] == one["programs"]


@pytest.mark.statistical  # ~50 s on two cores: two fits, each compiling its programs
def test_three_devices_with_padding_match_one():
    # 8 runs of 1 s cut into 32 segments of 0.25 s (a bucket size: no padding on one device);
    # on 3 devices one empty segment pads them to 33.
    one, three = _child("1,3")
    assert one["programs"], "the one-device fit should keep its programs (persistent_jit)"
    _agree(one, three)


@pytest.mark.slow  # ~50 s
def test_four_devices_match_one():
    one, four = _child("1,4")
    _agree(one, four)


def test_devices_setting_is_checked():
    assert sj.MultipleShooting().devices is None
    assert sj.MultipleShooting(devices="all").devices == "all"
    assert sj.MultipleShooting(devices=jax.devices()).devices == tuple(jax.devices())
    with pytest.raises(ValueError, match="`devices` must be None, 'all'"):
        sj.MultipleShooting(devices="gpu")
    with pytest.raises(TypeError, match="non-empty sequence of jax devices"):
        sj.MultipleShooting(devices=())
    with pytest.raises(TypeError, match="must hold jax devices"):
        sj.MultipleShooting(devices=[0, 1])
    with pytest.raises(ValueError, match="names a device twice"):
        sj.MultipleShooting(devices=jax.devices() * 2)
    with pytest.raises(TypeError, match="now a setting of `solver`"):
        sj.fit_shooting(sj.datasets.qube_twin(1, seconds=1.0), devices="all")
    # "all" on a machine with one device is the one-device program, no mesh.
    if len(jax.devices()) == 1:
        assert segment_mesh("all") is None
    assert segment_mesh(None) is None
    assert segment_mesh(tuple(jax.devices())).size == len(jax.devices())


def test_padding_to_the_devices_adds_only_empty_segments():
    runs = sj.datasets.qube_twin(3, seconds=1.0, delay=0.0, friction=0.0)
    layout = segment_layout(runs, 1 / 125, max_seconds=0.25, growth=None)
    velocity = as_setting("savgol")
    alone = cut(runs, layout, 0, velocity)
    split = cut(runs, layout, 0, velocity, multiple=5)
    rows = split.w.shape[0]
    assert rows % 5 == 0 and rows >= bucket(layout.n_segments) == alone.w.shape[0]
    assert split.n_real == alone.n_real == layout.n_segments and split.n_ang == alone.n_ang
    for name in ("t", "vext", "q", "w", "X0", "duration"):
        a, b = getattr(alone, name), getattr(split, name)
        np.testing.assert_array_equal(b[: a.shape[0]], a)  # the same rows, in order
    assert not split.w[alone.w.shape[0]:].any()  # the new rows carry no angles ...
    assert not split.duration[alone.w.shape[0]:].any()  # ... and no time (so no link)
