"""The package's public surface and its lazy import."""

import subprocess
import sys

import sysid_jax as sj


def test_every_export_resolves():
    for name in sj.__all__:
        assert getattr(sj, name) is not None, name


def test_import_does_not_pull_in_jax():
    # `sysid-jax --help` and the file/serial modules must not pay for importing JAX.
    code = "import sys, sysid_jax, sysid_jax.cli; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
