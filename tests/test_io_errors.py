"""Every validation path of the file readers and writers: the message names the file, the
column or argument at fault, and what to do."""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.io as sio

from sysid_jax._data.files import check_arrays, read_trajectory, write_trajectory
from sysid_jax._model.trajectory import Trajectory, stack
from test_io import make, swing, write_csv


def csv_file(tmp_path, header="t,q1,q2,v", rows=None, name="bad.csv", comment=None):
    if rows is None:
        t, q, v, _ = swing()
        rows = np.column_stack([t, q, v])
    return write_csv(tmp_path / name, header, rows, comment)


def named(path, *parts):
    """A regex: the file's name, then each part, in order."""
    return re.escape(str(path)) + "".join(".*" + p for p in parts)


def test_missing_column_lists_found_and_suggests_columns(tmp_path):
    path = csv_file(tmp_path, header="t,q1,theta_pend,v")
    with pytest.raises(ValueError, match=named(path, "'q2'", "found: .*theta_pend",
                                               r"columns=\{'q2'")):
        read_trajectory(path)


def test_mapped_column_missing(tmp_path):
    path = csv_file(tmp_path)
    with pytest.raises(ValueError, match=named(path, "'u_eff' for v", "maps v to 'u_eff'")):
        read_trajectory(path, columns={"v": "u_eff"})


def test_unknown_columns_key(tmp_path):
    with pytest.raises(ValueError, match=r"`columns` has unknown keys \['theta'\]"):
        read_trajectory(csv_file(tmp_path), columns={"theta": "q1"})


def test_one_velocity_column_only(tmp_path):
    t, q, v, w = swing()
    path = csv_file(tmp_path, "t,q1,q2,v,w1", np.column_stack([t, q, v, w[:, 0]]))
    with pytest.raises(ValueError, match=named(path, "'w2' for w2")):
        read_trajectory(path)
    assert read_trajectory(path, use_velocities=False).qd is None


@pytest.mark.parametrize(("col", "row", "bad"), [(2, 5, np.nan), (3, 17, np.inf), (0, 0, np.nan)])
def test_nan_or_inf_names_column_and_row(tmp_path, col, row, bad):
    t, q, v, _ = swing()
    rows = np.column_stack([t, q, v])
    rows[row, col] = bad
    rows[row + 3, col] = bad  # the first bad row is reported
    path = csv_file(tmp_path, rows=rows)
    name = ["t", "q1", "q2", "v"][col]
    with pytest.raises(ValueError, match=named(path, f"column {name} has 2 NaN", f"row {row} ")):
        read_trajectory(path)


def test_unreadable_field_reported_as_row(tmp_path):
    path = csv_file(tmp_path)
    lines = path.read_text().splitlines()
    fields = lines[1 + 9].split(",")
    fields[1] = ""  # data row 9, empty q1
    lines[1 + 9] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=named(path, "column q1 has 1 NaN, infinite or "
                                               "unreadable", "row 9 ")):
        read_trajectory(path)
    # With a mapping the message quotes both names.
    path.write_text(path.read_text().replace("t,q1,q2,v", "t,theta_arm,q2,v"))
    with pytest.raises(ValueError, match=named(path, r"q1 \('theta_arm' in the file\)", "row 9 ")):
        read_trajectory(path, columns={"q1": "theta_arm"})


def test_time_not_increasing(tmp_path):
    t, q, v, _ = swing()
    t[40] = t[39]
    path = csv_file(tmp_path, rows=np.column_stack([t, q, v]))
    with pytest.raises(ValueError, match=named(path, "strictly increasing", "row 40 ")):
        read_trajectory(path)


def test_too_few_samples(tmp_path):
    t, q, v, _ = swing(n=6)
    path = csv_file(tmp_path, rows=np.column_stack([t, q, v]))
    with pytest.raises(ValueError, match=named(path, "only 6 samples", "at least 7")):
        read_trajectory(path)


def test_degrees_detected_in_a_swing(tmp_path):
    t, q, v, _ = swing(n=3000)
    path = csv_file(tmp_path, rows=np.column_stack([t, np.degrees(q), v]))
    with pytest.raises(ValueError, match=named(path, "looks like degrees", "degrees=True")):
        read_trajectory(path)
    np.testing.assert_allclose(np.asarray(read_trajectory(path, degrees=True).q), q,
                               rtol=1e-15, atol=1e-15)
    read_trajectory(path, check_units=False)  # the escape hatch


