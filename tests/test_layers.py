"""The package's layering: each folder imports only from the folders below it, and no module
imports itself back, imports inside functions included.

The order is the data flow (README, "Layout"). It is read from the source with `ast`, so an
import hidden in a function body counts as much as one at the top.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "sysid_jax"

# Lowest first. A module may import from its own folder and from any folder before it.
LAYERS = ("_jit", "_model", "_data", "_rig", "_signals", "_simulate", "_estimate", "_judge",
          "_design", "_report", "cli")
TOP = "sysid_jax"  # the public surface: only the command line may use it
#: The one downward-facing exception: the diagnosis's result says itself in words and JSON
#: through the report layer, imported when asked (`Diagnosis.to_json`, inside the method), so
#: that the judging layer holds data and `_report` holds every sentence.
RENDERS = {("sysid_jax._judge.diagnose", "sysid_jax._report.diagnosis_json")}
#: Public submodules beside `__init__.py`: re-exports of the layers' names, nothing else.
PUBLIC = {"datasets.py", "effects.py", "exceptions.py", "excitation.py", "rig.py"}


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([TOP, *parts])


def _targets(root: Path, path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every import of the package in `path`, at any depth."""
    name = _module_name(root, path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod == TOP or mod.startswith(TOP + "."):
                if mod == TOP or node.module is None:  # `from . import x`: x may be a module
                    out.extend((node.lineno, f"{mod}.{a.name}") for a in node.names)
                else:
                    out.append((node.lineno, mod))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names
                       if a.name == TOP or a.name.startswith(TOP + "."))
    return out


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def _modules(root: Path) -> dict[str, Path]:
    return {_module_name(root, p): p for p in sorted(root.rglob("*.py"))}


def layering_violations(root: Path) -> list[str]:
    """Each import, in `root` (a copy of src/sysid_jax), that points up the layers."""
    bad = []
    known = _modules(root)
    for name, path in known.items():
        src = _layer(name)
        if src is None:  # the package's own __init__: re-exports only, checked below
            continue
        for line, target in _targets(root, path):
            if (name, target) in RENDERS:
                continue
            dst = _layer(target)
            where = f"{path.relative_to(root)}:{line}"
            if dst is None:
                if target in known or target == TOP:  # the top-level package itself
                    if src != "cli":
                        bad.append(f"{where} imports the public `sysid_jax` from a layer")
                elif target.rsplit(".", 1)[0] == TOP:  # `from .. import x` of a non-module
                    if src != "cli":
                        bad.append(f"{where} imports `{target}` from the top-level package")
                continue
            if LAYERS.index(dst) > LAYERS.index(src):
                bad.append(f"{where}: {src} imports {target}, a higher layer ({dst})")
    return bad


def import_cycles(root: Path) -> list[list[str]]:
    """The import cycles between modules of `root` (function-level imports included)."""
    known = _modules(root)

    def resolve(target: str) -> str | None:
        while target and target not in known:  # `from .m import name`: the module is m
            target = target.rpartition(".")[0]
        return target or None

    graph = {m: {r for _, t in _targets(root, p)
                 if (r := resolve(t)) and r != m and (m, r) not in RENDERS}
             for m, p in known.items()}
    # a package's __init__ is imported with any of its modules; it is empty in the layers
    cycles, state, stack = [], {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return cycles


def test_every_folder_is_a_layer():
    folders = {p.name for p in SRC.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(LAYERS)
    stray = {p.name for p in SRC.glob("*.py")} - {"__init__.py"} - PUBLIC
    assert not stray, f"modules outside the layers: {stray}"


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_public_submodules_only_re_export(name):
    tree = ast.parse((SRC / name).read_text())
    body = [n for n in tree.body
            if not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant))]
    assert all(isinstance(n, ast.ImportFrom) and n.level == 1 and n.module.startswith("_")
               or isinstance(n, ast.Assign) and n.targets[0].id == "__all__" for n in body), name


def test_no_layer_imports_a_higher_one():
    assert layering_violations(SRC) == []


def test_no_import_cycles():
    assert import_cycles(SRC) == []


def test_layer_packages_re_export_nothing():
    # An __init__ that imported its modules would make `import sysid_jax._model.trajectory`
    # pull in the whole folder (and JAX with it).
    for folder in LAYERS[:-1]:
        assert (SRC / folder / "__init__.py").read_text().strip() == "", folder


# ------------------------------------------------------------------ the checks checked


@pytest.fixture
def copy(tmp_path):
    root = tmp_path / "sysid_jax"
    shutil.copytree(SRC, root, ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text() + "\n" + text + "\n")


@pytest.mark.parametrize("line", [
    "from .._judge.validate import validate",            # at the top, a relative import
    "def f():\n    from .._estimate import shooting",    # hidden in a function
    "import sysid_jax._report.demo_figure",              # absolute
    "from .. import fit_energy",                         # the public surface, from a layer
])
def test_layering_check_catches_an_upward_import(copy, line):
    _append(copy / "_model" / "effects.py", line)
    found = layering_violations(copy)
    assert len(found) == 1 and found[0].startswith("_model/effects.py:"), found


def test_layering_check_allows_downward_and_sideways_imports(copy):
    _append(copy / "_judge" / "where.py",
            "from .._model.model import Model\nfrom . import validate")
    assert layering_violations(copy) == []


def test_cycle_check_catches_a_cycle_in_one_layer(copy):
    # _model.model imports _model.effects; the reverse, inside a function, closes a cycle.
    _append(copy / "_model" / "effects.py", "def f():\n    from .model import Model")
    cycles = import_cycles(copy)
    assert any(set(c) == {"sysid_jax._model.effects", "sysid_jax._model.model"} for c in cycles)
