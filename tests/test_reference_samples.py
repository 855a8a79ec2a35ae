"""A reference known only as samples (metarl.envs.reference_samples): read as numpy reads it, and every bad file refused
naming its path and the failing row."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metarl.envs.reference_samples import load_reference_samples

T = np.arange(0, 2.0, 0.01)
Q = np.column_stack([0.8 + 0.2 * np.cos(2 * np.pi * T), np.sin(2 * np.pi * T)])


def _csv(tmp_path, rows, header="t,q1,q2", name="ref.csv"):
    path = tmp_path / name
    path.write_text(
        (header + "\n" if header else "") + "\n".join(",".join(f"{v:.17g}" for v in r) for r in rows) + "\n"
    )
    return path


def test_csv_and_npz_read_as_numpy_reads_them(tmp_path):
    rows = np.column_stack([T, Q])
    expected = np.loadtxt(_csv(tmp_path, rows), delimiter=",", skiprows=1)  # numpy's own reader
    for path in (_csv(tmp_path, rows), _csv(tmp_path, rows, header=None)):
        s = load_reference_samples(path, 2, period=1.0)
        assert s.t.dtype == torch.float64 and s.q_d.shape == (len(T), 2)
        np.testing.assert_array_equal(s.t.numpy(), expected[:, 0])
        np.testing.assert_array_equal(s.q_d.numpy(), expected[:, 1:])
    np.savez(tmp_path / "ref.npz", t=T, q_d=Q)
    s = load_reference_samples(tmp_path / "ref.npz", 2, period=1.0)
    np.testing.assert_array_equal(s.q_d.numpy(), Q)
    assert s.duration == pytest.approx(T[-1] - T[0])
    np.savez(tmp_path / "one.npz", t=T, q_d=Q[:, 0])  # one joint: q_d may be (T,)
    assert load_reference_samples(tmp_path / "one.npz", 1, period=1.0).q_d.shape == (len(T), 1)


def test_a_bad_file_is_refused_naming_its_path_and_row(tmp_path):
    rows = np.column_stack([T, Q])
    back = rows.copy()
    back[50, 0] = back[49, 0]  # t stalls at the file's line 52 (header + 1-based)
    nan = rows.copy()
    nan[10, 2] = np.nan
    for path, message in [
        (_csv(tmp_path, back, name="back.csv"), r"back.csv: t must increase strictly; line 52"),
        (_csv(tmp_path, nan, name="nan.csv"), r"nan.csv: line 12 has a non-finite value"),
        (_csv(tmp_path, rows[:, :2], name="narrow.csv"), r"1 joint columns after t, the plant has 2"),
        (_csv(tmp_path, rows[:50], name="short.csv"), r"span 0.49 s, less than one period \(1 s\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            load_reference_samples(path, 2, period=1.0)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("t,q1,q2\n0,1,2\n0.1,1\n")
    with pytest.raises(ValueError, match="ragged.csv: line 3 has 2 columns, line 2 has 3"):
        load_reference_samples(ragged, 2, period=1.0)
    words = tmp_path / "words.csv"
    words.write_text("t,q1,q2\n0,1,2\n0.1,one,2\n")
    with pytest.raises(ValueError, match="words.csv: line 3 is not a row of numbers"):
        load_reference_samples(words, 2, period=1.0)
    np.savez(tmp_path / "bad.npz", time=T, q_d=Q)
    with pytest.raises(ValueError, match=r"needs arrays 't' and 'q_d'; it has no \['t'\]"):
        load_reference_samples(tmp_path / "bad.npz", 2, period=1.0)
    with pytest.raises(FileNotFoundError, match="no reference samples at"):
        load_reference_samples(tmp_path / "nope.csv", 2, period=1.0)
    with pytest.raises(ValueError, match="period must be finite"):
        load_reference_samples(_csv(tmp_path, rows), 2, period=float("nan"))
