"""Reading and writing trajectories (`sysid_jax._data.files`) and the shared real logs."""

from __future__ import annotations

import gzip
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio

from helpers import DATA
from sysid_jax._data import formats as _formats
from sysid_jax._data.datasets import DataQualityWarning, load_macstepien, macstepien_logs
from sysid_jax._data.files import read_trajectory, write_trajectory
from sysid_jax._model.trajectory import LAB, Convention, Trajectory, stack

SUFFIXES = (".csv", ".csv.gz", ".npz", ".mat")
LOGS = sorted(p.name.removesuffix(".csv.gz") for p in DATA.glob("*.csv.gz"))
# Logs whose first command is missing although the arm turns (see `_datasets` notes).
UNLOGGED = {f"hardware_step_response_{s}" for s in ("01", "3V", "4V", "5V", "6V")}


def swing(n=600, rate=1000.0, jitter=0.0, seed=0):
    """Smooth arm and pendulum motion (rad) like a swing test; optional time-stamp jitter."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate + jitter * rng.uniform(0, 1 / rate, n)
    q = np.stack([0.8 * np.sin(2 * np.pi * 0.5 * t), 0.5 * np.sin(2 * np.pi * 1.6 * t)], -1)
    qd = np.stack([0.8 * np.pi * np.cos(np.pi * t),
                   0.5 * 3.2 * np.pi * np.cos(2 * np.pi * 1.6 * t)], -1)
    v = np.round(2 * np.sin(2 * np.pi * 3 * t), 3)
    return t, q, v, qd


def make(qd=True, convention=LAB, hold="zoh", **kw) -> Trajectory:
    t, q, v, w = swing(**kw)
    return Trajectory(t, q, v, w if qd else None, hold=hold, convention=convention)


def write_csv(path: Path, header: str, rows: np.ndarray, comment: str | None = None):
    text = "" if comment is None else comment + "\n"
    text += header + "\n" + "\n".join(",".join(repr(float(x)) for x in r) for r in rows) + "\n"
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt") as f:
        f.write(text)
    return path


def same(a: Trajectory, b: Trajectory):
    # Exact: CSV writes 17 significant digits, which round-trip float64 exactly.
    for name in ("t", "q", "v"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert (a.qd is None) == (b.qd is None)
    if a.qd is not None:
        np.testing.assert_array_equal(np.asarray(a.qd), np.asarray(b.qd))
    assert a.convention == b.convention and a.hold == b.hold


# ------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("qd", [True, False])
def test_round_trip(tmp_path, suffix, qd):
    traj = make(qd=qd, convention=Convention("down", -1, 1), hold="continuous", jitter=0.5)
    path = write_trajectory(tmp_path / f"run{suffix}", traj)
    same(read_trajectory(path), traj)
    assert [p.name for p in tmp_path.iterdir()] == [f"run{suffix}"]  # no temporary left


def test_csv_layout(tmp_path):
    path = write_trajectory(tmp_path / "run.csv", make(convention=Convention("down")))
    lines = path.read_text().splitlines()
    assert lines[0] == "# sysid_jax: pendulum_zero=down hold=zoh arm_sign=1 pendulum_sign=1"
    assert lines[1] == "t,q1,q2,v,w1,w2"
    assert len(lines) == 2 + 600
    # the usual permissions of a new file (0666 less the umask), not a private 0600
    (probe := tmp_path / "probe").touch(mode=0o666)
    assert path.stat().st_mode & 0o777 == probe.stat().st_mode & 0o777


def test_gzip_is_gzip_and_deterministic(tmp_path):
    a = write_trajectory(tmp_path / "a.csv.gz", make())
    b = write_trajectory(tmp_path / "b.csv.gz", make())
    assert a.read_bytes()[:2] == b"\x1f\x8b" and a.read_bytes() == b.read_bytes()


def test_overwrite_replaces(tmp_path):
    path = tmp_path / "run.npz"
    write_trajectory(path, make(n=50))
    write_trajectory(path, make(n=80))
    assert read_trajectory(path).n_samples == 80


def test_defaults_without_metadata(tmp_path):
    t, q, v, _ = swing()
    path = write_csv(tmp_path / "plain.csv", "t,q1,q2,v", np.column_stack([t, q, v]))
    traj = read_trajectory(path)
    assert traj.convention == LAB and traj.hold == "zoh" and traj.qd is None
    np.testing.assert_array_equal(np.asarray(traj.q), q)


def test_arguments_override_metadata(tmp_path):
    path = write_trajectory(tmp_path / "run.csv", make(convention=Convention("down", 1, -1)))
    traj = read_trajectory(path, pendulum_zero="up", arm_sign=-1, hold="continuous")
    assert traj.convention == Convention("up", -1, -1) and traj.hold == "continuous"


def test_to_lab_of_down_file_shifts_pendulum_by_pi(tmp_path):
    traj = make(convention=Convention("down"))
    seed = read_trajectory(write_trajectory(tmp_path / "d.csv", traj)).to_lab()
    np.testing.assert_allclose(np.asarray(seed.q[:, 1]), np.asarray(traj.q[:, 1]) + np.pi,
                               rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(seed.q[:, 0]), np.asarray(traj.q[:, 0]))


# --------------------------------------------------------------------------- CSV features


def test_column_mapping_extra_columns_and_velocities(tmp_path):
    t, q, v, w = swing()
    rows = np.column_stack([t, v + 1, q[:, 1], q[:, 0], v, w, t * 0])
    path = write_csv(tmp_path / "log.csv.gz",
                     "time,u_effort,theta_pend,theta_arm,u_effort_corrected,w1,w2,junk", rows)
    columns = {"t": "time", "q1": "theta_arm", "q2": "theta_pend", "v": "u_effort_corrected"}
    traj = read_trajectory(path, columns=columns)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.v), v)
    np.testing.assert_array_equal(np.asarray(traj.qd), w)
    assert read_trajectory(path, columns=columns, use_velocities=False).qd is None


def test_comments_blank_lines_quotes_and_padding(tmp_path):
    t, q, v, _ = swing(n=20)
    body = "\n".join(f" {a!r}, {b!r},{c!r},{d!r} "
                     for a, b, c, d in zip(*(x.tolist() for x in (t, *q.T, v)), strict=True))
    path = tmp_path / "x.csv"
    path.write_text(f'# exported by a logger\n\n"t", "q1","q2" ,"v"\n{body}\n# end\n')
    np.testing.assert_array_equal(np.asarray(read_trajectory(path).q), q)


def test_degrees_and_counts(tmp_path):
    t, q, v, w = swing()
    deg = write_csv(tmp_path / "deg.csv", "t,q1,q2,v,w1,w2",
                    np.column_stack([t, np.degrees(q), v, np.degrees(w)]))
    traj = read_trajectory(deg, degrees=True)
    # One multiplication by pi/180 after the text round trip: a few ulps.
    np.testing.assert_allclose(np.asarray(traj.q), q, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(np.asarray(traj.qd), w, rtol=1e-15, atol=1e-14)
    counts = np.round(q * 2048 / (2 * np.pi))
    cnt = write_csv(tmp_path / "cnt.csv", "t,q1,q2,v", np.column_stack([t, counts, v]))
    traj = read_trajectory(cnt, counts_per_rev=2048)
    # Quantised to one count: within half a step of the true angle.
    assert np.abs(np.asarray(traj.q) - q).max() <= np.pi / 2048 + 1e-12
    np.testing.assert_array_equal(np.asarray(traj.q), counts * (2 * np.pi / 2048))


def test_irregular_times_kept(tmp_path):
    traj = make(jitter=0.9)
    back = read_trajectory(write_trajectory(tmp_path / "j.csv", traj))
    np.testing.assert_array_equal(np.asarray(back.t), np.asarray(traj.t))
    assert np.ptp(np.diff(np.asarray(back.t))) > 1e-4


def test_degrees_check_spares_wrapped_spinning_and_swung_up_radians(tmp_path):
    t = np.arange(20000) / 1000.0
    spin = np.pi + 20 * t  # a spinning pendulum, unwrapped: 400 rad, one direction
    wrapped = (spin + np.pi) % (2 * np.pi) - np.pi  # the same angle wrapped to [-pi, pi)
    # Three swings over the top and back (3.5 pi each way, as the simulated QUBE swing test
    # makes two of), then 35 ordinary swings.
    swung = np.pi + np.where(t < 1.8, 1.75 * np.pi, 1.0) * np.sin(2 * np.pi * t)
    v = np.zeros_like(t)
    for q2 in (spin, wrapped, swung):
        rows = np.column_stack([t, 300 + 5 * t, q2, v])
        read_trajectory(write_csv(tmp_path / "s.csv", "t,q1,q2,v", rows))


# ---------------------------------------------------------------------------- NPZ and MAT


def test_npz_separate_arrays(tmp_path):
    t, q, v, w = swing()
    path = tmp_path / "sep.npz"
    np.savez(path, t=t, q1=q[:, 0], q2=q[:, 1], v=v, w1=w[:, 0], w2=w[:, 1],
             pendulum_zero="down", arm_sign=-1)
    traj = read_trajectory(path)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.qd), w)
    assert traj.convention == Convention("down", -1, 1)


def test_mat_plain_variables_row_vectors_and_tout(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "a.mat"
    sio.savemat(path, {"tout": t, "q": q, "u": v})  # 1-D arrays are saved as row vectors
    traj = read_trajectory(path, columns={"v": "u"})
    np.testing.assert_array_equal(np.asarray(traj.t), t)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.v), v)


def test_mat_arrays_with_time_first(tmp_path):
    """Simulink Scope 'Array' format: each variable is [time, values]."""
    t, q, v, _ = swing()
    path = tmp_path / "c.mat"
    sio.savemat(path, {"q": np.column_stack([t, q]), "v": np.column_stack([t, v])})
    traj = read_trajectory(path)
    np.testing.assert_array_equal(np.asarray(traj.t), t)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.v), v)


def test_mat_one_matrix_by_column_index(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "m.mat"
    sio.savemat(path, {"data": np.column_stack([t, q, v])})
    traj = read_trajectory(path, columns={"t": "data[0]", "q1": "data[1]", "q2": "data[2]",
                                          "v": "data[3]"})
    np.testing.assert_array_equal(np.asarray(traj.q), q)


def _signal(values, label="", block="model/To Workspace"):
    return {"values": values, "dimensions": values.shape[1] if values.ndim == 2 else 1,
            "label": label, "blockName": block}


def test_mat_structure_with_time_to_workspace(tmp_path):
    """Two 'To Workspace' blocks (Structure With Time), named q and v, plus the model's tout."""
    t, q, v, _ = swing()
    path = tmp_path / "b.mat"
    sio.savemat(path, {
        "q": {"time": t[:, None], "signals": _signal(q, block="furuta/To Workspace")},
        "v": {"time": t[:, None], "signals": _signal(v[:, None], block="furuta/To Workspace1")},
        "tout": t[:, None],
    })
    traj = read_trajectory(path, pendulum_zero="down")
    np.testing.assert_array_equal(np.asarray(traj.t), t)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.v), v)
    assert traj.convention.pendulum_zero == "down"


