"""Faults injected into the plant at a given time: the cases the fault detector is measured on.

A fault is one of

- ``payload``: the second link's mass m2 multiplied by (1 + payload_frac) (the paper's
  F_Fault_Curve: +60 % at 18 s);
- ``friction``: every friction coefficient (fs_i, fv_i) multiplied by friction_factor;
- ``actuator``: a loss of actuator effectiveness, the plant receives (1 - actuator_loss) u;
- ``sensor_bias``: sensor_bias (rad) added to the measured joint positions the controller sees
  (the privileged ``("plant", ...)`` entries and the reward keep the true state).

Faults are the same for every plant of a batch and act from the first control step with
t >= time on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

FAULT_KINDS = ("none", "payload", "friction", "actuator", "sensor_bias")


@dataclass
class FaultConfig:
    """The fault injected during a run."""

    kind: str = "none"
    """none, payload, friction, actuator or sensor_bias"""
    time: float = 18.0
    """time (s) the fault appears (the paper's F_Fault_Curve: 18)"""
    payload_frac: float = 0.6
    """payload: relative increase of m2 (the paper: +60 %)"""
    friction_factor: float = 3.0
    """friction: factor on every friction coefficient"""
    actuator_loss: float = 0.3
    """actuator: lost fraction of the commanded torque (0.3 = 70 % effectiveness)"""
    sensor_bias: list[float] = field(default_factory=lambda: [0.05, 0.05])
    """sensor_bias: offset (rad) of each measured joint position"""

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; choose one of {FAULT_KINDS}")
        if not (math.isfinite(self.time) and self.time >= 0):
            raise ValueError(f"time must be finite and >= 0, got {self.time}")
        if not (math.isfinite(self.payload_frac) and self.payload_frac > -1):
            raise ValueError(f"payload_frac must be > -1, got {self.payload_frac}")
        if not (math.isfinite(self.friction_factor) and self.friction_factor >= 0):
            raise ValueError(f"friction_factor must be finite and >= 0, got {self.friction_factor}")
        if not (math.isfinite(self.actuator_loss) and 0 <= self.actuator_loss < 1):
            raise ValueError(f"actuator_loss must be in [0, 1), got {self.actuator_loss}")
        if not all(math.isfinite(b) for b in self.sensor_bias):
            raise ValueError(f"sensor_bias must be finite, got {self.sensor_bias}")


class Fault:
    """What a :class:`FaultConfig` does to the parameters, the applied torque and the measurement."""

    def __init__(self, cfg: FaultConfig, param_names: tuple[str, ...], n_dof: int):
        self.cfg = cfg
        self.active_kind = cfg.kind != "none"
        self.param_scale = None
        if cfg.kind in ("payload", "friction"):
            names = ["m2"] if cfg.kind == "payload" else [p for p in param_names if p[:2] in ("fs", "fv")]
            missing = [p for p in names if p not in param_names]
            if missing or not names:
                raise ValueError(
                    f"a {cfg.kind} fault needs the parameters {names or 'fs*/fv*'}; the plant has {param_names}"
                )
            factor = 1.0 + cfg.payload_frac if cfg.kind == "payload" else cfg.friction_factor
            self.param_scale = torch.ones(len(param_names), dtype=torch.float64)
            self.param_scale[[param_names.index(p) for p in names]] = factor
        self.bias = None
        if (cfg.kind == "sensor_bias" or list(cfg.sensor_bias) != FaultConfig().sensor_bias) and len(
            cfg.sensor_bias
        ) != n_dof:  # on, or set
            raise ValueError(
                f"fault.sensor_bias needs {n_dof} values (the plant's joints), got {list(cfg.sensor_bias)}"
            )
        if cfg.kind == "sensor_bias":
            self.bias = torch.tensor(cfg.sensor_bias, dtype=torch.float64)
        self.effectiveness = 1.0 - cfg.actuator_loss if cfg.kind == "actuator" else 1.0

    def params(self, params: torch.Tensor) -> torch.Tensor:
        """Parameters once the fault is present (a new tensor)."""
        return params * self.param_scale if self.param_scale is not None else params.clone()

    def applied(self, u: torch.Tensor) -> torch.Tensor:
        """The torque the plant receives for the commanded u."""
        return u * self.effectiveness if self.effectiveness != 1.0 else u

    def measured(self, q: torch.Tensor) -> torch.Tensor:
        """The measured positions for the true q."""
        return q + self.bias if self.bias is not None else q
