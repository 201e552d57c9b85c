"""`persistent_jit`: an `eqx.filter_jit` whose traced program outlives the process.

Where JAX's persistent compilation cache is on, a decorated function's program is exported once
per machine, keyed by the function, this package's source fingerprint, the backend, the x64 flag
and the arguments' structure, static values, shapes and dtypes, and later processes read it back.
What cannot be keyed or exported goes through `eqx.filter_jit`; results are identical to it.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

SUBDIR = "sysid_jax_programs"
_PACKAGES = ("jax", "jaxlib", "equinox", "diffrax", "optimistix", "lineax")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_UNEXPORTABLE = b"unexportable"
_ANY_CUSTOM_CALL = (jax.export.DisabledSafetyCheck.custom_call("ALL"),)
_CALLBACK = re.compile(r"custom_call @\w*callback")
_SOURCE = Path(__file__).resolve().parents[1]  # the tree `fingerprint` reads (tests point it away)


@functools.cache
def fingerprint() -> str:
    """A digest of this package's source files and of the versions it traces with; read once
    per process."""
    h = hashlib.sha256()
    for path in sorted(_SOURCE.rglob("*.py")):
        h.update(str(path.relative_to(_SOURCE)).encode())
        h.update(path.read_bytes())
    for name in _PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=none".encode())
    return h.hexdigest()


def directory() -> Path | None:
    """Where programs are kept: a folder of JAX's compilation cache; None when that is off,
    or when the environment sets `SYSID_JAX_PROGRAMS=off` (to measure without it)."""
    where = jax.config.jax_compilation_cache_dir
    if not where or os.environ.get("SYSID_JAX_PROGRAMS", "").strip().lower() in ("off", "0"):
        return None
    return Path(where) / SUBDIR


class _Leaf:
    """Stands for an output array in a pickled output structure."""


def _is_leaf(x) -> bool:
    return isinstance(x, _Leaf)


class _Entry(eqx.Module):
    """A program read back or exported: its compiled call, and the output's structure."""

    call: Callable = eqx.field(static=True)
    template: Any = eqx.field(static=True)

    def __call__(self, leaves):
        out = iter(self.call(*leaves))
        parts, treedef = jax.tree_util.tree_flatten(self.template, is_leaf=_is_leaf)
        return jax.tree_util.tree_unflatten(
            treedef, [next(out) if _is_leaf(p) else p for p in parts])


