"""D1 source (c): recorded steady-state data from a look-up table file.

File format (NPZ, ``numpy.savez``; or CSV, one row per sample):

NPZ arrays
    ``omega``     (N,)            fundamental frequency of each sample (rad/s)
    ``x_coeffs``  (N, n, 2 n_x + 1) TFS coefficients of x_d (eq3.13; column 0 is twice the mean)
    ``u``         (N, S, n)       the recorded steady-state control over exactly one period,
                                  sampled at t_j = j T / S, j = 0 .. S-1 (T = 2 pi / omega)
    ``params``    (N, P)          optional: the plant parameters, if known

CSV columns (header required): ``omega``, then ``x{i}_c{k}`` for joint i = 1..n and
coefficient k = 0..2 n_x, then ``u{i}_s{j}`` for joint i and sample j = 0..S-1.

Either way the loader checks shapes and finiteness before anything else and returns the same
TensorDict layout as :func:`metarl.data.steady_state.make_steady_state_data` (u_coeffs by the
FFT of the period).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from metarl.fourier import tfs_fit_period


def load_lookup_table(path: str | Path, n_u: int) -> TensorDict:
    """Read a look-up table (.npz or .csv) into D1/D2 form; ``n_u`` harmonics for C_uss."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no look-up table at {path}")
    if path.suffix == ".npz":
        with np.load(path) as f:
            missing = {"omega", "x_coeffs", "u"} - set(f.files)
            if missing:
                raise ValueError(f"{path} lacks the arrays {sorted(missing)}")
            arrays = {k: np.asarray(f[k], dtype=np.float64) for k in f.files}
    elif path.suffix == ".csv":
        arrays = _read_csv(path)
    else:
        raise ValueError(f"look-up tables are .npz or .csv files, got {path.name}")
    omega, x, u = arrays["omega"], arrays["x_coeffs"], arrays["u"]
    N = omega.shape[0]
    if omega.ndim != 1 or x.ndim != 3 or u.ndim != 3 or x.shape[0] != N or u.shape[0] != N:
        raise ValueError(
            f"shapes must be omega (N,), x_coeffs (N, n, 2n_x+1), u (N, S, n); got {omega.shape}, {x.shape}, {u.shape}"
        )
    if x.shape[1] != u.shape[2] or x.shape[2] % 2 != 1:
        raise ValueError(
            f"x_coeffs {x.shape} and u {u.shape} disagree on the joints, or x_coeffs has no 2n_x+1 columns"
        )
    if 2 * n_u >= u.shape[1]:
        raise ValueError(f"{u.shape[1]} samples per period cannot resolve n_u = {n_u} harmonics")
    for name, a in arrays.items():
        if not np.isfinite(a).all():
            raise ValueError(f"{path}: {name} holds non-finite values")
    if not (omega > 0).all():
        raise ValueError(f"{path}: omega must be > 0")
    u_t = torch.from_numpy(u)
    w = torch.from_numpy(omega)
    out = {
        "omega": w,
        "x_coeffs": torch.from_numpy(x),
        "u": u_t,
        "u_coeffs": tfs_fit_period(u_t, n_u, 0.0, w[:, None, None]),
    }
    if "params" in arrays:
        out["params"] = torch.from_numpy(arrays["params"])
    return TensorDict(out, batch_size=[N])


def save_lookup_table(path: str | Path, data: TensorDict) -> None:
    """Write ``omega``, ``x_coeffs``, ``u`` (and ``params``) of a D1 TensorDict as NPZ, atomically."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.npz")
    arrays = {k: data[k].numpy() for k in ("omega", "x_coeffs", "u", "params") if k in data.keys()}
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _read_csv(path: Path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} has no rows")
    cols = rows[0].keys()
    xc = sorted({(int(m[1]), int(m[2])) for c in cols if (m := re.fullmatch(r"x(\d+)_c(\d+)", c))})
    us = sorted({(int(m[1]), int(m[2])) for c in cols if (m := re.fullmatch(r"u(\d+)_s(\d+)", c))})
    if "omega" not in cols or not xc or not us:
        raise ValueError(f"{path}: need columns omega, x<i>_c<k> and u<i>_s<j>")
    n, nc = max(i for i, _ in xc), max(k for _, k in xc) + 1
    S = max(j for _, j in us) + 1
    try:
        omega = np.array([float(r["omega"]) for r in rows])
        x = np.array([[[float(r[f"x{i}_c{k}"]) for k in range(nc)] for i in range(1, n + 1)] for r in rows])
        u = np.array([[[float(r[f"u{i}_s{j}"]) for i in range(1, n + 1)] for j in range(S)] for r in rows])
    except (KeyError, ValueError) as err:
        raise ValueError(f"{path}: missing or non-numeric cell ({err})") from err
    return {"omega": omega, "x_coeffs": x, "u": u}