def test_degrees_detected_in_a_slow_small_swing(tmp_path):
    """A 6-degree swing around hanging at 0.3 Hz: too slow for the speed test, caught by the
    back-and-forth excursions of more than 1.5 turns."""
    t = np.arange(20000) / 1000.0
    q2 = 180 + 6 * np.sin(2 * np.pi * 0.3 * t)
    rows = np.column_stack([t, 0 * t, q2, 0 * t])
    path = csv_file(tmp_path, rows=rows)
    with pytest.raises(ValueError, match=named(path, "angle q2 looks like degrees",
                                               "swings go back and forth")):
        read_trajectory(path)


def test_npz_input_and_angles_of_different_lengths(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "short.npz"
    np.savez(path, t=t, q=q, v=v[:-10])
    with pytest.raises(ValueError, match=named(path, "input v", "must have shape", "same length")):
        read_trajectory(path)


def test_npz_q_wrong_shape(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "qT.npz"
    np.savez(path, t=t, q=q.T, v=v)
    with pytest.raises(ValueError, match=named(path, r"`q` \(for q\) has shape \(2, 600\)")):
        read_trajectory(path)


def test_mat_angles_of_different_lengths(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "len.mat"
    sio.savemat(path, {"t": t, "q1": q[:, 0], "q2": q[:-1, 1], "v": v})
    with pytest.raises(ValueError, match=named(path, "q1", "600 samples but q2", "599")):
        read_trajectory(path)


def test_mat_structure_with_several_signals_needs_a_label(tmp_path):
    t, q, v, _ = swing()
    sig = np.empty((1, 2), dtype=object)
    sig[0, 0] = {"values": q, "label": "angles", "blockName": "m/a"}
    sig[0, 1] = {"values": v, "label": "volts", "blockName": "m/b"}
    path = tmp_path / "scope.mat"
    sio.savemat(path, {"q": {"time": t, "signals": sig}, "v": v, "t": t})
    with pytest.raises(ValueError, match=named(path, "`q`", "2 signals", "angles")):
        read_trajectory(path)
    assert read_trajectory(path, columns={"q": "angles"}).n_samples == 600


def test_mat_time_vectors_disagree(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "times.mat"
    sio.savemat(path, {"q": np.column_stack([t, q]), "v": np.column_stack([t + 1e-3, v])})
    with pytest.raises(ValueError, match=named(path, "own time vector")):
        read_trajectory(path)


def test_mat_column_index_out_of_range(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "data.mat"
    sio.savemat(path, {"data": np.column_stack([t, q, v])})
    with pytest.raises(ValueError, match=named(path, r"data\[7\]", "no column 7")):
        read_trajectory(path, columns={"t": "data[0]", "q1": "data[1]", "q2": "data[2]",
                                       "v": "data[7]"})


def test_mat_without_time(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "notime.mat"
    sio.savemat(path, {"q": q, "v": v})
    with pytest.raises(ValueError, match=named(path, "'t' for t", "found: q, v")):
        read_trajectory(path)


def test_mat_cell_or_object_variable(tmp_path):
    t, q, _, _ = swing()
    path = tmp_path / "cell.mat"
    sio.savemat(path, {"t": t, "q": q, "v": np.array([[1.0, "volts"]], dtype=object)})
    with pytest.raises(ValueError, match=named(path, "`v` .for v. is unsupported: a cell array",
                                               "timeseries are not readable")):
        read_trajectory(path)


def test_mat_v73_is_refused_with_advice(tmp_path):
    path = tmp_path / "v73.mat"
    header = b"MATLAB 7.3 MAT-file, HDF5 schema 1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM"
    path.write_bytes(header + bytes(512))  # the header scipy reads to detect v7.3 (HDF5)
    with pytest.raises(ValueError, match=named(path, "v7.3", "-v7")):
        read_trajectory(path)


def test_csv_without_header(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "nohead.csv"
    np.savetxt(path, np.column_stack([t, q, v]), delimiter=",")
    with pytest.raises(ValueError, match=named(path, "numbers, not a header", "t,q1,q2,v")):
        read_trajectory(path)


def test_csv_ragged_row(tmp_path):
    path = csv_file(tmp_path)
    lines = path.read_text().splitlines()
    lines[4] += ",1.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=named(path, "data row 3 has 5 fields", "4 columns")):
        read_trajectory(path)


def test_bad_metadata_and_arguments(tmp_path):
    path = csv_file(tmp_path, comment="# sysid_jax: pendulum_zero=sideways")
    with pytest.raises(ValueError, match=named(path, "metadata pendulum_zero", "'sideways'")):
        read_trajectory(path)
    read_trajectory(path, pendulum_zero="down")  # an argument overrides the metadata
    with pytest.raises(ValueError, match="`arm_sign` must be one of"):
        read_trajectory(csv_file(tmp_path, name="ok.csv"), arm_sign=2)
    with pytest.raises(ValueError, match="`hold` must be one of"):
        read_trajectory(csv_file(tmp_path, name="ok.csv"), hold="foh")
    with pytest.raises(ValueError, match="either `degrees=True` or `counts_per_rev`"):
        read_trajectory(csv_file(tmp_path, name="ok.csv"), degrees=True, counts_per_rev=2048)
    with pytest.raises(ValueError, match="`counts_per_rev` must be a positive"):
        read_trajectory(csv_file(tmp_path, name="ok.csv"), counts_per_rev=0)


def test_unsupported_suffix(tmp_path):
    with pytest.raises(ValueError, match=named(tmp_path / "x.txt", "suffix must be one of")):
        read_trajectory(tmp_path / "x.txt")
    with pytest.raises(ValueError, match=named(tmp_path / "x.h5", r"\.csv, \.csv\.gz")):
        write_trajectory(tmp_path / "x.h5", make())
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_padding(tmp_path):
    padded = stack([make(n=50), make(n=60)])[0]  # first experiment, padded to 60
    with pytest.raises(ValueError, match=named(tmp_path / "p.csv", "padded samples")):
        write_trajectory(tmp_path / "p.csv", padded)
    assert list(tmp_path.iterdir()) == []


def test_check_arrays_for_the_hardware_reader():
    t, q, v, w = swing()
    out = check_arrays(t.tolist(), q, v, w, "serial:/dev/ttyUSB0")
    assert all(isinstance(x, np.ndarray) and x.dtype == np.float64 for x in out)
    with pytest.raises(ValueError, match="serial:/dev/ttyUSB0: velocities qd must have shape"):
        check_arrays(t, q, v, w[:-1], "serial:/dev/ttyUSB0")
    with pytest.raises(ValueError, match=r"serial:/dev/ttyUSB0: times t must be one column"):
        check_arrays(t[:, None], q, v, None, "serial:/dev/ttyUSB0")
    with pytest.raises(ValueError, match="serial:/dev/ttyUSB0: the data are not numeric"):
        check_arrays(t, q, ["a"] * 600, None, "serial:/dev/ttyUSB0")
    Trajectory(*out[:3], out[3])  # what it returns builds a Trajectory


def test_only_second_velocity_column(tmp_path):
    t, q, v, w = swing()
    path = csv_file(tmp_path, "t,q1,q2,v,w2", np.column_stack([t, q, v, w[:, 1]]))
    with pytest.raises(ValueError, match=named(path, "'w1' for w1")):
        read_trajectory(path)


def test_mapped_matrix_missing(tmp_path):
    t, q, v, _ = swing()
    path = tmp_path / "m.npz"
    np.savez(path, t=t, q=q, v=v)
    with pytest.raises(ValueError, match=named(path, "'angles' for q", "found: q, t, v")):
        read_trajectory(path, columns={"q": "angles"})


@pytest.mark.parametrize("suffix", [".csv.gz", ".npz", ".mat"])
def test_corrupt_file_named(tmp_path, suffix):
    path = tmp_path / f"junk{suffix}"
    path.write_bytes(b"\x00\x01 this is not a data file \xff" * 10)
    with pytest.raises(ValueError, match=named(path, "not a readable")):
        read_trajectory(path)
