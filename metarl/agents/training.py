"""What the agents' trainers share: the trained agent's record, the recurrent agent's env, the training episodes'
returns and the evaluation of an actor's mode on fixed episodes."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import LSTMModule

from metarl.agents.networks import RecurrentConfig
from metarl.agents.residual_env import ResidualEnvConfig, ResidualRISEEnv, steps_per_episode


@dataclass
class TrainedAgent:
    """An agent and how it was trained."""

    kind: str
    """sac, rl2 or ppo (metarl.agents.store.AGENT_KINDS)"""
    actor: torch.nn.Module
    critic: torch.nn.Module
    """SAC's twin Q-networks, or PPO's value network"""
    env_cfg: ResidualEnvConfig
    train_cfg: object
    """its SACConfig or PPOConfig"""
    curve: dict = field(default_factory=dict)
    """frames (env steps at each training episode's end), episode_return (its mean over the batch's plants: the reward's
    sum), seconds; eval_frames, eval_return (the actor's mode on the fixed evaluation episodes); kept_frames,
    kept_eval_return (where the kept weights were evaluated, LearningCurve)"""
    recurrent: RecurrentConfig | None = None
    """the recurrence of the history-conditioned agent (None: the MLP agent)"""


def with_recurrent_state(env: ResidualRISEEnv, *modules):
    """``env`` as it is, or for modules with LSTMs (the recurrent agent's) with InitTracker and the LSTMs' primers."""
    lstms = [m for module in modules for m in module.modules() if isinstance(m, LSTMModule)]
    if not lstms:
        return env
    return TransformedEnv(env, Compose(InitTracker(), *(m.make_tensordict_primer() for m in lstms)))


def episode_returns(batch: TensorDict, running: torch.Tensor) -> tuple[list[float], torch.Tensor]:
    """Mean-over-plants returns of the episodes that ended in a collector ``batch`` (B, T), and the running sums."""
    reward = batch["next", "reward"].squeeze(-1)  # (B, T)
    done = batch["next", "done"].squeeze(-1)
    out = []
    for k in range(reward.shape[1]):
        running = running + reward[:, k].to(torch.float64)
        if bool(done[:, k].all()):
            out.append(float(running.mean()))
            running = torch.zeros_like(running)
    return out, running


def evaluate(actor, env_cfg: ResidualEnvConfig, seed: int, episodes: int = 1) -> float:
    """Mean return (-J_p, mean over plants and episodes) of the actor's mode on ``episodes`` episodes drawn with
    ``seed``."""
    env, steps = (
        with_recurrent_state(ResidualRISEEnv(dataclasses.replace(env_cfg, seed=seed)), actor),
        steps_per_episode(env_cfg),
    )
    total = 0.0
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(steps, actor, break_when_any_done=False)
            total += float(td["next", "reward"].sum(-2).mean())
    return total / episodes


class LearningCurve:
    """What both trainers record as they go: each training episode's return (mean over the batch's plants) as it
    ends, the actor's mode on the fixed held-out evaluation episodes every ``eval_every`` steps, and the weights of
    its best evaluation, which the agent keeps (as Stable-Baselines3's EvalCallback keeps its best model: the
    residual agents' evaluation return can fall late in training, docs/agents.md). The evaluation episodes are never
    a test population."""

    def __init__(
        self,
        actor: torch.nn.Module,
        env_cfg: ResidualEnvConfig,
        eval_seed: int,
        eval_every: int,
        time_budget_s: float,
        logger=None,
    ):
        self.actor, self.env_cfg, self.eval_seed, self.eval_every, self.time_budget_s, self.logger = (
            actor,
            env_cfg,
            eval_seed,
            eval_every,
            time_budget_s,
            logger,
        )
        self.curve = {"frames": [], "episode_return": [], "seconds": [], "eval_frames": [], "eval_return": []}
        self.running = torch.zeros(env_cfg.batch_size, dtype=torch.float64)
        self.next_eval, self.best, self.best_state, self.best_frames = 0, -math.inf, None, None
        self.start = time.monotonic()

    def record(self, batch: TensorDict, frames: int) -> None:
        """The episodes that ended in a collector ``batch``; ``frames``: the steps collected so far, this batch
        included."""
        returns, self.running = episode_returns(batch, self.running)
        for r in returns:
            self.curve["frames"].append(frames)
            self.curve["episode_return"].append(r)
            self.curve["seconds"].append(time.monotonic() - self.start)
            if self.logger is not None:
                self.logger.log_scalar("train/episode_return", r, step=frames)

    def evaluate_if_due(self, frames: int) -> None:
        """Evaluate the actor's mode when ``eval_every`` steps have passed since the last evaluation (0: never); keep
        its weights if they are the best so far."""
        if not self.eval_every or frames < self.next_eval:
            return
        value = evaluate(self.actor, self.env_cfg, self.eval_seed)
        self.curve["eval_frames"].append(frames)
        self.curve["eval_return"].append(value)
        self.next_eval = frames + self.eval_every
        if value > self.best:
            self.best, self.best_frames = value, frames
            self.best_state = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}
        if self.logger is not None:
            self.logger.log_scalar("eval/return", value, step=frames)

    def out_of_time(self) -> bool:
        return time.monotonic() - self.start > self.time_budget_s

    def finish(self) -> dict:
        """Load the best evaluation's weights into the actor (if any evaluation ran) and return the curve, with where
        they were taken (kept_frames, kept_eval_return)."""
        if self.best_state is not None:
            self.actor.load_state_dict(self.best_state)
            self.curve["kept_frames"], self.curve["kept_eval_return"] = [self.best_frames], [self.best]
        return self.curve
