"""What the commands share: the user-facing error, printing, the files-written record, the
file-reading flags and the `--params` reader.

Standard library only at module level (`sysid-jax --help` must not import JAX).
"""

from __future__ import annotations

import contextlib
import json
import warnings
from pathlib import Path

from .._model.tables import table  # noqa: F401  (the commands print their tables with it)

PROG = "sysid-jax"


class CliError(ValueError):
    """A user-facing error: printed as `sysid-jax: error: <message>`, exit status 2."""


#: The files this run of `main` has written so far (what an interrupt leaves behind).
WRITTEN: list[str] = []


def one_line(exc: BaseException) -> str:
    """`exc` as one line (an `OSError` as "file: reason")."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror.lower()}"
    return " ".join(str(exc).split()) or type(exc).__name__


def out_of_memory(exc: BaseException) -> bool:
    """Python's `MemoryError`, or XLA's (a `JaxRuntimeError` saying RESOURCE_EXHAUSTED)."""
    return isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc)


@contextlib.contextmanager
def warnings_held(hold: bool = True):
    """Hold the warnings raised in the block and show them when it ends well; drop them when
    it raises, so that a failure stays one line on stderr (`hold=False`: show them at once)."""
    if not hold:
        yield
        return
    with warnings.catch_warnings(record=True) as caught:
        yield
    for w in caught:
        warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def written(path) -> Path:
    """Remember that `path` was written (for the interrupt message); returns it."""
    if str(path) not in WRITTEN:
        WRITTEN.append(str(path))
    return Path(path)


def replacing(path) -> str:
    """" (replacing the file that was there)" where `path` existed before this run, else ""."""
    return " (replacing the file that was there)" if str(path) in REPLACING else ""


def wrote(path) -> None:
    """Say that `path` was written (and remember it), and whether it replaced a file."""
    print(f"wrote {written(path)}{replacing(path)}")


# ------------------------------------------------------------------------------ outputs

#: Output attributes of the parsed arguments and the flag that sets each.
OUTPUT_FLAGS = {"json": "--out", "out": "--out", "plot": "--plot", "out_dir": "--out"}
#: Input attributes (a path, or a list of paths, or a spec that may be a file).
INPUT_FLAGS = {"files": "FILE", "file": "FILE", "data": "DATA", "fit": "FIT.json",
               "params": "--params",
               "excitation_file": "--excitation-file",
               "start": "--start", "prior": "--prior", "pilot": "--pilot"}
#: The existing files this run's outputs replace (what `wrote` says).
REPLACING: set[str] = set()


def check_outputs(args) -> None:
    """Before any work: every output of `args` can be written, none is an input of the same
    command or another output, and the folders exist (created with `--mkdir`). Raises
    `CliError` naming the user's path and the flag."""
    import os

    REPLACING.clear()
    inputs = []
    for attr in INPUT_FLAGS:
        value = getattr(args, attr, None)
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str | Path) and Path(item).is_file():
                inputs.append(Path(item))
    seen: dict[Path, str] = {}
    for attr, flag in OUTPUT_FLAGS.items():
        value = getattr(args, attr, None)
        if value is None:
            continue
        path = Path(value)
        folder = attr == "out_dir"
        for given in inputs:
            if path.exists() and os.path.samefile(path, given) or (
                    path.resolve() == given.resolve()):
                raise CliError(f"{flag} {path}: that file is an input of this command, and "
                               "writing would destroy it; give another name.")
        key = path.resolve()
        if key in seen:
            raise CliError(f"{flag} {path}: {seen[key]} names the same file; give each "
                           "output its own name.")
        seen[key] = flag
        if path.is_dir() and not folder:
            raise CliError(f"{flag} {path}: that is a folder; give a file name in it.")
        if path.exists() and folder and not path.is_dir():
            raise CliError(f"{flag} {path}: that is a file; give a folder.")
        parent = path if folder and path.exists() else path.parent
        _ensure_folder(flag, path, parent, getattr(args, "mkdir", False))
        if path.is_file():
            if getattr(args, "command", None) == "record":
                raise CliError(f"{flag} {path}: that file exists, and a recording is never "
                               "written over; give another name.")
            REPLACING.add(str(value))


