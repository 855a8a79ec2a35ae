"""The filtered tracking error of eq18."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from metarl import keys
from metarl.modules.tensor_module import TensorModule


class ErrorConstants(NamedTuple):
    """What a compiled step takes from :class:`FilteredError`."""

    lambda0: np.ndarray
    lambda1: np.ndarray


class FilteredError(nn.Module):
    """e = lambda1 x_tilde_dot + lambda0 x_tilde with x_tilde = x - x_d (eq18, m = 2).

    ``lambda0`` and ``lambda1`` are the diagonals of the (Hurwitz) gain matrices.
    """

    def __init__(self, lambda0: list[float], lambda1: list[float]):
        super().__init__()
        l0 = torch.tensor(lambda0, dtype=torch.float64)
        l1 = torch.tensor(lambda1, dtype=torch.float64)
        if l0.shape != l1.shape or l0.ndim != 1:
            raise ValueError(f"lambda0 and lambda1 must be vectors of one length, got {lambda0}, {lambda1}")
        if not (torch.isfinite(l0).all() and torch.isfinite(l1).all() and (l0 > 0).all() and (l1 > 0).all()):
            raise ValueError(f"lambda0 and lambda1 must be finite and > 0 (Hurwitz), got {lambda0}, {lambda1}")
        # plain attributes, not buffers: fixed gains, read every step (buffer lookup costs ~1 us)
        self.lambda0 = l0
        self.lambda1 = l1

    def kernel_constants(self) -> ErrorConstants:
        return ErrorConstants(self.lambda0.numpy(), self.lambda1.numpy())

    def forward(self, x, x_dot, x_d, x_d_dot):
        # the number of joints is checked against the plant when the chain is built (make_policy)
        return self.lambda1 * (x_dot - x_d_dot) + self.lambda0 * (x - x_d)  # eq18


def make_error_module(lambda0: list[float], lambda1: list[float]) -> TensorModule:
    return TensorModule(
        FilteredError(lambda0, lambda1),
        in_keys={"x": keys.POS, "x_dot": keys.VEL, "x_d": keys.REF_POS, "x_d_dot": keys.REF_VEL},
        out_keys={"e": keys.REG_E},
    )
