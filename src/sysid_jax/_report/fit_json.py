"""The fit's JSON file: `write_fit` writes it, `read_fit` reads the model back.

The document is the fit's `to_json()` (`sysid_jax._estimate.result.Fit`: `method`, `names`,
`params` {name: value}, `delay`, `effects`, `std`, `converged`, `details`), plus the units
and the convention, plus whatever the caller adds; `read_fit` also reads older fit files.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .._data.files import atomic_write
from .._estimate.result import Fit
from .._model.effects import get_effect, with_values
from .._model.model import PARAM_NAMES, PARAM_UNITS, FurutaParams, Model

CONVENTION_NOTE = (
    "theta is in the lab convention: q1 arm angle, q2 pendulum angle with q2 = 0 upright, both "
    "in rad; positive voltage accelerates q1 positively; the pendulum direction makes the "
    "coupling positive. Every parameter is divided by the motor gain k [N m/V], so the input "
    "power is v * dq1/dt."
)


def write_json(path: str | os.PathLike, obj) -> Path:
    """Write `obj` as JSON to `path`, atomically: a temporary file in the same folder, renamed
    over `path` once complete (a failure leaves no partial file and an existing one as it was).

    **Arguments:**

    - `path`: the file to write; its folder is created if missing.
    - `obj`: a JSON-ready object.

    **Returns:** the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    return path


def fit_record(fit: Fit, **extra) -> dict:
    """The document `write_fit` writes: `fit.to_json()`, `units` (of the six parameters),
    `convention_note`, then `extra` (JSON-ready; its keys must not be the fit's own)."""
    record = {**fit.to_json(), "units": dict(zip(PARAM_NAMES, PARAM_UNITS, strict=True)),
              "convention_note": CONVENTION_NOTE}
    clash = sorted(set(record) & set(extra))
    if clash:
        raise ValueError(f"`extra` keys {clash} are the fit's own; name them otherwise.")
    return {**record, **extra}


def write_fit(path: str | os.PathLike, fit: Fit, **extra) -> Path:
    """Write a fit's JSON file atomically (`fit_record`, `write_json`).

    **Arguments:**

    - `path`: the file to write.
    - `fit`: an `EnergyFit` or a `ShootingFit` (any `Fit`).
    - `extra`: more JSON-ready top-level entries (e.g. `files=[...]`, `wall_time_s=...`).

    **Returns:** the path written.
    """
    if not isinstance(fit, Fit):
        raise TypeError(f"`fit` must be an EnergyFit or a ShootingFit, got {type(fit).__name__}.")
    return write_json(path, fit_record(fit, **extra))


def _number(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float)) and bool(np.isfinite(x))


def _theta(obj: dict) -> np.ndarray:
    """The six parameters: `params` {name: value} (this format) or `theta` [six] (before)."""
    if "params" in obj:
        params = obj["params"]
        if not isinstance(params, dict):
            raise ValueError(f"`params` must map {', '.join(PARAM_NAMES)} to numbers, got "
                             f"{type(params).__name__}.")
        missing = [n for n in PARAM_NAMES if n not in params]
        if missing:
            raise ValueError(f"missing key `params.{missing[0]}` (`params` must hold "
                             f"{', '.join(PARAM_NAMES)}).")
        if any(isinstance(params[n], list) for n in PARAM_NAMES):
            raise ValueError("`params` holds several independent fits (one per file fitted); "
                             "write one fit per file to read it back.")
        bad = {n: params[n] for n in PARAM_NAMES if not _number(params[n])}
        if bad:
            raise ValueError(f"`params` values must be finite numbers, got {bad}.")
        return np.array([float(params[n]) for n in PARAM_NAMES])
    try:
        theta = np.asarray(obj["theta"], dtype=float)
    except (TypeError, ValueError):
        theta = None
    if theta is None or theta.shape != (6,) or not np.all(np.isfinite(theta)):
        raise ValueError(f"`theta` must be six finite numbers ({', '.join(PARAM_NAMES)}), got "
                         f"{obj['theta']!r}.")
    return theta


def model_from_json(obj) -> Model:
    """The `Model` in a fit's JSON document (what `write_fit` and the command line's fit write).

    Reads the six parameters (`"params"`, {name: value}; or, in files written before, a
    `"theta"` list in `PARAM_NAMES` order), the optional `"delay"` [s] (before: also under
    `"diagnostics"`) and the optional `"effects"` (`{effect name: {parameter: value}}`; an
    `"input_delay"` entry is skipped, the delay being `"delay"`).

    **Arguments:**

    - `obj`: the document, as `json.load` returns it.

    **Returns:** the `Model`. Raises `ValueError` naming the key that is missing or wrong.
    """
    if not isinstance(obj, dict) or not ("params" in obj or "theta" in obj):
        raise ValueError("missing key `params`: expected a fit's JSON object with the six "
                         f"parameters {', '.join(PARAM_NAMES)} under `params`, got "
                         f"{type(obj).__name__}"
                         + (f" with keys {sorted(obj)}" if isinstance(obj, dict) else "") + ".")
    theta = _theta(obj)
    delay = obj.get("delay")
    if delay is None:
        # Files written before the delay moved to the top level kept it with the diagnostics.
        diag = obj.get("diagnostics")
        delay = diag.get("delay") if isinstance(diag, dict) else None
    delay = 0.0 if delay is None else delay
    if not _number(delay):
        raise ValueError(f"`delay` must be a finite number of seconds, got {delay!r}.")
    raw = obj.get("effects") or {}
    if not isinstance(raw, dict):
        raise ValueError("`effects` must map effect names to {parameter: value}, got "
                         f"{type(raw).__name__}.")
    effects = []
    for name, values in raw.items():
        if not isinstance(values, dict):
            raise ValueError(f"`effects.{name}` must map parameter names to numbers, got "
                             f"{values!r}.")
        try:
            effect = get_effect(name)
        except ValueError as e:
            raise ValueError(f"`effects`: {e}") from None
        if effect.shifts_input:
            continue
        bad = {k: x for k, x in values.items() if not _number(x)}
        if bad:
            raise ValueError(f"`effects.{name}` values must be finite numbers, got {bad}.")
        try:
            effects.append(with_values(effect, values))
        except ValueError as e:
            raise ValueError(f"`effects.{name}`: {e}") from None
    return Model(FurutaParams.from_vector(theta), float(delay), tuple(effects))


def read_fit(path: str | os.PathLike) -> Model:
    """The `Model` of a fit's JSON file (`write_fit`'s, or an older one of the command line's fit).

    **Arguments:**

    - `path`: the file.

    **Returns:** the `Model` (parameters, delay, effects; `model_from_json`). Raises
    `ValueError` (or `OSError`) naming the file and what is missing or wrong in it.
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON file ({e}).") from e
    try:
        return model_from_json(obj)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
