"""Scheduled events acting on the plant: a parameter (payload) step and a bounded disturbance."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch


@dataclass
class EventsConfig:
    """What happens to the plant during a run."""

    load_time: float | None = None
    """time (s) of the parameter step; None = no step (the paper's sim 1: 22)"""
    load_param: str = "m2"
    """parameter multiplied by (1 + load_frac) at load_time (the payload sits on link 2)"""
    load_frac: float = 0.25
    """relative size of the step (the paper's sim 1: +25 % of m2)"""
    disturbance: bool = False
    """apply d(t) = dist_sin sin(dist_omega t) + dist_cos cos(dist_omega t) (eq5.2 in sim 2)"""
    dist_sin: list[float] = field(default_factory=lambda: [-80.0, 0.0])
    """sine amplitudes of d per joint (N m); eq5.2: [-80, 0]"""
    dist_cos: list[float] = field(default_factory=lambda: [0.0, 30.0])
    """cosine amplitudes of d per joint (N m); eq5.2: [0, 30]"""
    dist_omega: float = 10.0
    """disturbance frequency (rad/s); eq5.2: 10"""


class Events:
    """Evaluates the scheduled events of an :class:`EventsConfig` for one plant type."""

    def __init__(self, cfg: EventsConfig, param_names: tuple[str, ...], n_dof: int):
        self.cfg = cfg
        if cfg.load_time is not None:
            if cfg.load_param not in param_names:
                raise ValueError(f"unknown load_param {cfg.load_param!r}; the plant has {param_names}")
            if not (math.isfinite(cfg.load_time) and cfg.load_time >= 0 and math.isfinite(cfg.load_frac) and cfg.load_frac > -1):
                raise ValueError(f"load_time must be >= 0 and load_frac > -1, got {cfg.load_time}, {cfg.load_frac}")
            self.load_index = param_names.index(cfg.load_param)
        self.a_sin = self.a_cos = None
        if cfg.disturbance:
            if len(cfg.dist_sin) != n_dof or len(cfg.dist_cos) != n_dof:
                raise ValueError(f"disturbance amplitudes need {n_dof} entries, got {cfg.dist_sin}, {cfg.dist_cos}")
            self.a_sin = torch.tensor(cfg.dist_sin, dtype=torch.float64)
            self.a_cos = torch.tensor(cfg.dist_cos, dtype=torch.float64)
            if not (torch.isfinite(self.a_sin).all() and torch.isfinite(self.a_cos).all() and math.isfinite(cfg.dist_omega)):
                raise ValueError("disturbance amplitudes and frequency must be finite")

    def disturbance(self, t: torch.Tensor, n_dof: int) -> torch.Tensor:
        """d(t) for times t (B, 1) -> (B, n) (zeros when off)."""
        if self.a_sin is None:
            return torch.zeros(t.shape[0], n_dof, dtype=torch.float64)
        w = self.cfg.dist_omega * t
        return self.a_sin * torch.sin(w) + self.a_cos * torch.cos(w)

    def loaded(self, params: torch.Tensor) -> torch.Tensor:
        """Parameters after the step."""
        out = params.clone()
        out[:, self.load_index] *= 1.0 + self.cfg.load_frac
        return out
