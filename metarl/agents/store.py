"""Agent checkpoints: saved atomically, loaded with ``weights_only=True``, cached by a hash of their settings."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch
from omegaconf import OmegaConf

from metarl.agents.networks import RecurrentConfig
from metarl.agents.ppo import PPOConfig, make_ppo_agent_env, train_ppo
from metarl.agents.residual_env import ResidualEnvConfig
from metarl.agents.sac import SACConfig, make_agent_env, train_sac
from metarl.agents.training import TrainedAgent
from metarl.io import BrokenArtefact, atomic_save, cached, load_artefact, settings_hash

# the residual SAC; the same with LSTM actor and critics (RecurrentConfig); the residual PPO
AGENT_KINDS = ("sac", "rl2", "ppo")
TRAIN_CONFIGS = {"sac": SACConfig, "rl2": SACConfig, "ppo": PPOConfig}  # each kind's trainer settings


@dataclass
class AgentsConfig:
    """How a recipe trains the agents (sac, ppo, rl2) when ``gains.<kind>_checkpoint`` is not given (once, cached in
    ``cgan.cache`` by a hash of their settings; recipes/train_agent.py's settings)."""

    env: ResidualEnvConfig = field(default_factory=lambda: ResidualEnvConfig(batch_size=64))
    """their training env (its plants follow env.params and env.friction, its references cgan.data.trajectories)"""
    sac: SACConfig = field(default_factory=SACConfig)
    """the SAC settings of sac and rl2"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """the PPO settings of ppo"""
    recurrent: RecurrentConfig = field(default_factory=RecurrentConfig)
    """rl2's recurrence (its LSTMs, its training slices)"""


def agent_path(
    cache_dir: str | Path, kind: str, env_cfg: ResidualEnvConfig, train_cfg, recurrent: RecurrentConfig | None = None
) -> Path:
    """``<cache>/agent_<kind>_<hash of the settings>.pt`` (rl2: the recurrence in the hash too)."""
    check_kind(kind, train_cfg, recurrent)
    settings = [kind, dataclasses.asdict(env_cfg), dataclasses.asdict(train_cfg)] + (
        [dataclasses.asdict(recurrent)] if recurrent else []
    )
    return Path(cache_dir) / f"agent_{kind}_{settings_hash(settings)}.pt"


def check_kind(kind: str, train_cfg, recurrent: RecurrentConfig | None) -> None:
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent kind {kind!r}; choose from {AGENT_KINDS}")
    if not isinstance(train_cfg, TRAIN_CONFIGS[kind]):
        raise ValueError(
            f"agent kind {kind!r} trains with a {TRAIN_CONFIGS[kind].__name__}, got {type(train_cfg).__name__}"
        )
    if (kind == "rl2") != (recurrent is not None):
        raise ValueError(f"agent kind {kind!r} {'needs' if kind == 'rl2' else 'takes no'} a RecurrentConfig")


def save_agent(agent: TrainedAgent, path: str | Path) -> None:
    atomic_save(
        {
            "kind": agent.kind,
            "actor": agent.actor.state_dict(),
            "critic": agent.critic.state_dict(),
            "recurrent_config": dataclasses.asdict(agent.recurrent) if agent.recurrent else {},
            "env_config": dataclasses.asdict(agent.env_cfg),
            "train_config": dataclasses.asdict(agent.train_cfg),
            "curve": {k: torch.tensor(v, dtype=torch.float64) for k, v in agent.curve.items()},
        },
        path,
    )


def _config(cls, stored: dict):
    """The dataclass ``cls`` of a checkpoint's stored dict (fields it lacks at their defaults)."""
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), stored))


def load_agent(path: str | Path) -> TrainedAgent:
    """The agent of a checkpoint (a clear error naming the file if it is missing, truncated or foreign)."""
    stored = load_artefact(path, "agent checkpoint", ("kind", "actor", "critic", "env_config", "train_config", "curve"))
    try:
        kind = stored["kind"]
        env_cfg, train_cfg = (
            _config(ResidualEnvConfig, stored["env_config"]),
            _config(TRAIN_CONFIGS[kind], stored["train_config"]),
        )
        recurrent = _config(RecurrentConfig, stored["recurrent_config"]) if stored.get("recurrent_config") else None
        one = dataclasses.replace(env_cfg, batch_size=1)
        _, actor, critic = (
            make_ppo_agent_env(one, train_cfg) if kind == "ppo" else make_agent_env(one, train_cfg, recurrent)
        )
        actor.load_state_dict(stored["actor"])
        critic.load_state_dict(stored["critic"])
    except (RuntimeError, KeyError, ValueError, TypeError) as err:
        raise BrokenArtefact(f"{path} does not hold an agent of this code ({err})") from err
    curve = {k: v.tolist() for k, v in stored["curve"].items()}
    return TrainedAgent(kind, actor.eval(), critic.eval(), env_cfg, train_cfg, curve, recurrent)


def ensure_agent(
    cache_dir: str | Path,
    kind: str,
    env_cfg: ResidualEnvConfig,
    train_cfg,
    logger=None,
    progress: bool = True,
    recurrent: RecurrentConfig | None = None,
) -> tuple[Path, TrainedAgent]:
    """This agent's checkpoint and the agent (``train_cfg``: its kind's SACConfig or PPOConfig), trained and cached if
    it is not there yet (a broken entry is rebuilt)."""
    path = agent_path(cache_dir, kind, env_cfg, train_cfg, recurrent)

    def train() -> TrainedAgent:
        if kind == "ppo":
            agent = train_ppo(env_cfg, train_cfg, logger=logger, progress=progress)
        else:
            agent = train_sac(env_cfg, train_cfg, logger=logger, progress=progress, recurrent=recurrent)
        save_agent(agent, path)
        return agent

    return path, cached(path, load_agent, train, f"{kind} agent")
