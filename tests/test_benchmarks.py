"""The benchmark scripts run and report what the README quotes (their speed is measured by
running them, never asserted here), and the scipy prediction-error baseline
(benchmarks/scipy_pem.py) stays near the truth from the truth."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import sysid_jax as sj

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_energy  # noqa: E402
from scipy_pem import fit_pem  # noqa: E402


@pytest.mark.statistical
def test_bench_energy_compares_both_sides_and_summarises(capsys):
    bench_energy.main(["--sizes", "2", "--rounds", "2"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    cases, summary = lines[:-1], lines[-1]
    assert [c["stride"] for c in cases] == [10, 1]  # the default (a row every 10 ms) and the lab's
    for c in cases:
        assert c["jax_steady_s"] > 0 and c["numpy_loop_s"] > 0 and c["rounds"] == 2
        # Both sides fit the same data: JAX to its quadrature's error (~1e-7, acceptance 1
        # allows 1e-6), the lab's trapezoid rows to ~1e-2 (the figure the README contrasts).
        assert c["jax_worst_rel_err"] < 1e-6 < 1e-3 < c["numpy_worst_rel_err"]
    assert summary["summary"] and summary["batch"] == 2 and summary["stride1_batch"] == 2
    assert summary["speedup_vs_numpy"] == cases[0]["speedup_vs_numpy"]
    assert summary["speedup_by_batch"] == {"2": cases[0]["speedup_vs_numpy"]}


@pytest.mark.parametrize("bad", ["0,16", "a,b", ""])
def test_bench_energy_rejects_bad_sizes(bad, capsys):
    with pytest.raises(SystemExit):
        bench_energy.main(["--sizes", bad])
    assert "expected positive batch sizes" in capsys.readouterr().err


@pytest.mark.statistical
def test_fit_pem_stays_near_the_truth():
    # From the true parameters, friction and delay, the prediction-error fit moves only by its
    # bias: the window start states come from a Savitzky-Golay filter of quantised angles at
    # 125 Hz (velocity errors ~0.1 rad/s), which the fit absorbs partly into the parameters.
    # The inertias, gravity moment and arm damping are well determined by 0.2 s predictions
    # (measured < 1 % on these 2 runs); the pendulum damping (b2/k ~ 0.006, a torque ~100x
    # smaller than gravity's at these speeds) is not (measured 13 %), hence its looser bound.
    data = sj.datasets.qube_twin(2, seed=0)
    true = np.asarray(sj.qube_servo2().to_vector())
    fit = fit_pem(data, true, start_friction=0.02, start_delay=0.004)
    rel = np.abs(fit["theta"] / true - 1)
    assert fit["success"]
    assert rel[:5].max() < 0.10, rel
    assert rel[5] < 0.5, rel
    assert abs(fit["delay"] - 0.004) < 5e-4
    assert 0.0 <= fit["friction"] < 0.1
    # ... and the fit is worth running: the residual is near the filter's start-state error
    # floor, not a diverged prediction (0.2 s predictions of a 20 rad/s swing).
    assert fit["rms"] < 0.03


def test_fit_pem_arguments():
    data = sj.datasets.qube_twin(1, seed=0)
    with pytest.raises(ValueError, match="positive"):
        fit_pem(data, np.r_[np.asarray(sj.qube_servo2().to_vector())[:5], -1.0])
    with pytest.raises(ValueError, match="six parameters"):
        fit_pem(data, np.ones(5))
    with pytest.raises(ValueError, match="`savgol_window`"):
        fit_pem(data, sj.qube_servo2(), savgol_window=4)
