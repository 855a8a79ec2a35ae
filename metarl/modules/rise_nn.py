"""The baseline: RISE-NN with adaptive beta (the paper's "baseline controller", Yang et al. 2015).

The seed describes this controller (a neural network feedforward on the desired trajectory
with online-adapted weights, plus RISE whose beta is adapted by the tracking error; 31 tunable
parameters, Table 3) but does not write its laws out. We implement:

feedforward (one hidden layer, fixed input weights V drawn once by Glorot initialisation,
after the RISE-NN structure of Patre et al. 2008 and Yang et al. 2015):

    s   = [1, x_d, x_d_dot / omega, x_d_ddot / omega^2]            (scaled desired state)
    phi = [1, tanh(V^T s)]                                         (n_hidden = 15 features)
    u_nn = W_hat^T phi

output-weight law (gradient law on the filtered error e of eq18 with e-modification, Lewis,
Jagannathan & Yesildirek 1999, ch. 4; with x_tilde = x - x_d a lagging e < 0 must raise u):

    W_hat_dot = -Gamma_w (phi e^T + kappa |e| W_hat),   then |W_hat_j| <= W_max (projection)

adaptive beta (in :class:`metarl.modules.rise.RISE` with ``beta_rate`` > 0):

    beta_hat_dot = gamma_beta |e|_1,   beta_hat(0) = beta

With n = 2 joints and 15 features W_hat holds 30 weights; with beta_hat, 31 tunable parameters
as in Table 3. All are per-plant state carried in the TensorDict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.modules.tensor_module import TensorModule


@dataclass
class RISENNConfig:
    """The baseline's network and adaptation gains."""

    n_features: int = 15
    """features of the hidden layer incl. the constant one (15 x 2 joints = 30 weights)"""
    weight_rate: float = 40.0
    """Gamma_w of the output-weight law"""
    leakage: float = 0.001
    """kappa of the e-modification (keeps W_hat bounded)"""
    weight_bound: float = 0.0
    """W_max: each joint's output-weight vector is projected onto |W_hat_j| <= W_max; 0 = no bound"""
    beta0: float = 0.5
    """beta_hat(0) of the adaptive beta"""
    beta_rate: float = 0.05
    """gamma_beta of beta_hat_dot = gamma_beta |e|_1"""
    seed: int = 0
    """seed of the fixed input weights V"""

    def __post_init__(self):
        if self.n_features < 2:
            raise ValueError(f"n_features must be >= 2, got {self.n_features}")
        for name in ("weight_rate", "leakage", "weight_bound", "beta0", "beta_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.beta_rate == 0:
            raise ValueError("the baseline adapts beta: beta_rate must be > 0")


class NNFeedforwardOutput(NamedTuple):
    """What :class:`NNFeedforward` returns each step."""

    u_ff: torch.Tensor
    """(B, n) u_nn = W_hat^T phi(x_d)"""
    next_weights: torch.Tensor
    """(B, H, n) W_hat after its step"""


class NNFeedforward(nn.Module):
    """u_nn = W_hat^T phi(x_d) with the output-weight law above (one Euler step per call)."""

    def __init__(self, cfg: RISENNConfig, n_dof: int, omega: float, dt: float):
        super().__init__()
        self.cfg = cfg
        self.dt = dt
        g = torch.Generator().manual_seed(cfg.seed)
        fan_in, fan_out = 3 * n_dof + 1, cfg.n_features - 1
        bound = math.sqrt(6.0 / (fan_in + fan_out))  # Glorot uniform
        self.register_buffer("V", (torch.rand(fan_in, fan_out, generator=g, dtype=torch.float64) * 2 - 1) * bound)
        self.register_buffer(
            "scale", torch.tensor([1.0] * n_dof + [1 / omega] * n_dof + [1 / omega**2] * n_dof, dtype=torch.float64)
        )

    def features(self, x_d, x_d_dot, x_d_ddot):
        s = torch.cat([x_d, x_d_dot, x_d_ddot], -1) * self.scale
        s = torch.cat([torch.ones_like(s[..., :1]), s], -1)
        h = torch.tanh(s @ self.V)
        return torch.cat([torch.ones_like(h[..., :1]), h], -1)

    def forward(self, x_d, x_d_dot, x_d_ddot, e, weights) -> NNFeedforwardOutput:
        phi = self.features(x_d, x_d_dot, x_d_ddot)  # (B, H)
        u = (phi.unsqueeze(-1) * weights).sum(-2)  # W^T phi, (B, n)
        grad = (
            phi.unsqueeze(-1) * e.unsqueeze(-2)
            + self.cfg.leakage * e.norm(dim=-1, keepdim=True).unsqueeze(-1) * weights
        )
        weights = weights - self.dt * self.cfg.weight_rate * grad
        if self.cfg.weight_bound > 0:  # projection onto the ball |W_hat_j| <= W_max
            norm = weights.norm(dim=-2, keepdim=True)
            weights = weights * (self.cfg.weight_bound / norm.clamp(min=self.cfg.weight_bound))
        return NNFeedforwardOutput(u, weights)


def make_nn_feedforward(cfg: RISENNConfig, n_dof: int, omega: float, dt: float) -> TensorModule:
    return TensorModule(
        NNFeedforward(cfg, n_dof, omega, dt),
        in_keys={
            "x_d": keys.REF_POS,
            "x_d_dot": keys.REF_VEL,
            "x_d_ddot": keys.REF_ACC,
            "e": keys.REG_E,
            "weights": keys.NN_WEIGHTS,
        },
        out_keys={"u_ff": keys.FF_U, "next_weights": ("next", *keys.NN_WEIGHTS)},
    )


def nn_state(cfg: RISENNConfig, n_dof: int, batch: int) -> dict:
    """Carried state of the NN feedforward, key -> (spec, initial value): W_hat starts at 0."""
    return {keys.NN_WEIGHTS: (Unbounded((batch, cfg.n_features, n_dof), dtype=torch.float64), 0.0)}
