"""The package's public surface: one export list (`__init__.pyi`), checked both ways, and docs
and examples that use nothing else."""

import ast
import inspect
import re
import subprocess
import sys
from pathlib import Path

import jaxtyping
import numpy as np
import pytest

import sysid_jax as sj

ROOT = Path(__file__).resolve().parents[1]
STUB = ROOT / "src" / "sysid_jax" / "__init__.pyi"
DOCS = [ROOT / "README.md", *sorted((ROOT / "examples").glob("*.py"))]


def _stub_names() -> set[str]:
    tree = ast.parse(STUB.read_text())
    return {a.name for node in tree.body if isinstance(node, ast.ImportFrom) for a in node.names}


def test_the_list_and_the_package_agree_both_ways():
    listed = _stub_names()
    assert set(sj.__all__) == listed  # what the runtime exports is the list...
    public = {n for n in dir(sj) if not n.startswith("_")}
    assert public == listed  # ...and nothing public that the list does not name


def test_every_export_resolves_to_the_module_the_list_names():
    tree = ast.parse(STUB.read_text())
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                obj = getattr(sj, alias.name)
                home = getattr(obj, "__module__", None)
                if home is not None and callable(obj):
                    assert home == f"sysid_jax.{node.module}", (alias.name, home)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_docs_and_examples_use_only_the_public_api(path):
    text = path.read_text()
    assert not re.search(r"sysid_jax\._|from sysid_jax import _", text), path
    used = set(re.findall(r"\bsj\.([A-Za-z_]\w*)", text))
    assert used <= set(sj.__all__) | {"__version__"}, used - set(sj.__all__)
    for names in re.findall(r"from sysid_jax import (\([^)]*\)|[^\n]*)", text):
        imported = {n.strip() for n in names.strip("()").split(",") if n.strip()}
        assert imported <= set(sj.__all__) | {"cli"}, imported - set(sj.__all__)


def test_import_does_not_pull_in_jax():
    # `sysid-jax --help` and the file/serial modules must not pay for importing JAX.
    code = "import sys, sysid_jax, sysid_jax.cli; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_annotations_are_checked_in_the_test_run():
    # pyproject.toml's `--jaxtyping-packages=sysid_jax,beartype.beartype` instruments every
    # module of the package at import: a wrongly shaped argument to an annotated public
    # function fails its jaxtyping annotation before the body runs ...
    p = sj.qube_servo2()
    with pytest.raises(jaxtyping.TypeCheckError, match="parameter 'q'"):
        sj.energy(p, np.zeros((10, 3)), np.zeros((10, 3)))
    # ... and the shape names bind across arguments: `q` and `qd` are both "*time 2".
    with pytest.raises(jaxtyping.TypeCheckError, match="parameter 'qd'"):
        sj.energy(p, np.zeros((10, 2)), np.zeros((9, 2)))
    # A wrong type (beartype) too, on an equinox module's fields.
    with pytest.raises(jaxtyping.TypeCheckError, match="parameter 'hold'"):
        sj.Trajectory(np.arange(3.0), np.zeros((3, 2)), np.zeros(3), hold="linear")
    sj.energy(p, np.zeros((10, 2)), np.zeros((10, 2)))  # while right shapes pass


# ------------------------------------------------------------------- the house's rules

SRC = ROOT / "src" / "sysid_jax"
MODULES = sorted(SRC.rglob("*.py"))
MAX_NAMES = 60
MAX_LINES = 500
#: The recorder's report stays a frozen dataclass: the recorder imports no JAX (its real-time
#: loop starts without JAX's import, tests/test_hardware.py), and equinox imports JAX.
NOT_EQUINOX = {"RecordReport"}


def _rel(path: Path) -> str:
    return str(path.relative_to(SRC))


def test_at_most_sixty_public_names():
    assert len(sj.__all__) <= MAX_NAMES, sorted(sj.__all__)


@pytest.mark.parametrize("path", MODULES, ids=_rel)
def test_no_module_over_500_lines(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{_rel(path)} has {n} lines; split it by job"


def test_no_module_imports_another_modules_private_name():
    offenders = []
    for path in MODULES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                offenders += [f"{_rel(path)}: {node.module}.{a.name}" for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")]
    assert not offenders, offenders


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


def test_no_command_line_flags_below_the_command_line():
    # Lower layers return what they found (a cause, the setting to change); `cli/` says it
    # as a flag and Python users read argument names.
    found = [f"{_rel(p)}:{i}: {m.group()}" for p in MODULES if "cli" not in p.parts
             for i, line in enumerate(p.read_text().splitlines(), 1)
             for m in FLAG.finditer(line)]
    assert not found, found


def _public_callables():
    for space in (sj, sj.datasets, sj.rig, sj.effects):
        for name in space.__all__:
            obj = getattr(space, name)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                yield name, obj


def test_every_result_is_an_equinox_module():
    import equinox as eqx

    results = set()
    for name, obj in _public_callables():
        if inspect.isfunction(obj):
            results.update(_returned_classes(obj))
        elif not issubclass(obj, (BaseException, str)) and obj.__module__.startswith("sysid_jax"):
            if name.endswith(("Fit", "Report", "Choice", "Validation", "Diagnosis", "Design",
                              "Identifiability", "Plausibility", "Bootstrap", "Run", "Model")):
                results.add(obj)
    results = {t for t in results if t.__module__.startswith("sysid_jax")}
    assert len(results) >= 15, results  # the scan found the results, not nothing
    plain = sorted(t.__name__ for t in results
                   if not issubclass(t, eqx.Module) and t.__name__ not in NOT_EQUINOX)
    assert not plain, plain


def _returned_classes(fn):
    """The classes a function's return annotation names (annotations are strings here:
    `from __future__ import annotations`), looked up in its module."""
    fn = inspect.unwrap(fn)
    ann = fn.__annotations__.get("return")
    names = re.findall(r"\b[A-Z]\w*", ann) if isinstance(ann, str) else []
    found = (fn.__globals__.get(n) for n in names)
    return [c for c in found if inspect.isclass(c)]


DOTTED = re.compile(r"\bsysid_jax((?:\.\w+)+)")


def test_names_in_docstrings_exist():
    # A reference to `sysid_jax.x.y` in the source names a module or object that exists.
    import importlib

    stale = []
    for path in MODULES:
        for m in DOTTED.finditer(path.read_text()):
            parts = ["sysid_jax", *m.group(1).strip(".").split(".")]
            obj, i = None, len(parts)
            while i >= 1:
                try:
                    obj = importlib.import_module(".".join(parts[:i]))
                    break
                except ImportError:
                    i -= 1
            for attr in parts[i:]:
                obj = getattr(obj, attr, None)
            if obj is None:
                stale.append(f"{_rel(path)}: {m.group()}")
    assert not stale, sorted(set(stale))
