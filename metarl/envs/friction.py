"""Joint friction laws tau_f(x_dot) shared by both physics backends.

The paper's law (eq5.1111): tau_f_i = Fs_i sgn(x_dot_i) + Fv_i x_dot_i ("coulomb_viscous").
"tanh" replaces sgn(v) by tanh(v / eps) (a smooth Coulomb term, a common non-parametric
uncertainty in data generation); "stribeck" adds a Stribeck bump
(Fst - Fs) exp(-(v / v_s)^2) sgn(v) with Fst = stribeck_ratio * Fs.
The viscous term is always Fv x_dot.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

FRICTION_LAWS = ("coulomb_viscous", "tanh", "stribeck")


@dataclass
class FrictionConfig:
    """Friction law applied at every joint."""

    law: str = "coulomb_viscous"
    """one of coulomb_viscous (the paper), tanh, stribeck"""
    eps: float = 0.01
    """velocity scale (rad/s) of the tanh law"""
    stribeck_ratio: float = 1.5
    """static-to-Coulomb friction ratio Fst / Fs of the stribeck law"""
    stribeck_velocity: float = 0.1
    """Stribeck velocity v_s (rad/s)"""

    def __post_init__(self):
        if self.law not in FRICTION_LAWS:
            raise ValueError(f"unknown friction law {self.law!r}; choose one of {FRICTION_LAWS}")
        if not self.eps > 0 or not self.stribeck_velocity > 0 or not self.stribeck_ratio >= 1:
            raise ValueError("friction eps and stribeck_velocity must be > 0 and stribeck_ratio >= 1")


def coulomb_term(qd: torch.Tensor, fs: torch.Tensor, cfg: FrictionConfig) -> torch.Tensor:
    """The velocity-sign (dry) part of the friction torque, Fs * s(qd)."""
    if cfg.law == "coulomb_viscous":
        return fs * torch.sign(qd)
    if cfg.law == "tanh":
        return fs * torch.tanh(qd / cfg.eps)
    bump = 1.0 + (cfg.stribeck_ratio - 1.0) * torch.exp(-((qd / cfg.stribeck_velocity) ** 2))
    return fs * bump * torch.sign(qd)
