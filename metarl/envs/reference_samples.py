"""A reference known only as samples: t and q_d(t) from a CSV or ``.npz`` file, read and checked.

The file a user records (motion capture, a planner): a CSV of rows ``t, q_1, ..., q_n`` (a header row of names allowed),
or an ``.npz`` with arrays ``t`` (T,) and ``q_d`` (T, n) (or (T,) for one joint). Checked before any work: the joints'
count, finite values, strictly increasing t, and a span of at least one period; a bad file is refused naming its path
and the row that fails (the CSV's line number, the ``.npz`` array's index). The FourierEncoder (eq3.13) is what turns
such samples into the (C_xd, omega) the CGAN reads (issue 39: not wired into the env yet).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True)
class ReferenceSamples:
    """A sampled reference."""

    t: torch.Tensor
    """(T,) the sample times (s), strictly increasing, float64"""
    q_d: torch.Tensor
    """(T, n) the joints' reference positions (rad), float64"""

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def _csv_rows(path: Path) -> tuple[np.ndarray, list[int]]:
    """The numeric rows of a CSV (a first row of names skipped) and each row's line number in the file."""
    rows, lines, header = [], [], False
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not rows and not header and not any(_is_number(c) for c in cells):  # the first row: the columns' names
                header = True
                continue
            raise ValueError(f"{path}: line {number} is not a row of numbers: {line.strip()!r}") from None
        if rows and len(values) != len(rows[0]):
            raise ValueError(f"{path}: line {number} has {len(values)} columns, line {lines[0]} has {len(rows[0])}")
        rows.append(values)
        lines.append(number)
    if not rows:
        raise ValueError(f"{path}: no rows of numbers")
    return np.asarray(rows, dtype=np.float64), lines


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_reference_samples(path: str | Path, n_dof: int, period: float) -> ReferenceSamples:
    """The samples of ``path`` for a plant of ``n_dof`` joints, spanning at least ``period`` seconds (one period of the
    reference: the encoder needs one to settle), every check as the module docstring says."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no reference samples at {path}")
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period must be finite and > 0, got {period}")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("t", "q_d") if k not in data.files]
            if missing:
                raise ValueError(
                    f"{path}: an .npz of reference samples needs arrays 't' and 'q_d'; it has no {missing} (it has "
                    f"{data.files})"
                )
            t, q = np.asarray(data["t"], dtype=np.float64), np.asarray(data["q_d"], dtype=np.float64)
        q = q[:, None] if q.ndim == 1 else q
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise ValueError(f"{path}: t must be (T,) and q_d (T, n) with the same T, got {t.shape} and {q.shape}")
        where = [f"index {i}" for i in range(len(t))]
    else:
        rows, lines = _csv_rows(path)
        t, q = rows[:, 0], rows[:, 1:]
        where = [f"line {n}" for n in lines]
    if q.shape[1] != n_dof:
        raise ValueError(f"{path}: {q.shape[1]} joint columns after t, the plant has {n_dof} joints")
    bad = ~np.isfinite(np.column_stack([t, q])).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{path}: {where[k]} has a non-finite value: t = {t[k]}, q_d = {q[k].tolist()}")
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0)) + 1
        raise ValueError(f"{path}: t must increase strictly; {where[k]} has t = {t[k]} after {t[k - 1]}")
    if len(t) < 2 or t[-1] - t[0] < period:
        raise ValueError(
            f"{path}: the samples span {t[-1] - t[0] if len(t) > 1 else 0.0:.4g} s, less than one period ({period:.4g} "
            "s)"
        )
    return ReferenceSamples(torch.from_numpy(t.copy()), torch.from_numpy(np.ascontiguousarray(q)))