def test_mat_scope_with_several_labelled_signals(tmp_path):
    t, q, v, w = swing()
    sig = np.empty((1, 3), dtype=object)
    sig[0, 0] = _signal(q[:, 0], "theta_arm", "furuta/Encoder arm")
    sig[0, 1] = _signal(q[:, 1], "theta_pend", "furuta/Encoder pendulum")
    sig[0, 2] = _signal(v, "", "furuta/Voltage")
    path = tmp_path / "scope.mat"
    sio.savemat(path, {"ScopeData": {"time": t, "signals": sig, "blockName": "furuta/Scope"}})
    traj = read_trajectory(path, columns={"q1": "theta_arm", "q2": "theta_pend",
                                          "v": "Voltage"})
    np.testing.assert_array_equal(np.asarray(traj.t), t)
    np.testing.assert_array_equal(np.asarray(traj.q), q)
    np.testing.assert_array_equal(np.asarray(traj.v), v)


# ----------------------------------------------------------------------------- atomic write


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_failed_write_leaves_no_file(tmp_path, monkeypatch, suffix):
    path = tmp_path / f"run{suffix}"
    write_trajectory(path, make(n=50))
    before = path.read_bytes()

    def broken(f, *args):
        f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setitem(_formats.WRITERS, suffix, broken)
    with pytest.raises(OSError, match="disk full"):
        write_trajectory(path, make(n=80))
    assert path.read_bytes() == before  # the old file is untouched
    with pytest.raises(OSError, match="disk full"):
        write_trajectory(tmp_path / f"new{suffix}", make())
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"run{suffix}"]


