"""What the agents' trainers share: the trained agent's record, the recurrent agent's env, the training episodes' returns
and the evaluation of an actor's mode on fixed episodes."""

from __future__ import annotations

import dataclasses
import math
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
    """frames (env steps at each training episode's end), episode_return (its mean over the batch's plants: the reward's sum),
    seconds; eval_frames, eval_return (the actor's mode on the fixed evaluation episodes); kept_frames, kept_eval_return
    (where the kept weights were evaluated, BestActor)"""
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
    """Mean return (-J_p, mean over plants and episodes) of the actor's mode on ``episodes`` episodes drawn with ``seed``."""
    env, steps = with_recurrent_state(ResidualRISEEnv(dataclasses.replace(env_cfg, seed=seed)), actor), steps_per_episode(env_cfg)
    total = 0.0
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(steps, actor, break_when_any_done=False)
            total += float(td["next", "reward"].sum(-2).mean())
    return total / episodes


def controller_return(name: str, env_cfg: ResidualEnvConfig, seed: int, episodes: int = 1) -> float:
    """Mean return (-J_p, mean over plants and episodes) of the recipes' controller ``name`` (e.g. oracle_nod: the true
    plant's inverse dynamics, the bound an agent could reach; nominal_id: the untrained agent) on the episodes that
    ``evaluate`` draws with ``seed``: the same plants, references and events, through the recipe's own closed loop."""
    from metarl.analysis.metrics import performance  # the recipes' loop imports the agents' controller: imported here
    from metarl.envs import TrackingEnv
    from metarl.loop.controllers import ControllersConfig, make_closed_loop
    from metarl.loop.rollout import run_closed_loop

    env = ResidualRISEEnv(dataclasses.replace(env_cfg, seed=seed))
    total = 0.0
    for _ in range(episodes):
        episode = TrackingEnv(dataclasses.replace(env.draw_episode(), t_final=env_cfg.t_final))
        loop, policy = make_closed_loop(name, episode, ControllersConfig(rise=env_cfg.rise), progress=False)
        total -= float(performance(run_closed_loop(loop, policy, progress=False), episode.dt, env_cfg.metrics)["J_p"].mean())
    return total / episodes


class BestActor:
    """The actor's weights at its best evaluation so far (the held-out evaluation episodes, never the test populations):
    training keeps them, as Stable-Baselines3's EvalCallback keeps its best model, since the residual agents' evaluation
    return can fall late in training (docs/agents.md)."""

    def __init__(self, actor: torch.nn.Module):
        self.actor, self.best, self.state, self.frames = actor, -math.inf, None, None

    def offer(self, eval_return: float, frames: int) -> None:
        if eval_return > self.best:
            self.best, self.frames = eval_return, frames
            self.state = {k: v.detach().clone() for k, v in self.actor.state_dict().items()}

    def restore(self, curve: dict) -> None:
        """Load the best weights into the actor (if any evaluation ran) and note in ``curve`` where they were taken."""
        if self.state is not None:
            self.actor.load_state_dict(self.state)
            curve["kept_frames"], curve["kept_eval_return"] = [self.frames], [self.best]
