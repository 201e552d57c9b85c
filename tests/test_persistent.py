"""`persistent_jit` across processes and upgrades: a second process reads the program the first
one kept, and a changed library version or source file is a new key, so a stale program is never
loaded. (The key's other parts, fallbacks and damaged files: tests/test_persistent_jit.py.)"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sysid_jax._jit import persistent
from sysid_jax._jit.persistent import SUBDIR, fingerprint, persistent_jit


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """JAX's compilation cache in a fresh folder, and a fingerprint computed afresh (as a new
    process would) before and after the test."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    monkeypatch.delenv("SYSID_JAX_PROGRAMS", raising=False)
    fingerprint.cache_clear()
    yield tmp_path / "jax" / SUBDIR
    jax.config.update("jax_compilation_cache_dir", before)
    fingerprint.cache_clear()  # after monkeypatch has undone the fakes: the real one again


TRACES = []


def _body(x, power: int):
    TRACES.append(power)
    return jnp.cumsum(jnp.sin(x) ** power)


def _kept(folder):
    """{fingerprint folder/file name: modification time} of the kept programs."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*.bin")}


def _fresh_call():
    """Call `_body` through a new wrapper (what a new process starts with); returns what it
    traced: nothing where the program was read back from disk."""
    TRACES.clear()
    x = jnp.linspace(0.0, 1.0, 7)
    out = persistent_jit(_body)(x, 3)
    traced = list(TRACES)
    # The same jaxpr compiled by the same XLA on the same device: the same floating-point
    # operations, so the result is bit for bit filter_jit's.
    np.testing.assert_array_equal(np.asarray(out), np.asarray(eqx.filter_jit(_body)(x, 3)))
    return traced


CHILD = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    import equinox as eqx
    import jax.numpy as jnp
    from sysid_jax._jit.persistent import persistent_jit

    traces = []

    def body(x, power):
        traces.append(power)
        return jnp.cumsum(jnp.sin(x) ** power)

    x = jnp.linspace(0.0, 1.0, 7)
    got = persistent_jit(body)(x, 3)
    kept_traces = len(traces)
    want = eqx.filter_jit(body)(x, 3)
    print(json.dumps({"traces": kept_traces, "got": got.tolist(), "want": want.tolist()}))
""")


def test_a_second_process_loads_the_kept_program_and_agrees_with_filter_jit(cache):
    env = {k: v for k, v in os.environ.items() if k != "SYSID_JAX_PROGRAMS"}

    def child():
        r = subprocess.run([sys.executable, "-c", CHILD, str(cache.parent)], env=env,
                           capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
        assert r.returncode == 0, r.stderr[-2000:]
        return json.loads(r.stdout.splitlines()[-1]), _kept(cache)

    (first, kept), (second, after) = child(), child()
    assert first["traces"] == 1 and len(kept) == 1  # traced once, to export, and kept
    assert second["traces"] == 0  # read back: the function body never ran
    assert after == kept  # and nothing exported again
    for out in (first, second):  # the same program compiled by the same XLA: bit for bit
        assert out["got"] == out["want"]
    assert second["got"] == first["got"]


def test_a_changed_library_version_is_a_new_key(cache, monkeypatch):
    assert _fresh_call() == [3]
    assert _fresh_call() == []  # read back, same versions
    old, kept = fingerprint(), _kept(cache)
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version",
                        lambda name: "999.0" if name == "equinox" else real(name))
    fingerprint.cache_clear()  # a new process, after the upgrade
    assert fingerprint() != old
    assert _fresh_call() == [3]  # traced again, not loaded
    new = _kept(cache)
    assert len(new) == 1 and not set(new) & set(kept)  # in a folder of its own; the old gone
    assert next(iter(new)).startswith(fingerprint()[:16])


def test_a_changed_source_file_is_a_new_key(cache, monkeypatch, tmp_path):
    tree = tmp_path / "sysid_jax"
    shutil.copytree(persistent._SOURCE, tree, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(persistent, "_SOURCE", tree)
    fingerprint.cache_clear()
    assert _fresh_call() == [3]
    old, kept = fingerprint(), _kept(cache)
    with open(tree / "_simulate" / "predict.py", "a") as f:  # one line, even a comment
        f.write("# an edit\n")
    assert _fresh_call() == []  # this process read it once
    fingerprint.cache_clear()  # a new process, after the edit
    assert fingerprint() != old
    assert _fresh_call() == [3]  # traced again, not loaded
    new = _kept(cache)
    assert len(new) == 1 and not set(new) & set(kept)