def _ensure_folder(flag: str, path: Path, folder: Path, mkdir: bool) -> None:
    """`folder` exists and takes new files (created with `--mkdir`)."""
    import os

    folder = folder if str(folder) else Path(".")
    if not folder.exists():
        if not mkdir:
            raise CliError(f"{flag} {path}: the folder {folder} does not exist; create it, "
                           "or add --mkdir.")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CliError(f"{flag} {path}: cannot create the folder {folder} "
                           f"({(e.strerror or str(e)).lower()}).") from e
    if not folder.is_dir():
        raise CliError(f"{flag} {path}: {folder} is not a folder.")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CliError(f"{flag} {path}: cannot write into the folder {folder} (permission "
                       "denied).")


def positive(flag: str, value: float) -> None:
    """Refuse a `flag` value that is not positive."""
    if not value > 0:
        raise CliError(f"{flag} must be positive, got {value}.")


# ------------------------------------------------------------------------------ --params


def _read_params_json(spec: str):
    """The JSON document of `--params SPEC`: the file SPEC, or SPEC itself as JSON."""
    if Path(spec).is_file():
        text = Path(spec).read_text()
    elif spec.lstrip()[:1] not in ("{", "[", ""):
        raise CliError(f"--params: {spec}: no such file (nor is it inline JSON).")
    else:
        text = spec
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CliError(f"--params: {spec!r} is neither a JSON file nor valid JSON ({e}).") from e


def _is_fit(obj) -> bool:
    """A fit's JSON document (`write_fit`'s `params`, or an older file's `theta`)."""
    return isinstance(obj, dict) and ("theta" in obj or isinstance(obj.get("params"), dict))


def load_model(spec: str):
    """`--params`: the whole `Model` of a fit's JSON file (`sysid_jax._report.fit_json`), or
    a model without delay or effects from six numbers or {name: value} (over the QUBE-Servo 2
    preset); a file or inline JSON."""
    return load_model_and_std(spec)[0]


def load_model_and_std(spec: str):
    """`load_model`'s model, and the six parameters' std when SPEC is a fit's JSON that has
    them all finite (the `std` of `write_fit`), else None; the document is read once."""
    import numpy as np

    from .._model.model import PARAM_NAMES, Model

    obj = _read_params_json(spec)
    if not _is_fit(obj):
        return Model(_params_of_json(obj)), None
    from .._report.fit_json import model_from_json

    try:
        model = model_from_json(obj)
    except (ValueError, TypeError, KeyError) as e:
        raise CliError(f"--params {spec}: {one_line(e)}") from e
    std = obj.get("std")
    if not isinstance(std, dict) or any(std.get(n) is None for n in PARAM_NAMES):
        return model, None
    std = np.asarray([std[n] for n in PARAM_NAMES], dtype=float)
    return model, (std if np.all(np.isfinite(std)) else None)


def load_params(spec: str | None):
    """`--params` of `simulate`: the `FurutaParams` of `load_model` (QUBE-Servo 2 if None)."""
    from .._model.model import qube_servo2

    return qube_servo2() if spec is None else load_model(spec).params


def _params_of_json(obj):
    """`FurutaParams` from six numbers or {name: value} (over the QUBE-Servo 2 preset)."""
    from .._model.model import PARAM_NAMES, FurutaParams, qube_servo2

    base = qube_servo2()
    if isinstance(obj, dict):
        unknown = sorted(set(obj) - set(PARAM_NAMES))
        if unknown:
            raise CliError(f"--params: unknown parameter(s) {unknown}; known: {PARAM_NAMES}.")
        return FurutaParams(**{**base.as_dict(), **{k: float(x) for k, x in obj.items()}})
    if not (isinstance(obj, list) and len(obj) == 6 and all(isinstance(x, int | float)
                                                            for x in obj)):
        raise CliError(
            "--params: expected six numbers (theta of one rig, in the order "
            f"{', '.join(PARAM_NAMES)}), a fit's JSON (`fit --json`) or {{name: value}}."
        )
    return FurutaParams.from_vector(obj)
