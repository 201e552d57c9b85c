"""The result protocol of both fits: `Fit`, which `EnergyFit` and `ShootingFit` implement.

Every fit offers the same things under the same names: `params`, `names`, `covariance` and
`std` (NumPy, in the order of `names`), `converged`, and one serialiser, `to_json()`, whose
top-level keys are the same for both fits; what only one fit has goes under its `"details"`.
"""

# No `from __future__ import annotations`: equinox must see AbstractClassVar unstringified.
import abc

import equinox as eqx
import numpy as np
from jaxtyping import Float

from .._model.model import PARAM_NAMES, FurutaParams, Model
from .._model.plausibility import Plausibility, check_physical
from .._model.tables import table


def _finite_or_none(x) -> float | list | None:
    """A float, or a list of them (batched), with NaN and infinities as None (JSON null)."""
    x = np.asarray(x, dtype=float)
    if x.ndim:
        return [_finite_or_none(v) for v in x]
    return float(x) if np.isfinite(x) else None


def std_of(covariance) -> np.ndarray:
    """The square roots of a covariance's diagonal (its last two axes), negatives as 0."""
    cov = np.asarray(covariance, dtype=float)
    return np.sqrt(np.clip(np.diagonal(cov, axis1=-2, axis2=-1), 0.0, None))


class Named(np.ndarray):
    """A NumPy array over `names` (its last axis) that also takes a name: `fit.std["coupling"]`
    as `fit.params.coupling`; `as_dict()` by name. Slices and arithmetic give plain arrays."""

    names: tuple[str, ...]

    def __new__(cls, values, names):
        obj = np.asarray(values, dtype=float).view(cls)
        obj.names = tuple(names)
        return obj

    def __array_finalize__(self, obj):
        self.names = getattr(obj, "names", ())

    def __array_wrap__(self, out, context=None, return_scalar=False):
        out = np.asarray(out)
        return out[()] if return_scalar else out

    def __getitem__(self, key):
        if isinstance(key, str):
            if key not in self.names:
                raise KeyError(f"{key!r} is not among {self.names}.")
            return np.asarray(self)[..., self.names.index(key)][()]
        return np.asarray(self)[key]

    def as_dict(self) -> dict:
        """{name: value} (a list per name for independent fits)."""
        plain = np.asarray(self)
        return {n: (plain[..., i].tolist()) for i, n in enumerate(self.names)}

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={v}" for n, v in self.as_dict().items())
        return f"Named({body})"


