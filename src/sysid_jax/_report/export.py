"""A model to take away: the linearised state-space model and the physical quantities of a
fit, written as JSON, a MATLAB `.mat` struct or a Python module (`sysid-jax export`).

The physical quantities carry their uncertainty to first order: the Jacobian of
`sysid_jax.to_physical` (central differences) times the fit's covariance of the six
parameters (its diagonal where an older fit file has no covariance).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._data.files import atomic_write
from .._model.linear import LinearModel
from .._model.model import PARAM_NAMES, FurutaParams, Model, to_physical

#: What the six parameters cannot give, however good the data.
UNDETERMINED = {
    "arm_mass": "only the arm's inertia enters the dynamics, not its mass",
    "pendulum_mass, pendulum_com, pendulum_length, arm_inertia_own (apart)":
        "the data give m_p l_c and J_p; these are reported for a uniform rod (J_p = 4/3 m_p "
        "l_c^2), the rod assumption, not a measurement",
}


def physical(params: FurutaParams, covariance: np.ndarray | None, *, kt: float, Rm: float,
             km: float | None = None) -> dict:
    """`to_physical` of `params` with a first-order standard deviation of each quantity
    (`covariance`: of the six parameters; None gives none): `{"values", "std", "motor",
    "undetermined"}`."""
    theta = np.asarray(params.to_vector(), dtype=float)
    center = to_physical(params, kt=kt, Rm=Rm, km=km).as_dict()
    known = [k for k, v in center.items() if v is not None]
    std = dict.fromkeys(center)
    if covariance is not None:
        jac = np.zeros((len(known), 6))
        for i in range(6):
            h = 1e-6 * abs(theta[i]) or 1e-12
            up, down = theta.copy(), theta.copy()
            up[i] += h
            down[i] -= h
            hi = to_physical(FurutaParams.from_vector(up), kt=kt, Rm=Rm, km=km).as_dict()
            lo = to_physical(FurutaParams.from_vector(down), kt=kt, Rm=Rm, km=km).as_dict()
            jac[:, i] = [(hi[k] - lo[k]) / (2 * h) for k in known]
        cov = jac @ np.asarray(covariance, dtype=float) @ jac.T
        std.update(zip(known, np.sqrt(np.clip(np.diag(cov), 0.0, None)).tolist(),
                       strict=True))
    undetermined = dict(UNDETERMINED)
    if km is None:
        undetermined["arm_viscous_friction"] = ("the arm's damping is friction plus back-EMF; "
                                                "give km to separate them")
    return {"values": center, "std": std,
            "motor": {"kt": kt, "Rm": Rm, "km": km, "gain_kt_over_Rm": kt / Rm},
            "undetermined": undetermined}


def export_document(model: Model, linear: LinearModel | None, phys: dict | None,
                    source: str) -> dict:
    """The JSON document of `sysid-jax export`."""
    doc = {"source": source,
           "params": dict(zip(PARAM_NAMES, map(float, model.params.to_vector()),
                              strict=True)),
           "delay_s": float(model.delay), "effects": model.effect_values()}
    if linear is not None:
        doc["linear"] = linear.to_json()
    if phys is not None:
        doc["physical"] = phys
    return doc


def write_mat(path: str | os.PathLike, doc: dict) -> Path:
    """`doc` as the MATLAB struct `sysid` (matrices as matrices; `None` as an empty one),
    written atomically."""
    from scipy.io import savemat

    def mat(x):
        if isinstance(x, dict):
            return {k.replace(" ", "_").replace(",", "").replace("(", "").replace(")", ""):
                    mat(v) for k, v in x.items()}
        if x is None:
            return np.zeros((0, 0))
        if isinstance(x, list) and x and all(isinstance(v, list) for v in x):
            return np.asarray(x, dtype=float)
        return x

    path = Path(path)
    with atomic_write(path) as f:
        savemat(f, {"sysid": mat(doc)}, long_field_names=True)
    return path


def python_source(doc: dict) -> str:
    """A Python module holding the linear model's arrays, and `sys` as a
    `control.StateSpace` where python-control is installed (None otherwise)."""
    lin = doc["linear"]
    arr = lambda x: "np.array(" + repr(np.asarray(x, dtype=float).tolist()) + ")"  # noqa: E731
    lines = [
        f'"""State-space model of {doc["source"]}, linearised about the pendulum '
        f'{ {"up": "upright", "down": "hanging"}[lin["equilibrium"]]} (sysid-jax export).',
        "",
        "States (q1, q2, q1d, q2d) in the lab convention (q2 = 0 upright, rad and rad/s),",
        "about x0; input v - u0 [V]; outputs the two angles. The input delay "
        f"({1e3 * lin['delay_s']:.3g} ms) is not in A..D.",
        '"""',
        "",
        "import numpy as np",
        "",
        *(f"{k} = {arr(lin[k])}" for k in ("A", "B", "C", "D", "x0")),
        f"u0 = {lin['u0']!r}",
        f"delay = {lin['delay_s']!r}",
        f"params = {doc['params']!r}",
        "",
        "try:",
        "    import control",
        "",
        "    sys = control.ss(A, B, C, D)",
        "except ImportError:  # python-control is optional: pip install control",
        "    sys = None",
        "",
    ]
    return "\n".join(lines)


def write_python(path: str | os.PathLike, doc: dict) -> Path:
    """`python_source(doc)`, written atomically."""
    path = Path(path)
    with atomic_write(path, "w") as f:
        f.write(python_source(doc))
    return path


__all__ = ["physical", "export_document", "write_mat", "write_python", "python_source"]
