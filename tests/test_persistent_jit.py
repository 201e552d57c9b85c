"""`persistent_jit`: a traced program kept on disk gives filter_jit's results, is read back by a
new process (here: a new wrapper of the same function) without tracing, and is keyed by
everything its trace depends on. What it cannot keep (a host callback, a static value known
only by its address) runs as `eqx.filter_jit` does, tried once."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sysid_jax._jit import persistent
from sysid_jax._jit.persistent import SUBDIR, persistent_jit


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """JAX's compilation cache pointed at a fresh folder for the test (and restored)."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    monkeypatch.delenv("SYSID_JAX_PROGRAMS", raising=False)
    yield tmp_path / SUBDIR
    jax.config.update("jax_compilation_cache_dir", before)


class Box(eqx.Module):
    scale: jax.Array
    name: str = eqx.field(static=True)


TRACES = []


def _body(box: Box, x, power: int, *, shift=0.0):
    TRACES.append(power)
    y = box.scale * x**power + shift
    return {"y": y, "label": box.name, "sum": (jnp.sum(y), power)}


def _new():
    """A new wrapper of the same function: what a new process starts with."""
    return persistent_jit(_body)


def _files(folder):
    return sorted(p.name for p in folder.rglob("*.bin")) if folder.exists() else []


def test_a_kept_program_gives_filter_jits_result_and_is_read_back_without_tracing(cache):
    box, x = Box(jnp.asarray(2.0), "b"), jnp.linspace(0.0, 1.0, 5)
    want = eqx.filter_jit(_body)(box, x, 3, shift=0.5)
    TRACES.clear()
    got = _new()(box, x, 3, shift=0.5)
    assert TRACES == [3]  # traced once, to export
    assert len(_files(cache)) == 1
    TRACES.clear()
    again = _new()(box, x + 1.0, 3, shift=0.5)  # other values, same key: read from disk
    assert TRACES == []
    for out, ref_x in ((got, x), (again, x + 1.0)):
        ref = eqx.filter_jit(_body)(box, ref_x, 3, shift=0.5)
        np.testing.assert_array_equal(np.asarray(out["y"]), np.asarray(ref["y"]))
        assert out["label"] == "b" and out["sum"][1] == 3
        np.testing.assert_array_equal(np.asarray(out["sum"][0]), np.asarray(ref["sum"][0]))
    np.testing.assert_array_equal(np.asarray(got["y"]), np.asarray(want["y"]))


def test_every_static_value_shape_and_the_source_are_in_the_key(cache, monkeypatch):
    """Five keys, five programs; an edited source traces again and drops the old ones."""
    box, x = Box(jnp.asarray(2.0), "b"), jnp.ones(4)
    _new()(box, x, 2)
    _new()(box, x, 3)  # a static argument
    _new()(Box(jnp.asarray(2.0), "c"), x, 2)  # a static field
    _new()(box, jnp.ones(5), 2)  # a shape
    _new()(box, x, 2, shift=1.0)  # a static keyword
    assert len(_files(cache)) == 5
    monkeypatch.setattr(persistent, "fingerprint", lambda: "edited source, a new version")
    TRACES.clear()
    _new()(box, x, 2)
    assert TRACES == [2]  # traced again under the new source
    # ... into a folder of its own, and the old version's five programs are gone
    assert [p.name for p in cache.iterdir()] == ["edited source, a"]  # its first 16 characters
    assert len(_files(cache)) == 1


def test_under_an_outer_trace_it_is_filter_jit(cache):
    f = _new()
    out = jax.jit(lambda x: f(Box(jnp.asarray(1.0), "b"), x, 2)["y"])(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(out), [0.0, 1.0, 4.0])
    assert _files(cache) == []


def test_callbacks_and_addresses_fall_back_and_are_tried_once(cache):
    seen = []

    @persistent_jit
    def talks(x):
        jax.debug.callback(lambda v: seen.append(float(v)), jnp.sum(x))
        return 2 * x

    np.testing.assert_array_equal(np.asarray(talks(jnp.ones(2))), [2.0, 2.0])
    assert seen == [2.0]
    (marker,) = cache.rglob("*.bin")
    assert marker.read_bytes() == persistent._UNEXPORTABLE
    assert np.asarray(talks(jnp.ones(2))).tolist() == [2.0, 2.0] and seen == [2.0, 2.0]

    def apply(fn, x):
        return fn(x)

    f = persistent_jit(apply)
    assert np.asarray(f(jnp.sin, jnp.zeros(2))).tolist() == [0.0, 0.0]
    assert len(list(cache.rglob("*.bin"))) == 1  # a function's repr holds its address: not kept


def test_a_damaged_file_is_exported_again(cache):
    box, x = Box(jnp.asarray(2.0), "b"), jnp.ones(3)
    _new()(box, x, 2)
    (path,) = cache.rglob("*.bin")
    path.write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00junk")
    TRACES.clear()
    np.testing.assert_array_equal(np.asarray(_new()(box, x, 2)["y"]), [2.0, 2.0, 2.0])
    assert TRACES == [2] and path.read_bytes()[:8] != b"\x05\x00\x00\x00\x00\x00\x00\x00"


def test_off_without_a_compilation_cache_or_when_the_environment_says_so(cache, monkeypatch):
    monkeypatch.setenv("SYSID_JAX_PROGRAMS", "off")
    _new()(Box(jnp.asarray(2.0), "b"), jnp.ones(3), 2)
    monkeypatch.delenv("SYSID_JAX_PROGRAMS")
    jax.config.update("jax_compilation_cache_dir", None)
    _new()(Box(jnp.asarray(2.0), "b"), jnp.ones(3), 2)
    assert _files(cache) == []


@pytest.mark.slow
def test_a_shooting_fit_in_a_second_process_reads_its_programs_and_agrees(tmp_path):
    """The real case: a second process's fit traces nothing of the solve and gives the same
    estimate, bit for bit (the same program, compiled by the same XLA)."""
    script = textwrap.dedent("""
        import json, sys, jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_compilation_cache_dir", sys.argv[1])
        import sysid_jax as sj
        import numpy as np
        t = np.arange(2000) / 1000.0
        traj = sj.simulate(sj.qube_servo2(), t, sj.excitation.multisine(t, seed=3), q0=(0.0, 0.2))
        fit = sj.fit_shooting(traj, solver=sj.MultipleShooting(segment=0.5))
        print(json.dumps([float(v) for v in fit.theta]))
    """)
    def run():
        r = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout, {p.name: p.stat().st_mtime_ns for p in (tmp_path / SUBDIR).rglob("*.bin")}

    (first, kept), (second, after) = run(), run()
    assert {name.split("-")[0] for name in kept} >= {"solve", "refine_states", "final"}
    assert after == kept  # the second process wrote nothing: it exported (traced) nothing
    assert first == second
