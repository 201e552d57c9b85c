"""File contents in and out: parsing CSV, NPZ and MATLAB files into named arrays, and writers.

The readers return `{name: _Entry}` (every column, array, variable or Simulink signal of the file,
with its own time vector where the file gives one) plus the file's metadata strings; `assemble`
picks our `t, q, v, qd` from them. NumPy only at import (SciPy is imported for `.mat` files).
The public functions are in `files.py`.
"""

from __future__ import annotations

import gzip
import io
import math
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

SUFFIXES = (".csv", ".csv.gz", ".npz", ".mat")
METADATA_PREFIX = "# sysid_jax:"
#: The comment line `sysid-jax record` writes before the first row after lost frames.
GAP_PREFIX = "# sysid_jax gap:"
_GAP = re.compile(r"after_t=(?P<a>\S+)\s+next_t=(?P<b>\S+)\s+lost=(?P<n>\d+)")
_INDEXED = re.compile(r"^(?P<base>.+)\[(?P<col>\d+)\]$")


def file_suffix(path: Path) -> str:
    name = path.name.lower()
    for suffix in (".csv.gz", ".csv", ".npz", ".mat"):
        if name.endswith(suffix):
            return suffix
    raise ValueError(
        f"{path}: unsupported file type; the suffix must be one of {', '.join(SUFFIXES)}."
    )


# -------------------------------------------------------------------------- file contents


class _Entry:
    """One named array from a file, with its own time vector where the file gives one."""

    def __init__(self, values: np.ndarray, time: np.ndarray | None = None, what: str = ""):
        self.values, self.time, self.what = values, time, what


