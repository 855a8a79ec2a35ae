"""What an agent observes of the closed loop (the training env and the controller share it)."""

from __future__ import annotations

import math

import torch

OBS_KEY = "observation"
N_PHASE = 2  # harmonics of the phase features sin(k omega t), cos(k omega t)


def observation_dim(n_dof: int) -> int:
    return 7 * n_dof + 2 * N_PHASE + 1


def agent_observation(x, x_dot, x_d, xd_dot, xd_ddot, t, omega) -> torch.Tensor:
    """(B, 7 n + 2 N_PHASE + 1) float32: the tracking error x_d - x and its rate, the joint positions q = x and
    velocities (scaled by omega), the reference and its two derivatives, sin / cos(k omega t) for k = 1..N_PHASE, and
    omega / 2 pi (each scaled to about unit size)."""
    w = omega.reshape(-1, 1).to(torch.float64)
    phase = w * t.reshape(-1, 1).to(torch.float64) * torch.arange(1, N_PHASE + 1, dtype=torch.float64)
    w_s = w.clamp(min=1e-6)
    return torch.cat(
        [
            (x_d - x) * 10.0,
            (xd_dot - x_dot),
            x,
            x_dot / w_s,
            x_d,
            xd_dot / w_s,
            xd_ddot / w_s**2,
            torch.sin(phase),
            torch.cos(phase),
            w / (2 * math.pi),
        ],
        -1,
    ).to(torch.float32)
