"""The indirect approach's adaptor: psi_w(theta-hat, C_xd, omega) -> z (eq3.244), an MLP on the
standardised theta / theta_nominal and the CGAN's standardised label (trained on D3 by
:mod:`metarl.training.indirect`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from metarl import keys
from metarl.data.steady_state import pad_harmonics
from metarl.modules.cgan import CGAN, mlp
from metarl.modules.tensor_module import TensorModule


@dataclass
class IndirectAdaptorConfig:
    """The indirect adaptor network and its training on D3."""

    hidden: int = 128
    """width of the hidden layers"""
    layers: int = 2
    """hidden layers"""
    steps: int = 3000
    """Adam steps"""
    batch_size: int = 512
    """samples per step"""
    lr: float = 1e-3
    """Adam learning rate"""
    theta_noise: float = 0.0
    """relative std of the noise added to theta in D3 (0 = the true parameters)"""
    seed: int = 0
    """seed of the initialisation and the batches"""

    def __post_init__(self):
        for name in ("hidden", "layers", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 (a size of the indirect adaptor), got {getattr(self, name)}")
        if not (math.isfinite(self.lr) and self.lr > 0) or not self.theta_noise >= 0:
            raise ValueError(f"indirect adaptor needs lr > 0 and theta_noise >= 0, got {self}")


class LatentAdaptor(nn.Module):
    """z = psi_w(theta / theta_nominal, label) (eq3.244)."""

    def __init__(self, cgan: CGAN, nominal: torch.Tensor, uncertain_idx: list[int], cfg: IndirectAdaptorConfig):
        super().__init__()
        self.cgan = cgan
        for p in self.cgan.parameters():
            p.requires_grad_(False)
        self.cfg = cfg
        self.register_buffer("nominal", nominal.to(torch.float64).reshape(-1))
        self.register_buffer("idx", torch.tensor(uncertain_idx))
        nominal_u = self.nominal[self.idx]
        # a parameter with nominal 0 (e.g. a frictionless arm's Fs) is 0 in the whole family: known, its input 0
        self.register_buffer("known", nominal_u == 0)
        self.register_buffer("denominator", torch.where(self.known, 1.0, nominal_u))
        self.net = mlp(len(uncertain_idx) + cgan.label_dim, cgan.cfg.latent_dim, cfg.hidden, cfg.layers)

    def forward_latent(self, theta: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        ratio = ((theta[..., self.idx] / self.denominator - 1.0) / 0.3).masked_fill(
            self.known, 0.0
        )  # about unit scale for +-50 %
        return self.net(torch.cat([ratio.float(), self.cgan.normalized_label(x_coeffs, omega)], -1)).double()

    def forward(self, theta, x_coeffs, omega):
        if x_coeffs.shape[-1] != 2 * self.cgan.n_x + 1:
            x_coeffs = pad_harmonics(x_coeffs, self.cgan.n_x)
        with torch.no_grad():
            return self.forward_latent(theta, x_coeffs, omega.squeeze(-1))


def make_indirect_latent(adaptor: LatentAdaptor) -> TensorModule:
    """z = psi_w(theta-hat, C_xd, omega) each step, from the EKF's estimate."""
    return TensorModule(
        adaptor,
        in_keys={"theta": keys.EKF_THETA, "x_coeffs": keys.REF_COEFFS, "omega": keys.REF_OMEGA},
        out_keys={"z": keys.LATENT_Z},
    )
