"""The package's public surface and its lazy import."""

import subprocess
import sys

import jaxtyping
import numpy as np
import pytest

import sysid_jax as sj


def test_every_export_resolves():
    for name in sj.__all__:
        assert getattr(sj, name) is not None, name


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