class _Persistent:
    """The decorated function (docs/design/cli.md)."""

    def __init__(self, fn: Callable):
        self._fn = fn
        self._jit = eqx.filter_jit(fn)
        self._entries: dict = {}  # in-process key -> _Entry, or None (use `_jit`)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        where = directory()
        if where is None:
            return self._jit(*args, **kwargs)
        dyn, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dyn)
        device = jax.devices()[0]
        if not all(_on(x, device) for x in leaves):  # traced, or placed elsewhere
            return self._jit(*args, **kwargs)
        avals = tuple((x.shape, str(x.dtype), bool(getattr(x, "weak_type", False)))
                      for x in leaves)
        s_leaves, s_def = jax.tree_util.tree_flatten(static)
        try:
            key = (treedef, s_def, tuple(s_leaves), avals, where, jax.config.jax_enable_x64)
            entry = self._entries.get(key, False)
        except TypeError:  # an unhashable static value: filter_jit would refuse it too
            return self._jit(*args, **kwargs)
        if entry is False:
            entry = self._entries[key] = self._load(where, leaves, treedef, static, avals,
                                                    device)
        if entry is None:
            return self._jit(*args, **kwargs)
        return entry(leaves)

    # -------------------------------------------------------------------- disk

    def _name(self, treedef, static, avals) -> str | None:
        """The file name of a program, or None when its key would not be stable."""
        text = repr((str(treedef), str(jax.tree_util.tree_structure(static)),
                     [repr(x) for x in jax.tree_util.tree_leaves(static)], avals))
        if _ADDRESS.search(text):
            return None
        h = hashlib.sha256()
        for part in (self._fn.__module__, self._fn.__qualname__, fingerprint(),
                     jax.default_backend(), str(jax.config.jax_enable_x64), text):
            h.update(part.encode())
            h.update(b"\0")
        return f"{self._fn.__qualname__.strip('_')}-{h.hexdigest()[:32]}"

    def _load(self, where: Path, leaves, treedef, static, avals, device) -> _Entry | None:
        name = self._name(treedef, static, avals)
        if name is None:
            return None
        path = where / fingerprint()[:16] / f"{name}.bin"
        try:
            blob = path.read_bytes()
        except OSError:
            blob = None
        if blob == _UNEXPORTABLE:
            return None
        if blob is not None:
            try:
                size = int.from_bytes(blob[:8], "little")
                template = pickle.loads(blob[8:8 + size])
                exported = jax.export.deserialize(bytearray(blob[8 + size:]))
                return _Entry(_compiled(exported, device), template)
            except Exception:  # a damaged or foreign file: export again over it
                pass
        return self._export(path, leaves, treedef, static, avals, device)

    def _export(self, path: Path, leaves, treedef, static, avals, device) -> _Entry | None:
        box = []

        def flat(*arrays):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(treedef, arrays), static)
            out_dyn, out_static = eqx.partition(self._fn(*args, **kwargs), eqx.is_array)
            out, out_def = jax.tree_util.tree_flatten(out_dyn)
            box.append(eqx.combine(
                jax.tree_util.tree_unflatten(out_def, [_Leaf() for _ in out]), out_static,
                is_leaf=_is_leaf))
            return out

        specs = [jax.ShapeDtypeStruct(s, d, weak_type=w) for s, d, w in avals]
        try:
            # Custom calls (LAPACK's, say) are stable within one jaxlib, which the key holds;
            # a host callback refers to this process's Python objects, so it is refused.
            exported = jax.export.export(jax.jit(flat), disabled_checks=_ANY_CUSTOM_CALL)(
                *specs)
            if _CALLBACK.search(exported.mlir_module()):
                raise ValueError("a host callback cannot be kept")
            blob_template = pickle.dumps(box[-1])
            blob = (len(blob_template).to_bytes(8, "little") + blob_template
                    + bytes(exported.serialize()))
        except Exception:  # callbacks, unpicklable outputs: trace it as before, from now on
            _write(path, _UNEXPORTABLE)
            return None
        _write(path, blob)
        return _Entry(_compiled(exported, device), box[-1])


def _on(x, device) -> bool:
    """Whether an argument is a concrete array on `device` alone (or a NumPy array)."""
    if isinstance(x, jax.core.Tracer):
        return False
    if isinstance(x, jax.Array):
        return x.sharding.device_set == {device}
    return True


def _compiled(exported, device):
    """The exported program, jitted with every input on `device`: an argument committed to
    the device (a fit's own output) and one that is not (fresh from NumPy) then share one
    compiled program instead of lowering it twice."""
    return jax.jit(exported.call, in_shardings=jax.sharding.SingleDeviceSharding(device))


def _write(path: Path, blob: bytes) -> None:
    """Write atomically; a cache that cannot be written is skipped with a warning, once."""
    try:
        if not path.parent.exists():  # this source's first program: drop other versions'
            path.parent.mkdir(parents=True, exist_ok=True)
            for old in path.parent.parent.iterdir():
                if old.is_dir() and old != path.parent:
                    shutil.rmtree(old, ignore_errors=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError as e:
        _warn_once(f"sysid_jax could not keep a traced program in {path.parent} ({e}); "
                   "later runs will trace it again.")


@functools.cache
def _warn_once(message: str) -> None:
    warnings.warn(message, stacklevel=3)


def persistent_jit(fn: Callable) -> Callable:
    """`eqx.filter_jit(fn)`, with the traced program kept on disk where JAX's compilation
    cache is on (docs/design/cli.md)."""
    return _Persistent(fn)


__all__ = ["directory", "fingerprint", "persistent_jit"]
