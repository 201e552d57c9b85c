"""The package's public surface: one export list (`__init__.pyi`), checked both ways, and docs
and examples that use nothing else."""

import ast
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
