"""Desired trajectories given by TFS coefficients and a frequency (eq3.13, eq_Kernel)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from metarl.fourier import from_offset_cos_sin, pad_harmonics, tfs_eval


@dataclass
class ReferenceConfig:
    """x_d,i(t) = offset_i + sum_k cos[i][k] cos((k+1) omega t) + sin[i][k] sin((k+1) omega t)."""

    offset: list[float] = field(default_factory=lambda: [math.pi / 4, 0.0])
    """constant part of each joint's reference (rad); the paper: [pi/4, 0]"""
    cos: list[Any] = field(default_factory=lambda: [[0.2], [0.0]])
    """cosine amplitudes per joint and harmonic (rad), a list of lists; the paper: [[0.2], [0]]"""
    sin: list[Any] = field(default_factory=lambda: [[0.0], [1.0]])
    """sine amplitudes per joint and harmonic (rad), a list of lists; the paper: [[0], [1]]"""
    omega: float = 2 * math.pi
    """fundamental frequency (rad/s); the paper: 2 pi"""


class TFSReference:
    """A periodic reference x_d(t) = C_xd Phi_omega(t) with analytic derivatives: one for every plant (``coeffs`` (n, 2 n_x + 1)),
    or one per plant (:meth:`per_plant`: ``coeffs`` (B, n, 2 n_x + 1)) on a shared omega."""

    def __init__(self, cfg: ReferenceConfig, n_dof: int):
        if not (math.isfinite(cfg.omega) and cfg.omega > 0):
            raise ValueError(f"reference omega must be finite and > 0, got {cfg.omega}")
        try:
            self.coeffs = from_offset_cos_sin(cfg.offset, cfg.cos, cfg.sin)
        except ValueError as err:
            raise ValueError(f"reference.offset, cos and sin: {err}") from err
        if self.coeffs.shape[0] != n_dof:
            raise ValueError(f"reference.offset, cos and sin have {self.coeffs.shape[0]} rows (joints), the plant has {n_dof}")
        if not torch.isfinite(self.coeffs).all():
            raise ValueError(f"reference coefficients must be finite, got offset {cfg.offset}, cos {cfg.cos}, sin {cfg.sin}")
        self.omega = float(cfg.omega)

    @classmethod
    def per_plant(cls, cfgs: list[ReferenceConfig], n_dof: int) -> "TFSReference":
        """One reference per plant (their harmonics padded to the most any has), all on the same omega: a latent law's
        block follows the reference's period, which the plants of one batch share."""
        refs = [cls(c, n_dof) for c in cfgs]
        omegas = sorted({r.omega for r in refs})
        if len(omegas) > 1:
            raise ValueError(f"the plants' references must share omega (a batch has one period); got {omegas[:4]}: run each omega as its own batch")
        m = max(r.n_harmonics for r in refs)
        out = cls.__new__(cls)
        out.coeffs = torch.stack([pad_harmonics(r.coeffs, m) for r in refs])
        out.omega = omegas[0]
        return out

    @property
    def shared(self) -> bool:
        """Every plant tracks the same reference."""
        return self.coeffs.dim() == 2

    @property
    def n_harmonics(self) -> int:
        return (self.coeffs.shape[-1] - 1) // 2

    def __call__(self, t: torch.Tensor, order: int = 0) -> torch.Tensor:
        """d^order x_d / dt^order at times t of shape (B,) -> (B, n)."""
        return tfs_eval(self.coeffs, t, self.omega, order)
