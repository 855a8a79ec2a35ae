"""D1 source (b): steady-state policy distillation.

Every controller that drives the tracking error to zero applies u_ss in steady state (eq3.10,
eq3.11), so running one on a plant and recording u over the last period gives u_ss without a
model. The base controller here is RISE with high gains at a fast control rate (defaults:
k = 1000, alpha = 20, beta = 0 at 10 kHz: on the manipulator within +-50 % its error is below
0.01 rad after five periods and C_uss agrees with the inverse dynamics to ~2 %). Plants whose
error over the recorded period exceeds ``settle_tol`` are dropped, and counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs import FrictionConfig, ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.fourier import tfs_eval, tfs_fit_period
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.rise import RISEConfig


@dataclass
class DistillationConfig:
    """The base controller and how long it runs before u is recorded."""

    k: float = 1000.0
    """RISE gain k of the base controller"""
    alpha: float = 20.0
    """RISE gain alpha of the base controller"""
    beta: float = 0.0
    """RISE gain beta of the base controller"""
    control_dt: float = 1e-4
    """control period of the distillation runs (s); the period of x_d must be a whole number of them"""
    settle_periods: int = 5
    """periods run before the recorded one"""
    settle_tol: float = 0.02
    """largest |x_tilde| (rad) over the recorded period for a plant to count as settled"""
    plants: int = 256
    """plants of the data's family distilled (recipes/train_cgan.py data_source=distillation)"""


def distill_steady_state(
    plant: str,
    params: torch.Tensor,
    reference: ReferenceConfig,
    n_u: int,
    samples_per_period: int,
    cfg: DistillationConfig = DistillationConfig(),
    friction: FrictionConfig | None = None,
    progress: bool = False,
) -> tuple[TensorDict, int]:
    """Run the base controller on each plant (rows of ``params``) along ``reference``.

    Returns ``(data, n_dropped)``: the settled plants in the layout of
    :func:`make_steady_state_data` (``u_coeffs`` from the recorded period at the control rate;
    ``u`` = that TFS at ``samples_per_period`` points) plus ``settle_error`` (N,), and the
    number of plants dropped as unsettled.
    """
    period = 2 * math.pi / reference.omega
    steps = period / cfg.control_dt
    if abs(steps - round(steps)) > 1e-6 * steps:
        raise ValueError(f"the period {period} s is not a whole number of control periods of {cfg.control_dt} s")
    steps = int(round(steps))
    env_cfg = TrackingEnvConfig(
        plant=plant,
        backend="torch",
        batch_size=params.shape[0],
        uncertainty_pct=0.0,
        reference=reference,
        control_dt=cfg.control_dt,
        t_final=(cfg.settle_periods + 1) * period,
        friction=friction or FrictionConfig(),
    )
    env = TrackingEnv(env_cfg)
    env.set_params(params)
    n_dof = env.plant.n_dof
    gains = GainsConfig(
        rise=RISEConfig(
            k=cfg.k,
            alpha=cfg.alpha,
            beta=cfg.beta,
            lambda0=[4.0] * n_dof,
            lambda1=[1.0] * n_dof,
            zero_initial_control=False,
        )
    )
    closed_loop, policy = make_closed_loop("rise", env, gains)
    log = run_closed_loop(
        closed_loop,
        policy,
        log_keys=(keys.TIME, keys.POS, keys.REF_POS, keys.ACTION),
        progress=progress,
        desc="distillation",
    )
    last = log[:, -steps:]
    error = (last.get(keys.POS) - last.get(keys.REF_POS)).abs().amax((-1, -2))
    t0 = float(last.get(keys.TIME)[0, 0, 0])
    u_coeffs = tfs_fit_period(last.get(keys.ACTION), n_u, t0=t0, omega=reference.omega)
    keep = error <= cfg.settle_tol
    n = int(keep.sum())
    S = samples_per_period
    t = torch.arange(S, dtype=torch.float64) / S * period
    u = tfs_eval(u_coeffs[keep][:, None].expand(n, S, -1, -1), t, reference.omega)
    return TensorDict(
        {
            "params": params[keep],
            "omega": torch.full((n,), float(reference.omega), dtype=torch.float64),
            "x_coeffs": env.reference.coeffs.expand(n, -1, -1).clone(),
            "u": u,
            "u_coeffs": u_coeffs[keep],
            "settle_error": error[keep],
        },
        batch_size=[n],
    ), int((~keep).sum())
