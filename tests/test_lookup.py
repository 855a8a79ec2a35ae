import numpy as np
import pytest
import torch

from metarl.data.lookup import load_lookup_table, save_lookup_table
from metarl.data.steady_state import SteadyStateDataConfig, make_steady_state_data


@pytest.fixture(scope="module")
def d1():
    return make_steady_state_data(SteadyStateDataConfig(n_samples=12, samples_per_period=32))


def test_npz_round_trip_gives_the_same_coefficients(d1, tmp_path):
    save_lookup_table(tmp_path / "table.npz", d1)
    back = load_lookup_table(tmp_path / "table.npz", n_u=5)
    for key in ("omega", "x_coeffs", "u", "u_coeffs", "params"):
        torch.testing.assert_close(back[key], d1[key], rtol=0, atol=1e-12)


def test_csv_table(d1, tmp_path):
    n, S = 2, 32
    header = (
        ["omega"]
        + [f"x{i}_c{k}" for i in range(1, n + 1) for k in range(3)]
        + [f"u{i}_s{j}" for i in range(1, n + 1) for j in range(S)]
    )
    rows = []
    for r in range(4):
        row = [float(d1["omega"][r])] + d1["x_coeffs"][r].flatten().tolist() + d1["u"][r].T.flatten().tolist()
        rows.append(",".join(repr(v) for v in row))
    (tmp_path / "t.csv").write_text(",".join(header) + "\n" + "\n".join(rows) + "\n")
    back = load_lookup_table(tmp_path / "t.csv", n_u=5)
    torch.testing.assert_close(back["u_coeffs"], d1["u_coeffs"][:4], rtol=0, atol=1e-9)


def test_bad_tables_are_rejected(d1, tmp_path):
    with pytest.raises(FileNotFoundError):
        load_lookup_table(tmp_path / "none.npz", 5)
    np.savez(tmp_path / "a.npz", omega=np.ones(3), x_coeffs=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match="lacks"):
        load_lookup_table(tmp_path / "a.npz", 5)
    np.savez(tmp_path / "b.npz", omega=np.ones(3), x_coeffs=np.zeros((3, 2, 3)), u=np.full((3, 32, 2), np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        load_lookup_table(tmp_path / "b.npz", 5)
    np.savez(tmp_path / "c.npz", omega=np.ones(3), x_coeffs=np.zeros((3, 2, 3)), u=np.zeros((3, 8, 2)))
    with pytest.raises(ValueError, match="cannot resolve"):
        load_lookup_table(tmp_path / "c.npz", 5)
    with pytest.raises(ValueError, match=".npz or .csv"):
        (tmp_path / "d.txt").write_text("x")
        load_lookup_table(tmp_path / "d.txt", 5)
