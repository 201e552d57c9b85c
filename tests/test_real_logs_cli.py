"""The shared real logs at the command line, read as a new user would: `--columns` only, no
convention flags. Each log returns physically valid parameters or is refused with one line;
none crashes."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sysid_jax as sj
from helpers import DATA
from sysid_jax.cli import main

COLUMNS = "q1=theta_arm,q2=theta_pend,v=u_effort"  # the README's example
LOGS = sorted(p.name for p in DATA.glob("*.csv.gz"))


def _fit(capsys, tmp_path, name):
    out = tmp_path / f"{name}.json"
    capsys.readouterr()
    rc = main(["fit", str(DATA / name), "--columns", COLUMNS, "--json", str(out)])
    _, err = capsys.readouterr()
    return rc, out, err


def _check(rc, out, err):
    if rc == 0:
        record = json.loads(out.read_text())
        assert record["physical"] is True
        theta = np.array([record["params"][n] for n in sj.PARAM_NAMES])
        assert sj.check_physical(theta).physical
        return record
    assert rc == 2 and not out.exists()
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("sysid-jax: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return None


def test_the_readme_example(capsys, tmp_path):
    rc, out, err = _fit(capsys, tmp_path, "hardware_sin_response_2V_1s.csv.gz")
    assert rc == 0, err
    record = _check(rc, out, err)
    conv = record["conventions"][str(DATA / "hardware_sin_response_2V_1s.csv.gz")]
    # the loader's documented convention (shared README: zero hanging), found from the data
    assert (conv["pendulum_zero"], conv["arm_sign"], conv["pendulum_sign"]) == ("down", 1, -1)


@pytest.mark.slow
@pytest.mark.parametrize("name", LOGS)
def test_every_log_is_physical_or_refused(capsys, tmp_path, name):
    _check(*_fit(capsys, tmp_path, name))
