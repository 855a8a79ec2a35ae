"""Training a residual agent with TorchRL's parts, after TorchRL's sota-implementations/sac: a
Collector over the batched env, a replay buffer, SACLoss with twin Q-networks, soft target updates,
one optimiser per loss term, and a TorchRL logger."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import SACLoss, SoftUpdate
from tqdm import tqdm

from metarl.agents.networks import (
    NetworkConfig,
    RecurrentConfig,
    init_lazy,
    make_actor,
    make_qvalue,
    make_recurrent_actor,
    make_recurrent_qvalue,
)
from metarl.agents.observation import observation_dim
from metarl.agents.residual_env import ResidualEnvConfig, ResidualRISEEnv, steps_per_episode
from metarl.agents.training import LearningCurve, TrainedAgent, with_recurrent_state


@dataclass
class SACConfig:
    """SAC's settings (TorchRL's sota SAC defaults where they fit)."""

    total_frames: int = 10_000_000
    """environment steps to train on (transitions: agent steps x plants); stops earlier at time_budget_s"""
    init_random_frames: int = 0
    """steps of uniform random actions before learning starts (0: the zero-residual actor explores from the start)"""
    frames_per_batch: int = 3_200
    """steps per collector batch"""
    updates_per_batch: int = 50
    """gradient steps per collector batch (the recurrent agent's batches are whole episodes: as many per step)"""
    batch_size: int = 256
    """transitions per gradient step"""
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    lr: float = 3e-4
    """Adam's step for the actor, the critics and alpha"""
    gamma: float = 0.99
    """discount per agent step (0.99 at 100 Hz: a horizon of about 1 s)"""
    tau: float = 0.005
    """soft update of the target critics"""
    alpha_init: float = 0.01
    """initial entropy temperature (learned)"""
    target_entropy: float | None = -7.0
    """the entropy the learned temperature holds the actor at (nats per agent step; None: SACLoss's -dim(a)); -7: a std
    of about 0.01 of the residual's bound per joint (6 / 2.5 N m), where -dim(a) holds about 0.1 (60 N m of jitter)"""
    time_budget_s: float = 1200.0
    """stop training after this many seconds (the issue's 20 min)"""
    eval_every: int = 160_000
    """environment steps between evaluations of the actor's mode on fixed episodes (0: none); they count in the time
    budget"""
    eval_seed: int = 10_000
    """seed of those episodes (plants, reference and events never trained on)"""
    seed: int = 0
    """seed of the networks, the collector's exploration and the episodes"""
    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(init_std=0.01))
    """the actor's and critics' sizes and the untrained actor's std (0.01 of the residual's bound)"""

    def __post_init__(self):
        for name in ("total_frames", "frames_per_batch", "updates_per_batch", "batch_size", "buffer_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.init_random_frames < 0 or self.eval_every < 0:
            raise ValueError(
                f"init_random_frames and eval_every must be >= 0, got {self.init_random_frames}, {self.eval_every}"
            )
        for name in ("lr", "tau", "alpha_init", "time_budget_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"target_entropy must be finite or None, got {self.target_entropy}")


def make_agent_env(env_cfg: ResidualEnvConfig, cfg: SACConfig, recurrent: RecurrentConfig | None = None):
    """The residual env and the agent's actor and critic; for the recurrent agent the env with InitTracker and its
    LSTMs' primers (their states per plant, reset at each episode)."""
    base = ResidualRISEEnv(env_cfg)
    torch.manual_seed(cfg.seed)
    obs_dim, n = observation_dim(base.n_dof), base.n_dof
    if recurrent is not None:
        actor = make_recurrent_actor(obs_dim, n, cfg.network, recurrent, base.action_spec)[0]
        qvalue = make_recurrent_qvalue(obs_dim, n, cfg.network, recurrent)[0]
    else:
        actor, qvalue = make_actor(obs_dim, n, cfg.network, base.action_spec), make_qvalue(obs_dim, n, cfg.network)
    env = with_recurrent_state(base, actor, qvalue)
    init_lazy([actor, qvalue], env)
    return env, actor, qvalue


def make_networks(env_cfg: ResidualEnvConfig, cfg: SACConfig, recurrent: RecurrentConfig | None = None):
    """The untrained actor and critic of ``cfg`` for the env of ``env_cfg``."""
    _, actor, qvalue = make_agent_env(env_cfg, cfg, recurrent)
    return actor, qvalue


def train_sac(
    env_cfg: ResidualEnvConfig,
    cfg: SACConfig,
    logger=None,
    progress: bool = True,
    recurrent: RecurrentConfig | None = None,
) -> TrainedAgent:
    """SAC on the residual env; returns the agent and its learning curve (training episodes' returns). With
    ``recurrent``, the history-conditioned agent: LSTM actor and critics, trained on slices of whole stored episodes."""
    if recurrent is not None and cfg.batch_size % recurrent.slice_len:
        raise ValueError(f"batch_size ({cfg.batch_size}) must be a multiple of slice_len ({recurrent.slice_len})")
    env, actor, qvalue = make_agent_env(dataclasses.replace(env_cfg, seed=cfg.seed), cfg, recurrent)
    env.set_seed(cfg.seed)
    B = env_cfg.batch_size
    frames_per_batch = max(B, cfg.frames_per_batch // B * B)
    updates_per_batch = cfg.updates_per_batch
    if (
        recurrent is not None
    ):  # whole episodes per batch: each plant's episode lies contiguous in the buffer, for the slice sampler
        episode = B * steps_per_episode(env_cfg)
        updates_per_batch = max(
            1, round(cfg.updates_per_batch * episode / frames_per_batch)
        )  # the same updates per step
        frames_per_batch = episode
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=cfg.total_frames,
        init_random_frames=cfg.init_random_frames,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    sampler = (
        SliceSampler(slice_len=recurrent.slice_len, traj_key=("collector", "traj_ids"), strict_length=True)
        if recurrent
        else RandomSampler()
    )
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), sampler=sampler, batch_size=cfg.batch_size)
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=cfg.alpha_init,
        delay_qvalue=True,
        action_spec=env.action_spec,
        target_entropy="auto" if cfg.target_entropy is None else cfg.target_entropy,
        deactivate_vmap=recurrent is not None,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    target = SoftUpdate(loss, tau=cfg.tau)
    opt_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=cfg.lr)
    opt_critic = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr)
    opt_alpha = torch.optim.Adam([loss.log_alpha], lr=cfg.lr)
    optimisers = (opt_actor, opt_critic, opt_alpha)
    curve = LearningCurve(actor, env_cfg, cfg.eval_seed, cfg.eval_every, cfg.time_budget_s, logger)
    frames = 0
    bar = tqdm(total=cfg.total_frames, desc="SAC", unit="step", disable=not progress)
    for batch in collector:
        frames += batch.numel()
        bar.update(batch.numel())
        curve.record(batch, frames)
        buffer.extend(batch.reshape(-1))
        if frames >= cfg.init_random_frames:
            for _ in range(updates_per_batch):
                sample = buffer.sample()
                if recurrent is not None:  # (slices, time): the LSTMs run over each slice from its stored first state
                    sample = sample.reshape(-1, recurrent.slice_len)
                out = loss(sample)
                for opt in optimisers:
                    opt.zero_grad()
                # the terms touch disjoint parameters (SACLoss detaches the critics in the actor's term): one backward
                (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
                for opt in optimisers:
                    opt.step()
                target.step()
            if logger is not None:
                logger.log_scalar("train/alpha", float(out["alpha"].detach()), step=frames)
                logger.log_scalar("train/loss_qvalue", float(out["loss_qvalue"].detach()), step=frames)
        curve.evaluate_if_due(frames)
        if curve.out_of_time():
            break
    bar.close()
    collector.shutdown()
    return TrainedAgent(
        "rl2" if recurrent is not None else "sac", actor, qvalue, env_cfg, cfg, curve.finish(), recurrent
    )
