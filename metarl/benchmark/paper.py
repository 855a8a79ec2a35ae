"""The paper's manipulator simulations (sim1, sim2) as closed-loop jobs: the single run of the Table 2 plant and a
population of random plants, checked before any work, run side by side, and their per-plant metrics with the
adaptation measures (eta, the Gen(z) errors); recipes/manipulator.py is the script over it, and
:mod:`metarl.benchmark.paper_report` writes its tables and figures."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from hydra.utils import to_absolute_path

from metarl.agents.residual_env import check_agent_env
from metarl.agents.store import AGENT_KINDS, ensure_agent
from metarl.analysis.adaptation_metrics import ERROR_TIMES, LatentTargets, generator_errors, latent_settle_time
from metarl.analysis.metrics import MetricsConfig, adaptation_efficiency
from metarl.config_check import check_config_values, settings_named
from metarl.data.steady_state import check_data_plant
from metarl.envs import BACKENDS, TrackingEnv, TrackingEnvConfig, make_plant
from metarl.envs.tracking_env import DIVERGENCE_MODES
from metarl.loop.controllers import CONTROLLERS, cgan_controllers, make_policy
from metarl.loop.experiment import SIMULATIONS, simulation_env_config, validate_names
from metarl.loop.fused import ENGINES, resolve_engine
from metarl.training.cgan import cgan_for_envs, load_cgan

POPULATION_LOG_EVERY = 100  # control periods between the population's logged entries (z(t) for the Gen(z) errors)


@dataclass
class PopulationConfig:
    """The same simulations over random plants of the env's family (beyond the paper's single runs)."""

    n_plants: int = 20
    """random plants per simulation, each uncertain parameter uniform within +-env.uncertainty_pct % of nominal (0 =
    skip the population study)"""
    seed: int = 1
    """seed of the plant draw"""
    controllers: list[str] = field(
        default_factory=lambda: [
            "oracle",
            "oracle_nod",
            "baseline",
            "cgan_z0",
            "cgan_best",
            "indirect",
            "direct_paper",
            "direct",
            "nominal_id",
            "slotine_li",
            "slotine_li_composite",
        ]
    )
    """controllers of the population study (any of the recipe's; eta needs cgan_z0 and oracle_nod)"""


@dataclass
class RunConfig:
    """How the recipe's closed loops run (the numbers do not depend on it)."""

    engine: str = "auto"
    """closed loop: modules, fused or auto (metarl.loop.fused.engine: fused where it runs, else modules; logged)"""
    workers: int = 2
    """simulations run side by side in this many processes (1 = one after the other; same numbers)"""
    log_every: int = 10
    """keep every n-th control period of the single runs in the logs and figures (metrics use every period)"""
    replay_history: bool = True
    """save what direct_paper's replay was offered and held (replay_<sim>_direct_paper.pt, for
    notebooks/replay_buffer_analysis.ipynb)"""
    progress: bool = True
    """show progress bars"""


def single_env_config(env_cfg: TrackingEnvConfig) -> TrackingEnvConfig:
    """The single run's plant: the nominal plant of the env's family (the paper's run on Table 2's plant)."""
    return dataclasses.replace(env_cfg, uncertainty_pct=0.0, batch_size=1)


def check_paper_runs(cfg, explicit: frozenset[str] = frozenset()) -> dict:
    """Validate everything of the manipulator recipe's config ``cfg`` (recipes/manipulator.py) before simulating:
    names, gains, env configs, controller chains (training and caching the CGAN and agents first where a controller
    needs one; ``cfg.gains`` then names them). ``explicit``: the cgan.data fields set on the command line (kept when
    the data follow the env). Returns each simulation's env config."""
    check_config_values(cfg)
    validate_names(cfg.controllers, CONTROLLERS, "controllers")
    pop, run = cfg.population, cfg.run
    if pop.n_plants < 0:
        raise ValueError(f"population.n_plants must be >= 0, got {pop.n_plants}")
    if not 0 <= cfg.env.uncertainty_pct < 100:
        raise ValueError(
            f"env.uncertainty_pct (the population's box) must be in [0, 100), got {cfg.env.uncertainty_pct}"
        )
    if cfg.env.batch_size != 1:
        raise ValueError(
            f"env.batch_size must be 1 (the single run is the nominal plant), got {cfg.env.batch_size}; the random "
            "plants are "
            "population.n_plants"
        )
    if pop.n_plants:
        validate_names(pop.controllers, CONTROLLERS, "population.controllers")
    validate_names(cfg.simulations, SIMULATIONS, "simulations")
    validate_names([run.engine], ENGINES, "run.engine")
    validate_names([cfg.env.backend], BACKENDS, "env.backend")
    validate_names(
        [cfg.env.on_divergence], DIVERGENCE_MODES, "env.on_divergence"
    )  # the population's plants are held whatever it says
    if (
        set(AGENT_KINDS) & {*cfg.controllers, *(pop.controllers if pop.n_plants else [])}
        or cfg.agents.env != type(cfg)().agents.env
    ):
        # the agents' env where an agent runs or it is set (its default's two joints are the arms', not another plant's)
        check_agent_env(cfg.agents.env, make_plant(cfg.env.plant).n_dof, "agents.env")
    check_data_plant(cfg.cgan.data)
    if run.log_every < 1 or run.workers < 1:
        raise ValueError(f"run.log_every and run.workers must be >= 1, got {run.log_every}, {run.workers}")
    cfg.logger.check_rate(run.log_every)
    events = cfg.env.events  # sim1's payload step: env.events.load_time and load_frac
    env_cfgs = {
        sim: simulation_env_config(sim, single_env_config(cfg.env), events.load_time, events.load_frac)
        for sim in cfg.simulations
    }
    with settings_named("env", cfg.env):  # env errors before any training, named by their setting
        runs = [(TrackingEnv(job["env_cfg"]), job["names"], job["engine"]) for job in simulation_jobs(cfg, env_cfgs)]
    for kind in AGENT_KINDS:  # the agents trained (or found in the cache) before any closed loop
        if any(kind in names for _, names, *_ in runs) and getattr(cfg.gains, f"{kind}_checkpoint") is None:
            agent_env = dataclasses.replace(
                cfg.agents.env,
                params=dict(cfg.env.params),
                friction=cfg.env.friction,
                trajectories=cfg.cgan.data.trajectories,
            )
            path, _ = ensure_agent(
                to_absolute_path(cfg.cgan.cache),
                kind,
                agent_env,
                cfg.agents.ppo if kind == "ppo" else cfg.agents.sac,
                progress=run.progress,
                recurrent=cfg.agents.recurrent if kind == "rl2" else None,
            )
            cfg.gains = dataclasses.replace(cfg.gains, **{f"{kind}_checkpoint": str(path)})
    needs_cgan = lambda name: CONTROLLERS[name].needs_cgan  # noqa: E731
    for env, names, *_ in runs:  # the controllers without a CGAN: their gains are checked before one is trained
        for name in names:
            if not needs_cgan(name):
                make_policy(name, env, cfg.gains, run.progress)
    cgan_envs = [env for env, names, *_ in runs if any(needs_cgan(name) for name in names)]
    if cgan_envs:  # the family checked (and the data made to follow the env) before a CGAN is trained
        path, data = cgan_for_envs(
            cgan_envs,
            dataclasses.replace(cfg.cgan, cache=to_absolute_path(cfg.cgan.cache)),
            cfg.gains.cgan_checkpoint,
            explicit,
            run.progress,
        )
        cfg.cgan = dataclasses.replace(cfg.cgan, data=data)
        cfg.gains = dataclasses.replace(cfg.gains, cgan_checkpoint=path)
    for env, names, *_ in runs:
        for name in names:
            if needs_cgan(name):
                make_policy(name, env, cfg.gains, run.progress)
    for env, names, engine in runs:
        for name in names:
            resolve_engine(engine, name, env, cfg.gains)
    return env_cfgs


def population_env_config(env_cfg: TrackingEnvConfig, pop: PopulationConfig, box_pct: float) -> TrackingEnvConfig:
    """The population's plants (within +-``box_pct`` % of nominal); a plant that leaves the box is held and marked, and
    the others run on (on_divergence="hold")."""
    return dataclasses.replace(
        env_cfg, batch_size=pop.n_plants, uncertainty_pct=box_pct, seed=pop.seed, on_divergence="hold"
    )


def single_rides_along(cfg) -> bool:
    """The single run (the nominal plant) rides in the population's batch as its plant 0 whenever there is a population:
    one closed loop per controller and simulation instead of two (the same numbers: the plants of a batch are
    independent, tested)."""
    return bool(cfg.population.n_plants)


def combined_env_config(env_cfg: TrackingEnvConfig, pop: PopulationConfig, box_pct: float) -> TrackingEnvConfig:
    """Plant 0 the nominal plant of ``env_cfg``, plants 1..n the population's draw."""
    return dataclasses.replace(
        population_env_config(env_cfg, pop, box_pct), batch_size=pop.n_plants + 1, nominal_first=True
    )


def simulation_jobs(cfg, env_cfgs: dict) -> list[dict]:
    """The closed-loop jobs (run_controllers' arguments): per simulation the single run and the
    population's, or one combined job when the single rides along (single_rides_along)."""
    pop, run, box = cfg.population, cfg.run, cfg.env.uncertainty_pct
    if single_rides_along(cfg):
        names = list(dict.fromkeys([*cfg.controllers, *pop.controllers]))
        return [
            dict(
                names=names,
                env_cfg=combined_env_config(env_cfg, pop, box),
                tag=sim,
                log_every=run.log_every,
                replay_history=run.replay_history,
                engine=run.engine,
                history_plants=slice(0, 1),
            )
            for sim, env_cfg in env_cfgs.items()
        ]
    return [
        dict(
            names=cfg.controllers,
            env_cfg=env_cfg,
            tag=sim,
            log_every=run.log_every,
            replay_history=run.replay_history,
            engine=run.engine,
        )
        for sim, env_cfg in env_cfgs.items()
    ]


def _plants(values: dict, plants: slice) -> dict:
    return {m: v[plants] for m, v in values.items()}


def simulation_results(cfg, env_cfgs: dict, done: list[dict]) -> tuple[dict, dict]:
    """From the jobs' runs: per simulation the single run's {name: (log, values)} with its latent
    targets, and the population's per-plant values {name: values}."""
    pop = cfg.population
    singles, populations = {}, {}
    for i, (sim, env_cfg) in enumerate(env_cfgs.items()):
        if single_rides_along(cfg):
            runs = done[i]
            values, targets = adaptation_metrics(cfg, combined_env_config(env_cfg, pop, cfg.env.uncertainty_pct), runs)
            singles[sim] = (
                {
                    name: (log[0:1], _plants(values[name], slice(0, 1)))
                    for name, (log, _) in runs.items()
                    if name in cfg.controllers
                },
                targets,
            )
            populations[sim] = {name: _plants(values[name], slice(1, None)) for name in pop.controllers}
            continue
        values, targets = adaptation_metrics(cfg, env_cfg, done[i])
        singles[sim] = ({name: (log, values[name]) for name, (log, _) in done[i].items()}, targets)
    return singles, populations


def latent_targets(targets: LatentTargets, t_final: float) -> dict:
    """The best z of plant 0 (before and, with a payload step, after it) for F_z: label -> (z, (t0, t1))."""
    (z0, _), *after = targets.best
    if not after:
        return {"best z (true plant)": (z0[0], (0.0, t_final))}
    return {
        "best z before the payload": (z0[0], (0.0, targets.load_time)),
        "best z after": (after[0][0][0], (targets.load_time, t_final)),
    }


def adaptation_rows(metrics: MetricsConfig) -> list[str]:
    """The table rows of the adaptation measures: eta, the RMS windows, the Gen(z) errors at ERROR_TIMES (alone, then
    over the best z's)."""
    return [
        "eta",
        *(f"rms_{t0:g}_{t1:g}" for t0, t1 in metrics.rms_windows),
        *(f"gen_err_{t:g}" for t in ERROR_TIMES),
        *(f"gen_err_ratio_{t:g}" for t in ERROR_TIMES),
        "settle_s",
        "bound_hit_frac",
    ]


def adaptation_metrics(cfg, env_cfg: TrackingEnvConfig, runs: dict) -> tuple[dict, LatentTargets | None]:
    """Each controller's per-plant metrics with the adaptation measures added: eta (with cgan_z0 and
    oracle_nod in the run) and, for the controllers with a latent, the error of Gen(z(t)) against the
    true plant's C_uss at metarl.analysis.adaptation_metrics.ERROR_TIMES (alone and over the best z's error);
    and the latent targets (None without a controller holding a latent)."""
    values = {name: dict(v) for name, (_, v) in runs.items()}
    if "cgan_z0" in values and "oracle_nod" in values:
        for vals in values.values():
            vals["eta"] = adaptation_efficiency(vals["IAE"], values["cgan_z0"]["IAE"], values["oracle_nod"]["IAE"])
    with_latent = [name for name, (log, _) in runs.items() if log is not None and name in cgan_controllers()]
    targets = None
    if with_latent:
        targets = LatentTargets(TrackingEnv(env_cfg), load_cgan(cfg.gains.cgan_checkpoint)[0])
        for name in with_latent:
            values[name].update(generator_errors(runs[name][0], targets))
            if (
                targets.load_time is not None
            ):  # seconds until Gen(z) stays within 1.5x the loaded plant's best z's error
                values[name]["settle_s"] = latent_settle_time(runs[name][0], targets)
    return values, targets
