"""What lies between the controller and the plant: the sensor (encoder noise, quantisation, a velocity estimate)
and the actuator (torque saturation, input delay). Both are off by default (the paper's ideal loop: the controller
sees the true state and its torque acts at once, unbounded).

Sensor, per control period k, for the true positions q_k (Franklin, Powell & Workman, *Digital Control of Dynamic
Systems*, 3rd ed., ch. 6 on quantisation; the dirty-derivative velocity estimate of ch. 5):

    q_m,k = Delta round((q_k + n_k) / Delta),   n_k ~ N(0, sigma^2 I)  (Delta = 0: no quantisation)
    v_k   = a v_{k-1} + (1 - a) (q_m,k - q_m,k-1) / dt,   a = exp(-omega_c dt)   (velocity = filtered_difference)

with q_m,-1 = q_m,0 and v_0 = 0 at a reset (the plants start at rest). ``velocity = true`` passes the true velocity.
The controller sees (q_m, v); the privileged ``("plant", "x")`` and the reward keep the true q.

Actuator, for the commanded u_k:

    u_applied,k = clip(u_{k-d}, -u_max, u_max)   (u_{k-d} = 0 for k < d: nothing was commanded before the start)

with d = ``delay_steps`` control periods and u_max per joint (None: no limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

VELOCITY_SOURCES = ("true", "filtered_difference")


@dataclass
class SensorConfig:
    """The measurement the controllers see (off by default: the true state)."""

    noise_std: float = 0.0
    """std sigma (rad) of the white Gaussian noise on each measured position (0: none)"""
    quantum: float = 0.0
    """encoder resolution Delta (rad): the measured position is rounded to a multiple of it (0: none)"""
    velocity: str = "true"
    """the velocity the controllers see: true, or filtered_difference (a first-order low-pass of the measured
    positions' difference)"""
    cutoff: float = 100.0
    """filtered_difference: the filter's corner frequency omega_c (rad/s)"""
    seed: int = 0
    """seed of the noise"""

    def __post_init__(self):
        if not (math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"noise_std must be finite and >= 0 (rad), got {self.noise_std}")
        if not (math.isfinite(self.quantum) and self.quantum >= 0):
            raise ValueError(f"quantum must be finite and >= 0 (rad), got {self.quantum}")
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {VELOCITY_SOURCES}, got {self.velocity!r}")
        if not (math.isfinite(self.cutoff) and self.cutoff > 0):
            raise ValueError(f"cutoff must be finite and > 0 (rad/s), got {self.cutoff}")

    @property
    def active(self) -> bool:
        return self.noise_std > 0 or self.quantum > 0 or self.velocity != "true"


@dataclass
class ActuatorConfig:
    """What the plant receives for the commanded torque (off by default: all of it, at once)."""

    torque_limit: list[float] | None = None
    """saturation |u_i| <= torque_limit_i (N m) per joint (None: no limit)"""
    delay_steps: int = 0
    """input delay in control periods: the plant receives the command of delay_steps periods before"""

    def __post_init__(self):
        if self.torque_limit is not None and not all(math.isfinite(v) and v > 0 for v in self.torque_limit):
            raise ValueError(f"torque_limit must be None or finite values > 0 (N m), got {self.torque_limit}")
        if not (isinstance(self.delay_steps, int) and self.delay_steps >= 0):
            raise ValueError(f"delay_steps must be an integer >= 0, got {self.delay_steps!r}")

    @property
    def active(self) -> bool:
        return self.torque_limit is not None or self.delay_steps > 0


class Sensor:
    """The measurement of a batch of B plants: call :meth:`reset` with the true state, then :meth:`measure` once a
    period."""

    def __init__(self, cfg: SensorConfig, n_dof: int, batch: int, dt: float):
        self.cfg, self.dt = cfg, dt
        self.a = math.exp(-cfg.cutoff * dt)
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.q_prev = torch.zeros(batch, n_dof, dtype=torch.float64)
        self.v = torch.zeros(batch, n_dof, dtype=torch.float64)

    def positions(self, q: torch.Tensor) -> torch.Tensor:
        """q_m for the true q (B, n): noise, then the encoder's rounding."""
        cfg = self.cfg
        if cfg.noise_std > 0:
            q = q + cfg.noise_std * torch.randn(q.shape, generator=self.rng, dtype=torch.float64)
        if cfg.quantum > 0:
            q = cfg.quantum * torch.round(q / cfg.quantum)
        return q

    def reset(
        self, q: torch.Tensor, qd: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The measurement at a reset of the plants in ``mask`` (all: None); they start at rest (v = 0)."""
        q_m = self.positions(q)
        v = qd.clone() if self.cfg.velocity == "true" else torch.zeros_like(q)
        if mask is None:
            self.q_prev, self.v = q_m.clone(), v.clone()
        else:
            m = mask[:, None]
            self.q_prev, self.v = torch.where(m, q_m, self.q_prev), torch.where(m, v, self.v)
        return q_m, v

    def measure(self, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(q_m, v) after a control period, for the true (q, q_dot)."""
        q_m = self.positions(q)
        if self.cfg.velocity == "true":
            self.v = qd.clone()
        else:
            self.v = self.a * self.v + (1 - self.a) * (q_m - self.q_prev) / self.dt
        self.q_prev = q_m
        return q_m, self.v.clone()


class Actuator:
    """The torque the plants receive: the command delayed by ``delay_steps`` periods, then saturated."""

    def __init__(self, cfg: ActuatorConfig, n_dof: int, batch: int):
        self.cfg = cfg
        if cfg.torque_limit is not None and len(cfg.torque_limit) != n_dof:
            raise ValueError(f"actuator.torque_limit needs {n_dof} values (one per joint), got {cfg.torque_limit}")
        self.limit = None if cfg.torque_limit is None else torch.tensor(cfg.torque_limit, dtype=torch.float64)
        self.queue = torch.zeros(
            cfg.delay_steps, batch, n_dof, dtype=torch.float64
        )  # the commands in flight, oldest first

    def reset(self, mask: torch.Tensor | None = None) -> None:
        if mask is None:
            self.queue.zero_()
        else:
            self.queue[:, mask] = 0.0

    def applied(self, u: torch.Tensor) -> torch.Tensor:
        """What the plants receive this period for the command u (B, n)."""
        if self.cfg.delay_steps:
            out = self.queue[0].clone()
            self.queue = torch.cat([self.queue[1:], u.unsqueeze(0)])
            u = out
        if self.limit is not None:
            u = torch.maximum(torch.minimum(u, self.limit), -self.limit)
        return u
