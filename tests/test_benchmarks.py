"""The benchmark scripts run and report what the README quotes (their speed is measured by
running them, never asserted here)."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_energy  # noqa: E402


def test_bench_energy_compares_both_sides_and_summarises(capsys):
    bench_energy.main(["--sizes", "2", "--rounds", "2"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    cases, summary = lines[:-1], lines[-1]
    assert [c["stride"] for c in cases] == [10, 1]  # the default (a row every 10 ms) and the seed's
    for c in cases:
        assert c["jax_steady_s"] > 0 and c["numpy_loop_s"] > 0 and c["rounds"] == 2
        # Both sides fit the same data: JAX to its quadrature's error (~1e-7, acceptance 1
        # allows 1e-6), the seed's trapezoid rows to ~1e-2 (the figure the README contrasts).
        assert c["jax_worst_rel_err"] < 1e-6 < 1e-3 < c["numpy_worst_rel_err"]
    assert summary["summary"] and summary["batch"] == 2 and summary["stride1_batch"] == 2
    assert summary["speedup_vs_numpy"] == cases[0]["speedup_vs_numpy"]
    assert summary["speedup_by_batch"] == {"2": cases[0]["speedup_vs_numpy"]}


@pytest.mark.parametrize("bad", ["0,16", "a,b", ""])
def test_bench_energy_rejects_bad_sizes(bad, capsys):
    with pytest.raises(SystemExit):
        bench_energy.main(["--sizes", bad])
    assert "expected positive batch sizes" in capsys.readouterr().err