def _read_csv(path: Path) -> tuple[dict[str, _Entry], dict[str, str]]:
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    meta: dict[str, str] = {}
    try:
        with opener(path, "rt", encoding="utf-8-sig", newline="") as f:
            lines = f.read().splitlines()
    except (gzip.BadGzipFile, EOFError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a readable text CSV file ({e}).") from None
    k = 0
    while k < len(lines) and (not lines[k].strip() or lines[k].lstrip().startswith("#")):
        if lines[k].startswith(METADATA_PREFIX):
            meta = _parse_metadata(lines[k][len(METADATA_PREFIX):], path)
        k += 1
    if k == len(lines):
        raise ValueError(f"{path}: no header line; expected a first line like `t,q1,q2,v`.")
    header = [h.strip().strip("\"'") for h in lines[k].split(",")]
    if all(_is_number(h) for h in header):
        raise ValueError(
            f"{path}: the first line {lines[k][:40]!r}... is numbers, not a header; add a header "
            "line naming the columns, e.g. `t,q1,q2,v`."
        )
    body = [ln for ln in lines[k + 1:] if ln.strip() and not ln.lstrip().startswith("#")]
    gaps = [ln for ln in lines[k + 1:] if ln.startswith(GAP_PREFIX)]
    if gaps:
        meta = {**meta, "gaps": ";".join(_gap(ln, path) for ln in gaps)}
    try:
        data = np.loadtxt(body, delimiter=",", ndmin=2) if body else np.empty((0, len(header)))
    except ValueError:
        # Empty or non-numeric fields become NaN, which `check_arrays` reports by row.
        rows = [ln.split(",") for ln in body]
        for i, r in enumerate(rows):
            if len(r) != len(header):
                raise ValueError(
                    f"{path}: data row {i} has {len(r)} fields but the header names "
                    f"{len(header)} columns."
                ) from None
        data = np.array([[_to_float(x) for x in r] for r in rows], dtype=float)
    if data.shape[1] != len(header):
        raise ValueError(
            f"{path}: the data have {data.shape[1]} columns but the header names {len(header)}."
        )
    return {h: _Entry(data[:, i], None, "column") for i, h in enumerate(header)}, meta


def _gap(line: str, path: Path) -> str:
    """A gap line as `after_t,next_t,lost`."""
    m = _GAP.search(line)
    if m is None:
        raise ValueError(f"{path}: the gap line {line!r} is not `{GAP_PREFIX} after_t=T0 "
                         "next_t=T1 lost=N`.")
    return f"{float(m['a'])!r},{float(m['b'])!r},{int(m['n'])}"


def gaps_of(meta: Mapping[str, str]) -> list[tuple[float, float, int]]:
    """The gaps a file marks: (time of the row before, time of the row after, frames lost)."""
    out = []
    for g in filter(None, meta.get("gaps", "").split(";")):
        a, b, n = g.split(",")
        out.append((float(a), float(b), int(n)))
    return out


def _is_number(s: str) -> bool:
    return not math.isnan(_to_float(s)) or s.strip().lower() == "nan"


def _to_float(s: str) -> float:
    try:
        return float(s)
    except ValueError:
        return math.nan


def _parse_metadata(text: str, path: Path) -> dict[str, str]:
    meta = {}
    for token in text.split():
        key, sep, value = token.partition("=")
        if not sep:
            raise ValueError(f"{path}: malformed metadata {token!r}; expected key=value.")
        meta[key] = value
    return meta


def _metadata_from_arrays(arrays: Mapping[str, Any]) -> dict[str, str]:
    meta = {}
    for key in ("pendulum_zero", "hold", "arm_sign", "pendulum_sign"):
        if key in arrays:
            value = np.asarray(arrays[key])
            meta[key] = str(value.reshape(-1)[0] if value.size == 1 else value)
    return meta


def _read_npz(path: Path) -> tuple[dict[str, _Entry], dict[str, str]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, AttributeError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"{path}: not a readable NPZ file of numeric arrays ({e}); save it with "
            "`numpy.savez(path, t=..., q=..., v=...)`."
        ) from None
    meta = _metadata_from_arrays(arrays)
    return {k: _Entry(a, None, "array") for k, a in arrays.items() if a.dtype.kind in "biuf"}, meta


def _read_mat(path: Path) -> tuple[dict[str, _Entry], dict[str, str]]:
    from scipy import io as sio

    try:
        raw = sio.loadmat(path, simplify_cells=True)
    except NotImplementedError as e:  # MATLAB v7.3 files are HDF5
        raise ValueError(
            f"{path}: {e}. Save it in MATLAB with `save(..., '-v7')` to read it here."
        ) from None
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a readable MATLAB file ({e}).") from None
    raw = {k: x for k, x in raw.items() if not k.startswith("__")}
    entries: dict[str, _Entry] = {}
    aliases: dict[str, list[_Entry]] = {}
    for var, x in raw.items():
        if isinstance(x, (int, float)) or (isinstance(x, np.ndarray) and x.dtype.kind in "biuf"):
            entries[var] = _Entry(np.asarray(x, dtype=float), None, "variable")
        elif isinstance(x, dict) and "signals" in x:
            _add_struct(entries, aliases, var, x, path)
        elif not isinstance(x, str):
            kind = "a cell array" if isinstance(x, list) else "a cell array or MATLAB object"
            entries[var] = _Entry(np.empty(0), None, f"unsupported: {kind}")
    for alias, found in aliases.items():  # labels and block names, when unambiguous
        if len(found) == 1 and alias not in entries:
            entries[alias] = found[0]
    return entries, _metadata_from_arrays({k: x for k, x in raw.items() if isinstance(x, str)
                                           or np.ndim(x) == 0})


def _add_struct(entries, aliases, var: str, x: dict, path: Path) -> None:
    """A Simulink "Structure With Time" (or "Structure": empty time)."""
    time = np.asarray(x.get("time", []), dtype=float).reshape(-1)
    time = time if time.size else None
    signals = x["signals"]
    signals = [signals] if isinstance(signals, dict) else list(np.ravel(signals))
    found = []
    for i, sig in enumerate(signals):
        if not isinstance(sig, dict) or "values" not in sig:
            raise ValueError(f"{path}: `{var}.signals({i + 1})` has no field `values`.")
        values = np.asarray(sig["values"], dtype=float)
        if values.ndim > 2:
            raise ValueError(
                f"{path}: `{var}.signals({i + 1}).values` has shape {values.shape}; only "
                "scalar or vector signals (time x channels) are supported."
            )
        entry = _Entry(values, time, f"signal {i + 1} of structure `{var}`")
        found.append(entry)
        for key in ("label", "blockName"):
            name = sig.get(key)
            if isinstance(name, str) and name:
                aliases.setdefault(name, []).append(entry)
                if key == "blockName" and "/" in name:
                    aliases.setdefault(name.rsplit("/", 1)[1], []).append(entry)
    if len(found) == 1:
        entries[var] = found[0]
    else:
        text = lambda x: x if isinstance(x, str) else ""  # noqa: E731 (empty strings load as [])
        names = [text(s.get("label")) or text(s.get("blockName")) or f"#{i + 1}"
                 for i, s in enumerate(signals)]
        entries[var] = _Entry(np.empty(0), None,
                              f"structure with {len(found)} signals {names}: pick one by its label")


# ----------------------------------------------------------------------------- assembling


def _lookup(entries, columns, ours: str, path: Path, expect_cols: int, required: bool):
    """(values as (time,) or (time, expect_cols), its time vector or None, file name) or None."""
    name = columns.get(ours, ours)
    match = _INDEXED.match(name)
    base = match["base"] if match and name not in entries else name
    if base not in entries:
        if required:
            _missing(entries, path, ours, name, columns)
        return None
    e = entries[base]
    if e.what.startswith("structure with"):
        raise ValueError(
            f"{path}: `{base}` (for {ours}) is a {e.what}, e.g. `columns={{{ours!r}: "
            f"'<label>'}}`."
        )
    if e.what.startswith("unsupported"):
        raise ValueError(
            f"{path}: `{base}` (for {ours}) is {e.what}. Supported: numeric arrays, Simulink "
            "'Structure With Time' or 'Array' data; MATLAB objects such as timeseries are "
            "not readable: convert them to arrays (e.g. `t = ts.Time; v = ts.Data`)."
        )
    values, time = np.asarray(e.values, dtype=float), e.time
    if values.ndim == 2 and 1 in values.shape and expect_cols == 1:
        values = values.reshape(-1)
    if match and name not in entries:
        col = int(match["col"])
        if values.ndim != 2 or col >= values.shape[1]:
            raise ValueError(
                f"{path}: `{name}` (for {ours}): `{base}` has shape {values.shape}, no column "
                f"{col} (columns count from 0)."
            )
        values = values[:, col]
    elif time is None and values.ndim == 2 and values.shape[1] == expect_cols + 1:
        time, values = values[:, 0], values[:, 1:]  # first column is time (Simulink "Array")
        values = values.reshape(-1) if expect_cols == 1 else values
    want = "one column" if expect_cols == 1 else f"{expect_cols} columns"
    if (values.ndim != 1) if expect_cols == 1 else (values.ndim != 2 or values.shape[1] != 2):
        raise ValueError(
            f"{path}: `{name}` (for {ours}) has shape {values.shape}; expected {want} of "
            f"samples (or one more, with time first)."
        )
    return values, time, name


def _missing(entries, path, ours, name, columns):
    found = ", ".join(sorted(entries)) or "none"
    hint = (f"`columns` maps {ours} to {name!r}, which is not there" if ours in columns
            else f"Pass `columns={{{ours!r}: '<name in the file>'}}`")
    raise ValueError(
        f"{path}: no column or variable {name!r} for {ours}; found: {found}. {hint}."
    )


def assemble(entries, path: Path, columns: Mapping[str, str], use_velocities: bool):
    """Pick `(t, q, v, qd)` from a file's entries (see `read_trajectory` for the rules)."""
    used = []  # (file name, values, own time or None) of every array taken

    def take(ours, n_cols, required):
        found = _lookup(entries, columns, ours, path, n_cols, required)
        if found is not None:
            used.append((found[2], found[0], found[1]))
        return None if found is None else found[0]

    def pair(stacked: str, a: str, b: str, required: bool):
        explicit = a in columns or b in columns
        if stacked in columns or (not explicit and stacked in entries):
            return take(stacked, 2, True)
        first, second = (take(x, 1, explicit) for x in (a, b))
        if first is None or second is None:
            if first is not None or second is not None or required:
                take(a if first is None else b, 1, True)  # raises: names the missing one
            return None
        if first.shape != second.shape:
            raise ValueError(
                f"{path}: {a} ({used[-2][0]!r}) has {first.shape[0]} samples but {b} "
                f"({used[-1][0]!r}) has {second.shape[0]}: they must have the same length."
            )
        return np.stack([first, second], -1)

    q = pair("q", "q1", "q2", True)
    v = take("v", 1, True)
    qd = pair("qd", "w1", "w2", False) if use_velocities else None
    own = [(name, time) for name, _, time in used if time is not None]
    if "t" in columns or "t" in entries or "tout" not in entries:
        found = _lookup(entries, columns, "t", path, 1, not own)
    else:
        found = _lookup(entries, {"t": "tout"}, "t", path, 1, True)  # Simulink's default name
    t, t_name = (found[0], found[2]) if found is not None else (own[0][1], f"time of {own[0][0]}")
    for name, time in own:
        if not np.array_equal(time, t):
            raise ValueError(
                f"{path}: {name!r} has its own time vector, different from {t_name!r}; "
                "resample them onto one time base, or name the time with `columns={'t': ...}`."
            )
    return t, q, v, qd


# ---------------------------------------------------------------------------------- writing


def csv_header(meta: Mapping[str, str], velocities: bool) -> str:
    """The first two lines of a CSV file: the metadata comment and the column names."""
    names = "t,q1,q2,v" + (",w1,w2" if velocities else "")
    return METADATA_PREFIX + "".join(f" {k}={x}" for k, x in meta.items()) + "\n" + names + "\n"


def _write_csv(f, t, q, v, qd, meta, compress=False):
    cols = [t, q[:, 0], q[:, 1], v] + ([] if qd is None else [qd[:, 0], qd[:, 1]])
    text = io.StringIO()
    text.write(csv_header(meta, velocities=qd is not None))
    np.savetxt(text, np.stack(cols, -1), fmt="%.17g", delimiter=",")
    data = text.getvalue().encode()
    if compress:
        with gzip.GzipFile(fileobj=f, mode="wb", mtime=0) as g:
            g.write(data)
    else:
        f.write(data)


def _write_npz(f, t, q, v, qd, meta):
    arrays = dict(t=t, q=q, v=v, **({} if qd is None else {"qd": qd}))
    np.savez_compressed(f, **arrays, **{k: np.array(x) for k, x in meta.items()})


def _write_mat(f, t, q, v, qd, meta):
    from scipy import io as sio

    col = lambda x: x.reshape(-1, 1)  # noqa: E731
    arrays = dict(t=col(t), q1=col(q[:, 0]), q2=col(q[:, 1]), v=col(v))
    if qd is not None:
        arrays.update(w1=col(qd[:, 0]), w2=col(qd[:, 1]))
    sio.savemat(f, {**arrays, **meta}, do_compression=True)


WRITERS = {
    ".csv": _write_csv,
    ".csv.gz": lambda *a: _write_csv(*a, compress=True),
    ".npz": _write_npz,
    ".mat": _write_mat,
}


READERS = {".csv": _read_csv, ".csv.gz": _read_csv, ".npz": _read_npz, ".mat": _read_mat}
