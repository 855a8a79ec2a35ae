"""The critic of the direct approach: V-hat = v^T tanh(Gamma [X; u]) with a fixed random Gamma (eq4.81).

X = [x-tilde, x-tilde_dot, x_d, x_d_dot] (eq3.9, m = 2) and u the applied control. Gamma
(l_c x (2nm + n)) is drawn once by Glorot (uniform) initialisation from a seed and kept fixed;
only the output weights v learn, and they are per-plant state (B, l_c) carried in the
TensorDict, so a batch of plants learns B critics at once. Before Gamma, every input is divided
by a fixed scale (``input_scale``, our choice: the paper leaves the critic's input scaling open,
and without it u of tens of N m saturates every tanh).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def glorot_uniform(rows: int, cols: int, seed: int) -> torch.Tensor:
    """A (rows, cols) matrix drawn from U(-b, b), b = sqrt(6 / (rows + cols)) (Glorot & Bengio 2010)."""
    g = torch.Generator().manual_seed(seed)
    bound = math.sqrt(6.0 / (rows + cols))
    return (torch.rand(rows, cols, generator=g, dtype=torch.float64) * 2 - 1) * bound


class Critic(nn.Module):
    """a = tanh(Gamma S [X; u]) and V-hat = v^T a (eq4.81), batched over plants.

    ``input_scale`` (2 n m + n,) holds the scales S^-1 of [x-tilde, x-tilde_dot, x_d, x_d_dot, u].
    """

    def __init__(self, n_dof: int, hidden: int, input_scale: torch.Tensor, seed: int):
        super().__init__()
        n_in = 4 * n_dof + n_dof
        if hidden < 1:
            raise ValueError(f"critic hidden size l_c must be >= 1, got {hidden}")
        if (
            input_scale.shape != (n_in,)
            or not bool((input_scale > 0).all())
            or not bool(torch.isfinite(input_scale).all())
        ):
            raise ValueError(f"input_scale must be {n_in} finite positive scales, got {input_scale}")
        self.n_dof, self.hidden = n_dof, hidden
        self.register_buffer("gamma_matrix", glorot_uniform(hidden, n_in, seed) / input_scale.to(torch.float64))

    @property
    def action_columns(self) -> torch.Tensor:
        """The columns of Gamma S acting on u, (l_c, n): d Upsilon / d u."""
        return self.gamma_matrix[:, -self.n_dof :]

    def features(self, x, x_dot, x_d, x_d_dot, u) -> torch.Tensor:
        X = torch.cat([x - x_d, x_dot - x_d_dot, x_d, x_d_dot, u], -1)  # [X; u] with x-tilde = x - x_d (eq3.9)
        return torch.tanh(X @ self.gamma_matrix.T)

    def forward(self, x, x_dot, x_d, x_d_dot, u, v):
        a = self.features(x, x_dot, x_d, x_d_dot, u)
        return (v * a).sum(-1, keepdim=True), a