class Fit(eqx.Module):
    """What a fit returns, whichever estimator made it. Abstract.

    **Fields:**

    - `method`: the estimator's name ("energy", "shooting").
    - `params`: the identified `FurutaParams` (lab convention); batched for independent fits.
    - `model`: the identified `Model` (`params`, and the delay and effects the fit estimated).
    - `names`: the names of the quantities the covariance covers: the six parameters first
      (`PARAM_NAMES`), then whatever else the fit estimates.
    - `covariance`: `Float[np.ndarray, "*batch names names"]`, their covariance.
    - `converged`: whether the solver reached its tolerance (the closed-form energy fit always
      does; it raises when the data cannot determine the parameters).

    **Properties:** `std` (`Float[np.ndarray, "*batch names"]`, the square roots of the
    covariance's diagonal).
    """

    method: eqx.AbstractClassVar[str]
    params: eqx.AbstractVar[FurutaParams]
    model: eqx.AbstractVar[Model]
    names: eqx.AbstractVar[tuple[str, ...]]
    covariance: eqx.AbstractVar[Float[np.ndarray, "*batch names names"]]
    converged: eqx.AbstractVar[bool]

    @abc.abstractmethod
    def details(self) -> dict:
        """What only this fit has, JSON-ready (the `"details"` of `to_json`)."""

    def delay_and_effects(self) -> tuple[float, dict[str, dict[str, float]]]:
        """The input delay [s] and `{effect: {parameter: value}}` of the identified model (0
        and {} for the energy fit, which has neither)."""
        return float(self.model.delay), self.model.effect_values()

    @property
    def plausibility(self) -> tuple[Plausibility, ...]:
        """The physical-plausibility check of each parameter set (one unless batched)."""
        theta = np.asarray(self.params.to_vector(), dtype=float).reshape(-1, 6)
        std = np.asarray(self.std, dtype=float).reshape(theta.shape[0], -1)[:, :6]
        return tuple(check_physical(th, sd) for th, sd in zip(theta, std, strict=True))

    @property
    def physical(self) -> bool:
        """Whether every parameter set passes `sysid_jax.check_physical`."""
        return all(p.physical for p in self.plausibility)

    @property
    def std(self) -> Float[np.ndarray, "*batch names"]:
        """The standard deviations over `names` (of `reported_covariance`), also by name
        (`fit.std["coupling"]`)."""
        return Named(std_of(self.reported_covariance), self.names)

    def to_json(self) -> dict:
        """The fit as a JSON-ready dict; the only serialiser of either fit.

        **Returns:** `{"method", "names", "params": {name: value} (the six parameters; a list
        per name for independent fits), "delay" [s], "effects" {effect: {parameter: value}},
        "std": {name: value} (over `names`; None where the data cannot determine it),
        "std_kind" (the table's label of it), "covariance" (over `names`), "converged",
        "details": {...}}`. `sysid_jax._report.fit_json.read_fit` reads the
        model back from `params`, `delay` and `effects`.
        """
        theta = np.asarray(self.params.to_vector(), dtype=float)
        delay, effects = self.delay_and_effects()
        std = np.moveaxis(self.std, -1, 0)
        checks = self.plausibility  # once: `physical` would check every set again
        return {
            "method": self.method,
            "names": list(self.names),
            "params": {n: _finite_or_none(x) for n, x in
                       zip(PARAM_NAMES, np.moveaxis(theta, -1, 0), strict=True)},
            "delay": _finite_or_none(delay),
            "effects": {e: {k: _finite_or_none(x) for k, x in values.items()}
                        for e, values in effects.items()},
            "std": {n: _finite_or_none(s) for n, s in zip(self.names, std, strict=True)},
            "std_kind": self.std_label,
            # over `names` (None where infinite): what `sysid-jax export` propagates
            "covariance": _finite_or_none(self.reported_covariance),
            "converged": bool(self.converged),
            "physical": all(p.physical for p in checks),
            "violations": [v.quantity + ": " + v.meaning for p in checks for v in p.violations],
            "details": self.details(),
        }

    @property
    def reported_covariance(self) -> Float[np.ndarray, "*batch names names"]:
        """The covariance whose diagonal `std` is (`covariance` unless a fit says otherwise)."""
        return np.asarray(self.covariance, dtype=float)

    @property
    def std_label(self) -> str:
        """What kind of standard deviation `std` is, as a table's column says it."""
        return "std"

    def summary(self) -> tuple[str, list[list[str]]]:
        """A title line and rows (name, value, std, unit) of the fitted quantities: the
        table `print(fit)` shows (rigs side by side for independent fits)."""
        from .._model.model import PARAM_UNITS

        theta = np.asarray(self.params.to_vector(), dtype=float).reshape(-1, 6)
        std = np.asarray(self.std, dtype=float).reshape(theta.shape[0], -1)
        delay, effects = self.delay_and_effects()
        values = [(n, theta[:, i], std[:, i], u)
                  for i, (n, u) in enumerate(zip(PARAM_NAMES, PARAM_UNITS, strict=True))]
        if "input_delay" in self.names:
            k = self.names.index("input_delay")
            values.append(("input_delay", np.array([1e3 * delay]), 1e3 * std[:, k], "ms"))
        for effect, params in effects.items():
            for name, x in params.items():
                k = self.names.index(name) if name in self.names else None
                values.append((f"{effect}.{name}", np.array([x]),
                               std[:, k] if k is not None else np.array([np.nan]), ""))
        cell = lambda x: "-" if not np.isfinite(x) else f"{x:.3g}"  # noqa: E731
        rows = [[n, "  ".join(f"{x:.6g}" for x in v), "  ".join(cell(x) for x in sd), u]
                for n, v, sd, u in values]
        status = "converged" if self.converged else "NOT converged"
        physical = "" if self.physical else ", NOT physical"
        rigs = "" if theta.shape[0] == 1 else f", {theta.shape[0]} rigs"
        return f"{type(self).__name__} ({self.method} fit{rigs}): {status}{physical}", rows

    def __str__(self) -> str:
        title, rows = self.summary()
        return title + "\n" + table(["quantity", "value", self.std_label, "unit"], rows)

    def _repr_html_(self) -> str:
        import html

        title, rows = self.summary()
        head = "".join(f"<th>{html.escape(h)}</th>" for h in
                       ("quantity", "value", self.std_label, "unit"))
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                       for r in rows)
        return (f"<p>{html.escape(title)}</p><table><thead><tr>{head}</tr></thead>"
                f"<tbody>{body}</tbody></table>")


class UnphysicalFitError(ValueError):
    """A fit whose parameters no real rig can have (`sysid_jax.check_physical`).

    `fit` is the refused result, `plausibility` what it broke and the likely causes. Pass
    `allow_unphysical=True` to the fit to keep such a result (labelled: `fit.physical` False).
    """

    def __init__(self, fit: Fit):
        reports = [p for p in fit.plausibility if not p.physical]
        super().__init__(
            f"the {fit.method} fit is not physical: {reports[0].describe()} (pass "
            "`allow_unphysical=True` to keep it, labelled as such)")
        self.fit = fit
        self.plausibility = reports[0]


def refuse_unphysical(fit: Fit, allow_unphysical: bool) -> Fit:
    """`fit`, unless it is unphysical and not allowed to be: then `UnphysicalFitError`."""
    if not allow_unphysical and not fit.physical:
        raise UnphysicalFitError(fit)
    return fit