def test_batched_write_refused_and_leaves_no_file(tmp_path):
    batch = stack([make(n=50), make(n=60)])
    path = tmp_path / "batch.csv"
    with pytest.raises(ValueError, match=r"batch\.csv.*batched.*one file per experiment"):
        write_trajectory(path, batch)
    assert list(tmp_path.iterdir()) == []
    for i, tr in enumerate(batch.unpad()):  # what the message suggests works
        write_trajectory(tmp_path / f"run{i}.csv", tr)
    assert read_trajectory(tmp_path / "run1.csv").n_samples == 60


# ------------------------------------------------------------------------------ shared logs


def _file_columns(name):
    path = DATA / f"{name}.csv.gz"
    with gzip.open(path, "rt") as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    return {h: data[:, i] for i, h in enumerate(header)}


def test_logs_present():
    assert len(LOGS) == 13 and macstepien_logs() == LOGS


@pytest.mark.parametrize("name", LOGS)
def test_load_every_log(name):
    cols = _file_columns(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        traj = load_macstepien(name)
    quality = [w for w in caught if issubclass(w.category, DataQualityWarning)]
    assert len(quality) == (name in UNLOGGED)
    t = np.asarray(traj.t)
    np.testing.assert_array_equal(t, cols["t"])  # irregular stamps kept, not resampled
    assert np.ptp(np.diff(t)) > 1e-4  # jitter of at least 0.1 ms on ~1.8 ms
    np.testing.assert_array_equal(np.asarray(traj.q[:, 0]), cols["theta_arm"])
    np.testing.assert_array_equal(np.asarray(traj.q[:, 1]), cols["theta_pend"])
    v = cols.get("u_effort_corrected", cols["u_effort"])
    np.testing.assert_array_equal(np.asarray(traj.v), v)
    assert traj.qd is None and traj.hold == "zoh"
    assert traj.convention == Convention("down", arm_sign=1, pendulum_sign=-1)
    # Lab convention: q2 = 0 upright; the log's 0 is hanging down and its direction is flipped.
    np.testing.assert_allclose(np.asarray(traj.to_lab().q[:, 1]), np.pi - cols["theta_pend"],
                               rtol=0, atol=1e-12)


def test_signal_response_uses_corrected_input():
    cols = _file_columns("hardware_signal_response")
    traj = load_macstepien("hardware_signal_response")
    during = (cols["t"] > 5.0) & (cols["t"] < 6.8)  # the command missing from u_effort
    assert np.all(cols["u_effort"][during] == 0)
    np.testing.assert_array_equal(np.asarray(traj.v)[during], 0.1)


def test_velocities_only_when_asked():
    cols = _file_columns("oscillations")
    traj = load_macstepien("oscillations", use_velocities=True)
    np.testing.assert_array_equal(np.asarray(traj.qd),
                                  np.column_stack([cols["dtheta_arm"], cols["dtheta_pend"]]))


def test_start_drops_unlogged_interval():
    cols = _file_columns("hardware_step_response_3V")
    first = float(cols["t"][np.argmax(cols["u_effort"] != 0)])
    with pytest.warns(DataQualityWarning, match=re.escape(f"start={first!r}")):
        load_macstepien("hardware_step_response_3V")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        traj = load_macstepien("hardware_step_response_3V", start=first)
    assert float(traj.t[0]) == first and float(traj.v[0]) == 3.0
    assert traj.n_samples == int(np.sum(cols["t"] >= first))


@pytest.mark.parametrize("name", ["hardware_step_response_2V", "hardware_step_response_0575"])
def test_signs_make_physical_sense(name):
    """In the lab convention a step of positive voltage on the hanging pendulum at rest gives
    q1'' > 0 and q2'' = (coupling / pendulum_inertia) q1'' > 0 (coupling > 0)."""
    traj = load_macstepien(name).to_lab()
    t, q, v = np.asarray(traj.t), np.asarray(traj.q), np.asarray(traj.v)
    k = int(np.argmax(v > 0))
    after = (t > t[k]) & (t < t[k] + 0.1)
    assert np.all(q[k - 50:k, 0] == q[k, 0])  # at rest before the step
    assert np.all(q[after, 0] >= q[k, 0]) and q[after, 0][-1] - q[k, 0] > 0.3
    assert q[after, 1][-1] - q[k, 1] > 0.2
    # and the hanging pendulum is at q2 = pi (mod 2 pi) in the lab convention
    assert abs(np.cos(q[k, 1]) + 1) < 1e-2


def test_lookup_by_path_and_env(tmp_path, monkeypatch):
    src = DATA / "hardware_step_response_2V.csv.gz"
    n = load_macstepien(src).n_samples
    shutil.copy(src, tmp_path / "mine.csv.gz")
    monkeypatch.setenv("SYSID_JAX_DATA", str(tmp_path))
    assert macstepien_logs() == ["mine"]
    assert load_macstepien("mine").n_samples == n
    with pytest.raises(FileNotFoundError, match=r"no log named 'hardware_step_response_2V'.*mine"):
        load_macstepien("hardware_step_response_2V")
    (tmp_path / "furuta_macstepien").mkdir()  # a data root with the usual subfolder
    shutil.copy(src, tmp_path / "furuta_macstepien" / "other.csv.gz")
    assert macstepien_logs() == ["other"]


def test_unknown_log_lists_available():
    with pytest.raises(FileNotFoundError, match=r"no log named 'nope'.*oscillations"):
        load_macstepien("nope")
    with pytest.raises(FileNotFoundError, match="missing.csv.gz"):
        load_macstepien("some/dir/missing.csv.gz")


def test_importing_io_does_not_import_jax():
    code = "import sys, sysid_jax._data.files; assert 'jax' not in sys.modules, 'jax imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
