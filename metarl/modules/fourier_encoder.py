"""FourierEncoder: x_d samples -> (C_xd, omega) online, in the loop (eq3.13, Gams et al. 2009).

An adaptive-frequency oscillator (:class:`metarl.fourier.AdaptiveFrequencyOscillator`) with one
phase shared by all joints (x_d has one fundamental frequency) and a Fourier series per joint
learns the TFS of the measured reference while the loop runs; its state is per-plant carried
state. It writes ("ref", "coeffs") and ("ref", "omega") — the keys the CGAN policy reads —
replacing the designed TFS description the env publishes, for references known only as
samples. ``coupling = 0`` keeps omega at ``omega0`` (a known frequency).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.fourier import afo_coefficients, afo_step
from metarl.modules.tensor_module import TensorModule

ENC_PHI = ("encoder", "phi")
ENC_OMEGA = ("encoder", "omega")
ENC_ALPHA = ("encoder", "alpha")
ENC_BETA = ("encoder", "beta")


@dataclass
class FourierEncoderConfig:
    """The online encoder of the reference."""

    n_harmonics: int = 1
    """harmonics n_x learned"""
    omega0: float = 6.283185307179586
    """initial (or, with coupling = 0, the known) frequency (rad/s)"""
    coupling: float = 2.0
    """K of the frequency adaptation (0 = fixed frequency)"""
    learning_rate: float = 2.0
    """eta of the Fourier coefficients"""

    def __post_init__(self):
        if self.n_harmonics < 0 or not self.omega0 > 0 or self.coupling < 0 or not self.learning_rate > 0:
            raise ValueError(f"need n_harmonics >= 0, omega0 > 0, coupling >= 0, learning_rate > 0; got {self}")


class EncoderOutput(NamedTuple):
    """What :class:`FourierEncoder` returns each step."""

    coeffs: torch.Tensor
    """(B, n, 2 n_x + 1) C_xd, the reference's estimated TFS coefficients"""
    omega: torch.Tensor
    """(B, 1) the estimated frequency"""
    next_phi: torch.Tensor
    """(B, 1) the oscillator's phase, carried"""
    next_omega: torch.Tensor
    """(B, 1) its frequency, carried"""
    next_alpha: torch.Tensor
    """(B, n, n_x + 1) its cosine coefficients, carried"""
    next_beta: torch.Tensor
    """(B, n, n_x) its sine coefficients, carried"""


class FourierEncoder(nn.Module):
    """One oscillator step per control period on x_d; outputs C_xd (B, n, 2 n_x + 1) and omega (B, 1)."""

    def __init__(self, cfg: FourierEncoderConfig, dt: float):
        super().__init__()
        self.cfg, self.dt = cfg, dt

    def forward(self, t, x_d, phi, omega, alpha, beta) -> EncoderOutput:
        _, phi, omega, alpha, beta = afo_step(phi, omega, alpha, beta, x_d, self.dt, self.cfg.coupling, self.cfg.learning_rate)
        coeffs = afo_coefficients(phi, omega, alpha, beta, t + self.dt)
        return EncoderOutput(coeffs, omega, phi, omega, alpha, beta)


def make_fourier_encoder(cfg: FourierEncoderConfig, dt: float) -> TensorModule:
    return TensorModule(
        FourierEncoder(cfg, dt),
        in_keys={"t": keys.TIME, "x_d": keys.REF_POS, "phi": ENC_PHI, "omega": ENC_OMEGA, "alpha": ENC_ALPHA,
                 "beta": ENC_BETA},
        out_keys={"coeffs": keys.REF_COEFFS, "omega": keys.REF_OMEGA, "next_phi": ("next", *ENC_PHI),
                  "next_omega": ("next", *ENC_OMEGA), "next_alpha": ("next", *ENC_ALPHA),
                  "next_beta": ("next", *ENC_BETA)},
    )


def encoder_state(cfg: FourierEncoderConfig, n_dof: int, batch: int) -> dict:
    """Carried state, key -> (spec, initial value): phase 0, omega0, coefficients 0."""
    f64 = torch.float64
    return {
        ENC_PHI: (Unbounded((batch, 1), dtype=f64), 0.0),
        ENC_OMEGA: (Unbounded((batch, 1), dtype=f64), float(cfg.omega0)),
        ENC_ALPHA: (Unbounded((batch, n_dof, cfg.n_harmonics + 1), dtype=f64), 0.0),
        ENC_BETA: (Unbounded((batch, n_dof, cfg.n_harmonics), dtype=f64), 0.0),
    }
