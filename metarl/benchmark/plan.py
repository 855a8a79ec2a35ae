"""A study's configuration and its plan: every name and value checked, the CGANs each family needs trained (or found in
the cache), then the jobs (metarl.benchmark.study.Job), before any closed loop runs."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

from metarl.analysis.metrics import MetricsConfig
from metarl.benchmark.scenarios import load_scenario, scenario_env_config, scenario_names
from metarl.benchmark.study import LAUNCHERS, Job, plant_batches
from metarl.config_check import check_config_values
from metarl.data.steady_state import check_data_plant
from metarl.envs import BACKENDS, TrackingEnv
from metarl.loop.controllers import CONTROLLERS, GainsConfig, make_policy, same_without_disturbance
from metarl.loop.experiment import validate_names
from metarl.loop.fused import ENGINES
from metarl.modules.rise import RISEConfig
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANSourceConfig, cgan_for_envs

log = logging.getLogger(__name__)

DEFAULT_CONTROLLERS = [
    "oracle",
    "oracle_nod",
    "rise",
    "baseline",
    "cgan_z0",
    "indirect",
    "direct_paper",
    "direct",
    "nominal_id",
    "slotine_li",
    "slotine_li_composite",
]  # the paper's, the references eta needs, and the classical rows


@dataclass
class StudyConfig(WithPlugins):
    """Controllers x scenarios x plants (metarl.benchmark)."""

    scenarios: list[str] = field(default_factory=scenario_names)
    """the scenarios (metarl/conf/scenario/<name>.yaml, or scenario_dir's): all by default"""
    scenario_dir: str | None = None
    """a folder of scenario YAML files of your own (looked up before the packaged ones)"""
    controllers: list[str] = field(default_factory=lambda: list(DEFAULT_CONTROLLERS))
    """the controllers (any registered one; eta needs cgan_z0 and oracle_nod, the hold an oracle)"""
    n_plants: int = 50
    """plants per scenario"""
    seed: int = 1
    """seed of every scenario's plant draw (and, offset, of its random references)"""
    batch: int = 50
    """plants per job (one closed loop); each plant is the same whatever the batch"""
    workers: int = 2
    """local processes running jobs side by side (launcher=local)"""
    launcher: str = "local"
    """local (processes on this machine) or ray (Ray tasks on the cluster at ray_address)"""
    ray_address: str | None = None
    """launcher=ray: the cluster's address (host:port, or auto); None starts a local cluster"""
    out: str = "benchmark_results"
    """the study's folder (relative to where it is started; fixed, so that the same command resumes after a kill)"""
    backend: str = "torch"
    """physics of the batched plants (torch or compiled)"""
    engine: str = "auto"
    """closed loop: modules, fused or auto (metarl.loop.fused.engine)"""
    gains: GainsConfig = field(default_factory=GainsConfig)
    """the controllers' gains (the regulator's, RISE, come from each scenario)"""
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    """weights of eq5.1 and the recovery tolerance"""
    cgan: CGANSourceConfig = field(default_factory=CGANSourceConfig)
    """the CGAN of each family (trained and cached; its data follow the plant preset,
    metarl.data.family.covering_data); the random references are drawn within cgan.data.trajectories"""
    progress: bool = True
    """show a progress bar"""


def plan_study(cfg: StudyConfig, resolve=lambda p: p) -> tuple[list[Job], dict[str, str], Path]:
    """(the jobs, each scenario's description, the output folder) after every check; ``resolve`` makes a relative path
    absolute (Hydra's to_absolute_path in a recipe)."""
    check_config_values(cfg)
    validate_names(cfg.controllers, CONTROLLERS, "controllers")
    if len(set(cfg.scenarios)) != len(cfg.scenarios):
        raise ValueError(f"scenarios must not repeat, got {cfg.scenarios}")
    if cfg.launcher not in LAUNCHERS:
        raise ValueError(f"launcher must be one of {LAUNCHERS}, got {cfg.launcher!r}")
    validate_names([cfg.engine], ENGINES, "engine")
    validate_names([cfg.backend], BACKENDS, "backend")
    if cfg.gains.rise != RISEConfig():
        raise ValueError(
            "gains.rise is each scenario's (its rise: block, designed for its family; docs/benchmark.md), not the "
            f"study's; got {cfg.gains.rise}"
        )
    check_data_plant(cfg.cgan.data)
    if cfg.n_plants < 1 or cfg.batch < 1 or cfg.workers < 1:
        raise ValueError(f"n_plants, batch and workers must be >= 1, got {cfg.n_plants}, {cfg.batch}, {cfg.workers}")
    extra = resolve(cfg.scenario_dir) if cfg.scenario_dir else None
    if extra is not None and not Path(extra).is_dir():
        raise FileNotFoundError(f"scenario_dir {cfg.scenario_dir!r} is not a folder")
    if not cfg.scenarios:
        raise ValueError("no scenarios selected")
    scenarios = {name: load_scenario(name, extra) for name in cfg.scenarios}
    ranges = cfg.cgan.data.trajectories
    envs = {
        name: TrackingEnv(scenario_env_config(s, cfg.n_plants, cfg.seed, ranges, cfg.backend))
        for name, s in scenarios.items()
    }  # env errors first
    gains_of = {name: dataclasses.replace(cfg.gains, rise=s.rise) for name, s in scenarios.items()}
    for name, env in envs.items():  # the controllers without a CGAN: their gains checked before one is trained
        for c in cfg.controllers:
            if not CONTROLLERS[c].needs_cgan:
                make_policy(c, _small(env), gains_of[name], progress=False)
    if any(CONTROLLERS[c].needs_cgan for c in cfg.controllers):
        by_plant: dict = {}
        for name, s in scenarios.items():
            by_plant.setdefault(s.plant, []).append(name)
        for plant, names in by_plant.items():  # one CGAN per arm, covering every scenario's plants and references on it
            source = dataclasses.replace(cfg.cgan, cache=str(resolve(cfg.cgan.cache)), follows_env=True)
            path, _ = cgan_for_envs(
                [envs[n] for n in names],
                source,
                cfg.gains.cgan_checkpoint,
                explicit=frozenset({"trajectories"}),
                progress=cfg.progress,
            )
            for n in names:
                gains_of[n] = dataclasses.replace(gains_of[n], cgan_checkpoint=path)
                for c in cfg.controllers:  # trains (or finds) the indirect adaptor here, once, not in every worker
                    if CONTROLLERS[c].needs_cgan:
                        make_policy(c, _small(envs[n]), gains_of[n], progress=cfg.progress)
    builtin = {
        c for c in cfg.controllers if CONTROLLERS[c].build.__module__.startswith("metarl.")
    }  # a worker process has these on import
    twins = same_without_disturbance()

    def same_as(name: str, c: str) -> str | None:
        twin = twins.get(c)
        return twin if twin in cfg.controllers and not scenarios[name].events.disturbance else None

    jobs = [
        Job(
            name,
            scenarios[name],
            c,
            gains_of[name],
            cfg.n_plants,
            cfg.seed,
            first,
            n,
            ranges,
            cfg.metrics,
            cfg.backend,
            cfg.engine,
            None if c in builtin else CONTROLLERS[c],
            same_as(name, c),
            imports=tuple(cfg.imports),
        )
        for name in cfg.scenarios
        for c in cfg.controllers
        for first, n in plant_batches(cfg.n_plants, cfg.batch)
    ]
    return jobs, {name: s.description for name, s in scenarios.items()}, Path(resolve(cfg.out))


def _small(env: TrackingEnv) -> TrackingEnv:
    """The env of the first plant of ``env``'s batch (building a controller on it checks its gains and trains its
    caches)."""
    cfg = dataclasses.replace(
        env.cfg,
        batch_size=1,
        first_plant=0,
        plant_references=env.cfg.plant_references[:1] if env.cfg.plant_references else None,
    )
    return TrackingEnv(cfg)
