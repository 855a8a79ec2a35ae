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

    def __post_init__(self):
        # every field, also while its event is off: a bad value fails when it is written, not when the event is turned
        # on
        if self.load_time is not None and not (math.isfinite(self.load_time) and self.load_time >= 0):
            raise ValueError(f"load_time must be None or finite and >= 0, got {self.load_time}")
        if not (math.isfinite(self.load_frac) and self.load_frac > -1):
            raise ValueError(f"load_frac must be finite and > -1, got {self.load_frac}")
        if not all(math.isfinite(a) for a in (*self.dist_sin, *self.dist_cos)):
            raise ValueError(f"dist_sin and dist_cos must be finite, got {list(self.dist_sin)}, {list(self.dist_cos)}")
        if not (math.isfinite(self.dist_omega) and self.dist_omega > 0):
            raise ValueError(f"dist_omega must be finite and > 0 (rad/s), got {self.dist_omega}")


class Events:
    """Evaluates the scheduled events of an :class:`EventsConfig` for one plant type."""

    def __init__(self, cfg: EventsConfig, param_names: tuple[str, ...], n_dof: int):
        self.cfg = cfg
        default = EventsConfig()
        # a field is checked against the plant when its event is on or when it was set (not the default, which is the
        # Table 2 arm's): a wrong value fails before the run, and another plant need not restate what it does not use
        if (cfg.load_time is not None or cfg.load_param != default.load_param) and cfg.load_param not in param_names:
            raise ValueError(
                f"events.load_param {cfg.load_param!r} is not a parameter of the plant; it has {param_names}"
            )
        if cfg.load_time is not None:
            self.load_index = param_names.index(cfg.load_param)
        self.a_sin = self.a_cos = None
        if (
            cfg.disturbance or list(cfg.dist_sin) != default.dist_sin or list(cfg.dist_cos) != default.dist_cos
        ) and not (len(cfg.dist_sin) == len(cfg.dist_cos) == n_dof):
            raise ValueError(
                f"events.dist_sin and events.dist_cos need {n_dof} entries (the plant's joints), got "
                f"{list(cfg.dist_sin)}, {list(cfg.dist_cos)}"
            )
        if cfg.disturbance:
            self.a_sin = torch.tensor(cfg.dist_sin, dtype=torch.float64)
            self.a_cos = torch.tensor(cfg.dist_cos, dtype=torch.float64)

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
