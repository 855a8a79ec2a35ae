"""The P-weighted TFS loss of eq3.27: the mean over one period of |u_ss - u_ss-hat|^2 in coefficients."""

from __future__ import annotations

import torch
from torch import nn


def tfs_weight(n_harmonics: int, dtype=torch.float64) -> torch.Tensor:
    """P = diag(1, 0.5, ..., 0.5) (2 n_u + 1,), the paper's weight (eq3.27): the mean of
    cos^2 and sin^2 over one period is 1/2. Our kernel's constant entry is 1/2 (the a_0 / 2
    convention of eq_Kernel), so the period mean of the offset's square is C_0^2 / 4: P weights the
    offset four times more than (1/T) int |u|^2 dt would."""
    w = torch.full((2 * n_harmonics + 1,), 0.5, dtype=dtype)
    w[0] = 1.0
    return w


class TFSLoss(nn.Module):
    """trace((C - C-hat) P (C - C-hat)^T), averaged over the batch (eq3.27 without the fixed
    truncation term); for the harmonics it equals (1/T) int_T |u_ss - u_ss-hat|^2 dt (eq3.26)."""

    def __init__(self, n_harmonics: int):
        super().__init__()
        self.register_buffer("P", tfs_weight(n_harmonics))

    def forward(self, C_hat: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
        d = C_hat - C  # (..., n, 2 n_u + 1)
        return (d * d * self.P).sum((-1, -2)).mean()
