"""Training the residual agent with PPO, after TorchRL's sota-implementations/ppo (mujoco): a Collector over the batched
env, GAE on each batch, ClipPPOLoss over shuffled minibatches for a few epochs, Adam with gradient clipping and a
linearly annealed step, and a TorchRL logger."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from metarl.agents.networks import NetworkConfig, init_lazy, make_ppo_actor, make_value
from metarl.agents.observation import observation_dim
from metarl.agents.residual_env import ResidualEnvConfig, ResidualRISEEnv
from metarl.agents.training import LearningCurve, TrainedAgent


@dataclass
class PPOConfig:
    """PPO's settings (TorchRL's sota PPO mujoco defaults where they fit a batched env)."""

    total_frames: int = 6_000_000
    """environment steps to train on (transitions: agent steps x plants; about what 20 min give here on one core), over
    which the step anneals to 0; stops earlier at time_budget_s"""
    frames_per_batch: int = 8_192
    """steps per collector batch (a multiple of the env's plants: 64 plants x 128 agent steps)"""
    epochs: int = 5
    """passes of ClipPPOLoss over each batch"""
    minibatch_size: int = 1_024
    """transitions per gradient step"""
    lr: float = 3e-4
    """Adam's initial step, annealed linearly to 0 over total_frames (sota's; at 1e-3, faster in a 3-min run, the policy
    collapsed after 3.4 M steps)"""
    gamma: float = 0.99
    """discount per agent step"""
    gae_lambda: float = 0.95
    """GAE's lambda"""
    clip_epsilon: float = 0.2
    """the ratio's clip"""
    critic_coef: float = 0.25
    """weight of the value loss"""
    entropy_coef: float = 0.0
    """weight of the entropy bonus"""
    max_grad_norm: float = 0.5
    """gradient clipping"""
    time_budget_s: float = 1200.0
    """stop training after this many seconds (the issue's 20 min)"""
    eval_every: int = 320_000
    """environment steps between evaluations of the actor's mode on fixed episodes (0: none); they count in the time
    budget"""
    eval_seed: int = 10_000
    """seed of those episodes (plants, reference and events never trained on)"""
    seed: int = 0
    """seed of the networks, the collector's exploration and the episodes"""
    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(hidden=64, init_std=0.01))
    """the actor's and the value network's sizes (sota PPO's 64 x 64) and the initial exploration std (0.01 of the
    residual's bound: about 6 / 2.5 N m; 0.05's jitter cost three times nominal_id's J_p)"""

    def __post_init__(self):
        for name in ("total_frames", "frames_per_batch", "epochs", "minibatch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0, got {self.eval_every}")
        for name in ("lr", "clip_epsilon", "max_grad_norm", "time_budget_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("critic_coef", "entropy_coef"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        for name in ("gamma", "gae_lambda"):
            if not 0 < getattr(self, name) <= 1 or (name == "gamma" and self.gamma == 1):
                raise ValueError(f"{name} must be in (0, 1{')' if name == 'gamma' else ']'}, got {getattr(self, name)}")


def make_ppo_agent_env(env_cfg: ResidualEnvConfig, cfg: PPOConfig):
    """The residual env, PPO's actor and its value network."""
    env = ResidualRISEEnv(env_cfg)
    torch.manual_seed(cfg.seed)
    obs_dim = observation_dim(env.n_dof)
    actor, value = make_ppo_actor(obs_dim, env.n_dof, cfg.network, env.action_spec), make_value(obs_dim, cfg.network)
    init_lazy([actor, value], env)
    return env, actor, value


def train_ppo(env_cfg: ResidualEnvConfig, cfg: PPOConfig, logger=None, progress: bool = True) -> TrainedAgent:
    """PPO on the residual env; returns the agent and its learning curve (as train_sac's)."""
    env, actor, value = make_ppo_agent_env(dataclasses.replace(env_cfg, seed=cfg.seed), cfg)
    env.set_seed(cfg.seed)
    B = env_cfg.batch_size
    frames_per_batch = max(B, cfg.frames_per_batch // B * B)
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=cfg.total_frames,
        exploration_type=ExplorationType.RANDOM,
        auto_register_policy_transforms=False,
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=min(cfg.minibatch_size, frames_per_batch),
    )
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=value, average_gae=False)
    loss = ClipPPOLoss(
        actor,
        value,
        clip_epsilon=cfg.clip_epsilon,
        loss_critic_type="l2",
        entropy_bonus=cfg.entropy_coef > 0,
        entropy_coeff=cfg.entropy_coef if cfg.entropy_coef > 0 else None,
        critic_coeff=cfg.critic_coef,
        normalize_advantage=True,
    )
    params = list(actor.parameters()) + list(value.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    n_updates = max(
        1, cfg.total_frames // frames_per_batch * cfg.epochs * math.ceil(frames_per_batch / buffer.batch_size)
    )
    curve = LearningCurve(actor, env_cfg, cfg.eval_seed, cfg.eval_every, cfg.time_budget_s, logger)
    frames, done_updates = 0, 0
    bar = tqdm(total=cfg.total_frames, desc="PPO", unit="step", disable=not progress)
    for batch in collector:
        frames += batch.numel()
        bar.update(batch.numel())
        curve.record(batch, frames)
        for _ in range(cfg.epochs):
            with torch.no_grad():  # GAE on the (B, T) batch, its values from the current value network
                batch = advantage(batch)
            buffer.empty()
            buffer.extend(batch.reshape(-1))
            for minibatch in buffer:
                for group in opt.param_groups:  # the step annealed linearly (sota PPO's anneal_lr)
                    group["lr"] = cfg.lr * max(0.0, 1.0 - done_updates / n_updates)
                out = loss(minibatch)
                opt.zero_grad()
                (out["loss_objective"] + out["loss_critic"] + out.get("loss_entropy", torch.zeros(()))).backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                opt.step()
                done_updates += 1
        collector.update_policy_weights_()
        if logger is not None:
            logger.log_scalar("train/loss_critic", float(out["loss_critic"].detach()), step=frames)
        curve.evaluate_if_due(frames)
        if curve.out_of_time():
            break
    bar.close()
    collector.shutdown()
    return TrainedAgent("ppo", actor, value, env_cfg, cfg, curve.finish())
