"""Does the paper's critic know which way to move z? Its dV-hat/dz beside a finite difference of the period cost.

The paper's adaptor (eq4.12-eq4.13) moves z along v^T Lambda_j = eta_w (dV-hat/du)(du/dz_j): the
critic's estimate of how the value changes with z. The reward is r = exp(-J) with J = Q|x-tilde|_1
+ R|u|_1 (eq3.19, eq3.192), so a useful critic points where the period cost J_period = int_T J dt
falls. The independent estimate: twin plants of the same plant, each with the CGAN policy's z held
at z(t_k) +- h e_j (generator fixed, RISE as in the run), run to a steady state; then

    dJ_period/dz_j ~ (J_period(z + h e_j) - J_period(z - h e_j)) / (2 h)

over their last period. We report the direction cosine between dV-hat/dz (averaged over the period
before t_k) and -dJ_period/dz, with and without a probing noise on u (``direct_paper.probe_std``).
"""

from __future__ import annotations

import dataclasses

import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from metarl import keys
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop, policy_chain, state_primer
from metarl.loop.rollout import LOG_KEYS, run_closed_loop
from metarl.training.cgan import load_cgan


def period_cost_gradient(
    env_cfg: TrackingEnvConfig, gains: GainsConfig, z: torch.Tensor, h: float, settle: float, progress: bool = False
) -> torch.Tensor:
    """-dJ_period/dz (N, l_z) at each latent of ``z`` (N, l_z) by central differences over twin plants
    (the env's plant, no events) with z held, measured over the last period after ``settle`` s."""
    cgan, _ = load_cgan(gains.cgan_checkpoint)
    N, lz = z.shape
    eye = torch.eye(lz, dtype=torch.float64)
    z_twins = (
        z[:, None, None, :] + torch.tensor([h, -h], dtype=torch.float64)[None, :, None, None] * eye[None, None]
    ).reshape(-1, lz)  # (N 2 l_z, l_z)
    period = 2 * torch.pi / env_cfg.reference.omega
    cfg = dataclasses.replace(
        env_cfg,
        batch_size=z_twins.shape[0],
        uncertainty_pct=0.0,
        t_final=settle + period,
        events=dataclasses.replace(env_cfg.events, load_time=None, disturbance=False),
    )
    env = TrackingEnv(cfg)
    n, B = env.plant.n_dof, env.batch_size[0]
    policy, state = policy_chain("cgan_z0", env, gains, z_init=z_twins)  # z held per twin
    loop = TransformedEnv(env, Compose(InitTracker(), state_primer(state, B)))
    log = run_closed_loop(loop, policy, progress=progress, desc="twin plants")
    t = log.get(keys.TIME)[0, :, 0]
    last = t >= settle - 1e-9
    q, r = gains.direct_paper.weights("q", n), gains.direct_paper.weights("r", n)
    J = ((log.get(keys.POS) - log.get(keys.REF_POS)).abs() * q).sum(-1) + (log.get(keys.ACTION).abs() * r).sum(
        -1
    )  # (B, T) eq3.192
    J_period = (J[:, last] * env.dt).sum(-1).view(N, 2, lz)
    return -(J_period[:, 0] - J_period[:, 1]) / (2 * h)


def critic_gradient_study(
    env_cfg: TrackingEnvConfig,
    gains: GainsConfig,
    times: list[float],
    h: float = 0.05,
    settle: float = 6.0,
    progress: bool = False,
) -> dict:
    """The paper's direct controller on ``env_cfg`` (one plant), and at each of ``times`` its
    period-averaged dV-hat/dz beside the twin plants' -dJ_period/dz: {"t", "critic" (N, l_z),
    "fd" (N, l_z), "cosine" (N,), "z" (N, l_z), "log"}."""
    if env_cfg.batch_size != 1:
        raise ValueError(f"the critic study runs one plant, got batch_size {env_cfg.batch_size}")
    period = 2 * torch.pi / env_cfg.reference.omega
    if min(times) < period or max(times) > env_cfg.t_final:
        raise ValueError(f"times must lie within [{period:.3g}, {env_cfg.t_final}] s, got {times}")
    loop, policy = make_closed_loop("direct_paper", TrackingEnv(env_cfg), gains)
    log = run_closed_loop(
        loop, policy, log_keys=(*LOG_KEYS, keys.ADAPT_GRAD), progress=progress, desc="direct_paper"
    )  # the module chain, logging dV/dz
    t = log.get(keys.TIME)[0, :, 0]
    grad = log.get(keys.ADAPT_GRAD)[0] / gains.direct_paper.eta_w  # dV-hat/du du/dz_j (eq4.13 over eta_w)
    zs, critic = [], []
    for tk in times:
        window = (t > tk - period - 1e-9) & (t <= tk + 1e-9)
        critic.append(grad[window].mean(0))
        zs.append(log.get(keys.LATENT_Z)[0, window][-1])
    z, critic = torch.stack(zs), torch.stack(critic)
    fd = period_cost_gradient(env_cfg, gains, z, h, settle, progress)
    cosine = (critic * fd).sum(-1) / (critic.norm(dim=-1) * fd.norm(dim=-1)).clamp(min=1e-300)
    return {
        "t": torch.tensor(times, dtype=torch.float64),
        "critic": critic,
        "fd": fd,
        "cosine": cosine,
        "z": z,
        "log": log,
    }
