"""Train a TorchRL agent on the manipulator benchmark (issues 17, 27): a residual SAC, PPO or RL²-style recurrent SAC
over nominal_id's feedforward under RISE, with domain randomisation over the +-50 % family, random references within the
CGAN's trained ranges, and random payload steps and disturbances (metarl.agents.residual_env). One agent per seed, each
cached by a hash of its settings (``<cache>/agent_<kind>_<hash>.pt``); the learning curve of every seed in one figure.

    python recipes/train_agent.py              # 3 seeds of the residual SAC, then F_agent_learning_curve_sac.png
    python recipes/train_agent.py 'seeds=[0]' sac.time_budget_s=300
    python recipes/train_agent.py kind=ppo     # the residual PPO (ClipPPOLoss + GAE), F_agent_learning_curve_ppo.png

Writes ``F_agent_learning_curve_<kind>.png`` (return, -J_p per episode (5 s by default), against environment steps: the
training episodes, and the actor's mode on fixed held-out episodes beside nominal_id (the untrained agent); each seed,
their mean and min-max band), ``agent.json`` (per seed: checkpoint, steps, seconds, evaluation return) and the training
logs (logger.*).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import OmegaConf

from metarl.agents.networks import RecurrentConfig
from metarl.agents.ppo import PPOConfig, make_ppo_agent_env
from metarl.agents.residual_env import ResidualEnvConfig, ResidualRISEEnv
from metarl.agents.sac import SACConfig, make_networks
from metarl.agents.store import AGENT_KINDS, ensure_agent
from metarl.agents.training import evaluate
from metarl.analysis.metrics import performance, write_json
from metarl.analysis.plotting import plt, save_figure
from metarl.analysis.run_logging import LoggerConfig, close_logger, make_logger
from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.envs import TrackingEnv
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.plugins import WithPlugins

log = logging.getLogger("train_agent")


@dataclass
class TrainAgentRecipe(WithPlugins):
    """Configuration of the agent-training recipe."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list: sweeps (-m) run through the joblib launcher"""
    kind: str = "sac"
    """the agent: sac (residual SAC, MLP actor and critics), rl2 (the same with LSTM actor and critics: RL²-style) or
    ppo (residual PPO: ClipPPOLoss with GAE)"""
    env: ResidualEnvConfig = field(default_factory=lambda: ResidualEnvConfig(batch_size=64))
    """the training environment: plants, references, events, action repeat, the residual's bound"""
    sac: SACConfig = field(default_factory=SACConfig)
    """SAC's settings and the time budget (kinds sac and rl2)"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO's settings and the time budget (kind ppo)"""
    recurrent: RecurrentConfig = field(default_factory=RecurrentConfig)
    """rl2's recurrence (LSTM size, training slices)"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """seeds trained, one agent each (the learning curve's band)"""
    eval_seed: int = 10_000
    """seed of the evaluation episodes (plants, reference, events never trained on)"""
    eval_episodes: int = 2
    """evaluation episodes per agent"""
    cache: str = "checkpoints"
    """folder (relative to where the recipe is started) caching trained agents by a hash of their settings"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """training scalars (wandb offline by default)"""
    progress: bool = True
    """show progress bars"""


store_recipe("train_agent", TrainAgentRecipe)


def check(cfg: TrainAgentRecipe) -> None:
    if cfg.kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent kind {cfg.kind!r}; choose from {AGENT_KINDS}")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct seeds, got {cfg.seeds}")
    if cfg.eval_episodes < 1:
        raise ValueError(f"eval_episodes must be >= 1, got {cfg.eval_episodes}")
    ResidualRISEEnv(
        dataclasses.replace(cfg.env, batch_size=1)
    )  # the env's errors (plant, backend, gains, references) before any training


def _band(ax, curves: dict[int, dict], x: str, y: str, color: str) -> None:
    """Each seed thin; their mean and min-max band on a common grid of environment steps."""
    ok = {seed: c for seed, c in curves.items() if len(c.get(x, [])) > 1}
    if ok:
        grid = np.linspace(max(c[x][0] for c in ok.values()), min(c[x][-1] for c in ok.values()), 100)
        ys = np.stack([np.interp(grid, c[x], c[y]) for c in ok.values()])
        ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.25, color=color, label=f"min-max over {len(ys)} seeds")
        ax.plot(grid, ys.mean(0), color=color, lw=2, label="mean")
    for seed, c in curves.items():
        ax.plot(c.get(x, []), c.get(y, []), lw=0.7, alpha=0.6, label=f"seed {seed}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def plot_learning_curves(
    curves: dict[int, dict], path: Path, title: str, baseline: float | None = None, bound: float | None = None
) -> None:
    """Return against environment steps: the training episodes (stochastic actor, each episode's own plants and events)
    and the actor's mode on the fixed held-out evaluation episodes, with nominal_id's return there (``baseline``) and
    the oracle's (``bound``: the true plant's inverse dynamics, what a perfect feedforward reaches)."""
    fig, (ax_train, ax_eval) = plt.subplots(1, 2, figsize=(12, 4))
    _band(ax_train, curves, "frames", "episode_return", "C0")
    ax_train.set_title("training episodes")
    _band(ax_eval, curves, "eval_frames", "eval_return", "C2")
    if baseline is not None:
        ax_eval.axhline(baseline, color="k", ls="--", lw=1, label="nominal_id (the untrained agent)")
    if bound is not None:
        ax_eval.axhline(bound, color="C3", ls=":", lw=1.5, label="oracle_nod (the true plant's inverse dynamics)")
    kept = [(c["kept_frames"][0], c["kept_eval_return"][0]) for c in curves.values() if c.get("kept_frames")]
    if kept:
        ax_eval.plot(*zip(*kept), "k*", ms=10, label="the kept weights (best evaluation)")
    ax_eval.legend(fontsize=7)
    ax_eval.set_title("evaluation: the actor's mode on fixed held-out episodes")
    for ax in (ax_train, ax_eval):
        ax.set_xlabel("environment steps (agent steps x plants)")
        ax.set_ylabel("episode return (-(Q IAE + R2 IAR), mean over plants)")
    fig.suptitle(title)
    save_figure(fig, path)


def run(cfg: TrainAgentRecipe, out: Path) -> dict:
    check(cfg)
    cache = Path(to_absolute_path(cfg.cache))
    logger = make_logger(cfg.logger, out, f"train_agent_{cfg.kind}")
    results, curves = {}, {}
    recurrent = cfg.recurrent if cfg.kind == "rl2" else None
    for seed in cfg.seeds:
        train_cfg = dataclasses.replace(cfg.ppo if cfg.kind == "ppo" else cfg.sac, seed=seed)
        start = time.monotonic()
        path, agent = ensure_agent(
            cache, cfg.kind, cfg.env, train_cfg, logger=logger, progress=cfg.progress, recurrent=recurrent
        )
        curves[seed] = agent.curve
        eval_return = evaluate(agent.actor, cfg.env, cfg.eval_seed, cfg.eval_episodes)
        results[str(seed)] = {
            "checkpoint": str(path),
            "env_steps": int(agent.curve["frames"][-1]) if agent.curve["frames"] else 0,
            "train_seconds": float(agent.curve["seconds"][-1]) if agent.curve["seconds"] else 0.0,
            "plant_periods": (int(agent.curve["frames"][-1]) if agent.curve["frames"] else 0) * cfg.env.action_repeat,
            "eval_return": eval_return,
            "wall_seconds_this_run": time.monotonic() - start,
        }
        log.info("seed %d: %s", seed, results[str(seed)])
    name = {
        "sac": "residual SAC",
        "rl2": "residual SAC with LSTM actor and critics (RL²-style)",
        "ppo": "residual PPO",
    }[cfg.kind]
    if cfg.kind == "ppo":
        untrained, eval_seed = (
            make_ppo_agent_env(dataclasses.replace(cfg.env, batch_size=1), cfg.ppo)[1],
            cfg.ppo.eval_seed,
        )
    else:
        untrained, eval_seed = make_networks(cfg.env, cfg.sac, recurrent)[0], cfg.sac.eval_seed
    nominal = evaluate(
        untrained, cfg.env, eval_seed
    )  # the zero residual (nominal_id) on the curves' evaluation episodes
    nominal_eval = evaluate(
        untrained, cfg.env, cfg.eval_seed, cfg.eval_episodes
    )  # and on the episodes of each seed's eval_return
    oracle = controller_return("oracle_nod", cfg.env, eval_seed)  # the bound on the curves' evaluation episodes
    oracle_eval = controller_return("oracle_nod", cfg.env, cfg.eval_seed, cfg.eval_episodes)
    plot_learning_curves(
        curves, out / f"F_agent_learning_curve_{cfg.kind}.png", f"{name} over nominal_id + RISE", nominal, oracle
    )
    summary = {
        "kind": cfg.kind,
        "seeds": results,
        "nominal_id_curve_return": nominal,
        "nominal_id_eval_return": nominal_eval,
        "oracle_nod_curve_return": oracle,
        "oracle_nod_eval_return": oracle_eval,
        "config": OmegaConf.to_container(OmegaConf.structured(cfg)),
    }
    write_json(summary, out / "agent.json")
    close_logger(logger)
    return summary


def controller_return(name: str, env_cfg: ResidualEnvConfig, seed: int, episodes: int = 1) -> float:
    """Mean return (-J_p, mean over plants and episodes) of the recipes' controller ``name`` (e.g. oracle_nod: the true
    plant's inverse dynamics, the bound an agent could reach; nominal_id: the untrained agent) on the episodes that
    ``evaluate`` draws with ``seed``: the same plants, references and events, through the recipe's own closed loop."""
    env = ResidualRISEEnv(dataclasses.replace(env_cfg, seed=seed))
    total = 0.0
    for _ in range(episodes):
        episode = TrackingEnv(dataclasses.replace(env.draw_episode(), t_final=env_cfg.t_final))
        loop, policy = make_closed_loop(name, episode, GainsConfig(rise=env_cfg.rise), progress=False)
        total -= float(
            performance(run_closed_loop(loop, policy, progress=False), episode.dt, env_cfg.metrics)["J_p"].mean()
        )
    return total / episodes


@hydra.main(version_base=None, config_name="train_agent")
def main(cfg) -> None:
    run(recipe_config(cfg), Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
