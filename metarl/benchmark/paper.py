"""The paper's manipulator simulations (sim1, sim2) as closed-loop jobs: the single run of the Table 2 plant and a
population of random plants, checked before any work, run side by side, and their per-plant metrics with the
adaptation measures (eta, the Gen(z) errors); recipes/manipulator.py is the script over it, and
:mod:`metarl.benchmark.paper_report` writes its tables and figures."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from hydra.utils import to_absolute_path

from metarl.agents.store import AGENT_KINDS, ensure_agent
from metarl.analysis.adaptation_metrics import ERROR_TIMES, LatentTargets, generator_errors, latent_settle_time
from metarl.analysis.metrics import MetricsConfig, adaptation_efficiency
from metarl.config_check import check_config_values
from metarl.data.family import FAMILY_MODES
from metarl.data.steady_state import check_data_plant
from metarl.agents.residual_env import check_agent_env
from metarl.envs import BACKENDS, TrackingEnv, TrackingEnvConfig, make_plant
from metarl.envs.tracking_env import DIVERGENCE_MODES
from metarl.loop.controllers import CONTROLLERS, cgan_controllers, make_policy
from metarl.loop.experiment import SIMULATIONS, simulation_env_config, validate_names
from metarl.loop.fused import ENGINES, resolve_engine
from metarl.training.cgan import cgan_for_envs, load_cgan

POPULATION_LOG_EVERY = 100  # control periods between the population's logged entries (z(t) for the Gen(z) errors)


@dataclass
class PopulationConfig:
    """The same simulations over random plants (beyond the paper's single runs)."""

    n_plants: int = 20
    """random plants per simulation (0 = skip the population study)"""
    uncertainty_pct: float = 50.0
    """each uncertain parameter uniform within +-p % of nominal"""
    seed: int = 1
    """seed of the plant draw"""
    backend: str = "compiled"
    """physics of the batched population runs: the analytic model, stepped per plant by its compiled dynamics (compiled, ~10 % faster here) or by torch (torch); the same numbers to rounding"""
    controllers: list[str] = field(default_factory=lambda: ["oracle", "oracle_nod", "baseline", "cgan_z0", "cgan_best", "indirect", "direct_paper", "direct",
                                                                          "nominal_id", "slotine_li", "slotine_li_composite"])
    """controllers of the population study (any of the recipe's; eta needs cgan_z0 and oracle_nod)"""
    engine: str = "auto"
    """closed loop: modules, fused or auto (metarl.loop.fused.engine: fused where it runs, else modules); the same numbers; when the single run rides along, the recipe's engine applies"""


def check_paper_runs(cfg, explicit: frozenset[str] = frozenset()) -> dict:
    """Validate everything of the manipulator recipe's config ``cfg`` (recipes/manipulator.py) before simulating:
    names, gains, env configs, controller chains (training and caching the CGAN and agents first where a controller
    needs one; ``cfg.gains`` then names them). ``explicit``: the cgan_data fields set on the command line (kept when
    the data follow the env). Returns each simulation's env config."""
    check_config_values(cfg)
    validate_names(cfg.controllers, CONTROLLERS, "controllers")
    pop = cfg.population
    if pop.n_plants < 0 or not 0 <= pop.uncertainty_pct < 100:
        raise ValueError(f"population needs n_plants >= 0 and 0 <= uncertainty_pct < 100, got {pop}")
    if pop.n_plants:
        validate_names(pop.controllers, CONTROLLERS, "population.controllers")
    validate_names(cfg.simulations, SIMULATIONS, "simulations")
    validate_names([cfg.cgan_family], FAMILY_MODES, "cgan_family")
    validate_names([cfg.engine], ENGINES, "engine")
    validate_names([pop.engine], ENGINES, "population.engine")
    validate_names([pop.backend], BACKENDS, "population.backend")
    validate_names([cfg.env.on_divergence], DIVERGENCE_MODES, "env.on_divergence")  # the population's plants are held whatever it says
    check_agent_env(cfg.agent_env, make_plant(cfg.env.plant).n_dof)
    check_data_plant(cfg.cgan_data)
    if cfg.log_every < 1 or cfg.workers < 1:
        raise ValueError(f"log_every and workers must be >= 1, got {cfg.log_every}, {cfg.workers}")
    cfg.logger.check_rate(cfg.log_every)
    env_cfgs = {sim: simulation_env_config(sim, cfg.env, cfg.load_time, cfg.load_frac) for sim in cfg.simulations}
    runs = [(TrackingEnv(job["env_cfg"]), job["names"], job["engine"], job["replay_history"]) for job in simulation_jobs(cfg, env_cfgs)]  # env errors before any training
    for kind in AGENT_KINDS:  # the agents trained (or found in the cache) before any closed loop
        if any(kind in names for _, names, *_ in runs) and getattr(cfg.gains, f"{kind}_checkpoint") is None:
            agent_env = dataclasses.replace(cfg.agent_env, params=dict(cfg.env.params), friction=cfg.env.friction, trajectories=cfg.cgan_data.trajectories)
            path, _ = ensure_agent(to_absolute_path(cfg.cgan_cache), kind, agent_env, cfg.agent_ppo if kind == "ppo" else cfg.agent_sac,
                                   progress=cfg.progress, recurrent=cfg.agent_recurrent if kind == "rl2" else None)
            cfg.gains = dataclasses.replace(cfg.gains, **{f"{kind}_checkpoint": str(path)})
    needs_cgan = lambda name: CONTROLLERS[name].needs_cgan  # noqa: E731
    for env, names, *_ in runs:  # the controllers without a CGAN: their gains are checked before one is trained
        for name in names:
            if not needs_cgan(name):
                make_policy(name, env, cfg.gains, cfg.progress)
    cgan_envs = [env for env, names, *_ in runs if any(needs_cgan(name) for name in names)]
    if cgan_envs:  # the family checked (and the data made to follow the env) before a CGAN is trained
        path, cfg.cgan_data = cgan_for_envs(cgan_envs, cfg.cgan_data, cfg.cgan_model, cfg.cgan_train, to_absolute_path(cfg.cgan_cache), cfg.gains.cgan_checkpoint,
                                            cfg.cgan_data_follows_env, cfg.cgan_family, explicit, cfg.progress)
        cfg.gains = dataclasses.replace(cfg.gains, cgan_checkpoint=path)
    for env, names, *_ in runs:
        for name in names:
            if needs_cgan(name):
                make_policy(name, env, cfg.gains, cfg.progress)
    for env, names, engine, history in runs:
        for name in names:
            resolve_engine(engine, name, env, cfg.gains, history)
    return env_cfgs


def population_env_config(env_cfg: TrackingEnvConfig, pop: PopulationConfig) -> TrackingEnvConfig:
    """The population's plants; a plant that leaves the box is held and marked, and the others run on (on_divergence="hold")."""
    return dataclasses.replace(env_cfg, batch_size=pop.n_plants, uncertainty_pct=pop.uncertainty_pct, seed=pop.seed, backend=pop.backend,
                               on_divergence="hold")


def single_rides_along(cfg) -> bool:
    """The single run (one plant, nominal) rides in the population's batch as its plant 0 when both
    use the same physics: one closed loop per controller and simulation instead of two (the same
    numbers: the plants of a batch are independent, tested)."""
    env, pop = cfg.env, cfg.population
    return bool(pop.n_plants) and env.batch_size == 1 and env.uncertainty_pct == 0 and env.backend == pop.backend


def combined_env_config(env_cfg: TrackingEnvConfig, pop: PopulationConfig) -> TrackingEnvConfig:
    """Plant 0 the nominal plant of ``env_cfg``, plants 1..n the population's draw."""
    return dataclasses.replace(population_env_config(env_cfg, pop), batch_size=pop.n_plants + 1, nominal_first=True)


def simulation_jobs(cfg, env_cfgs: dict) -> list[dict]:
    """The closed-loop jobs (run_controllers' arguments): per simulation the single run and the
    population's, or one combined job when the single rides along (single_rides_along)."""
    pop = cfg.population
    if single_rides_along(cfg):
        names = list(dict.fromkeys([*cfg.controllers, *pop.controllers]))
        return [dict(names=names, env_cfg=combined_env_config(env_cfg, pop), tag=sim, log_every=cfg.log_every, replay_history=cfg.replay_history,
                     engine=cfg.engine, history_plants=slice(0, 1)) for sim, env_cfg in env_cfgs.items()]
    jobs = [dict(names=cfg.controllers, env_cfg=env_cfg, tag=sim, log_every=cfg.log_every, replay_history=cfg.replay_history, engine=cfg.engine)
            for sim, env_cfg in env_cfgs.items()]
    if pop.n_plants:
        jobs += [dict(names=pop.controllers, env_cfg=population_env_config(env_cfg, pop), tag=f"population_{sim}", log_every=POPULATION_LOG_EVERY,
                      engine=pop.engine, replay_history=False) for sim, env_cfg in env_cfgs.items()]
    return jobs


def _plants(values: dict, plants: slice) -> dict:
    return {m: v[plants] for m, v in values.items()}


def simulation_results(cfg, env_cfgs: dict, done: list[dict]) -> tuple[dict, dict]:
    """From the jobs' runs: per simulation the single run's {name: (log, values)} with its latent
    targets, and the population's per-plant values {name: values}."""
    n_sims, pop = len(env_cfgs), cfg.population
    singles, populations = {}, {}
    for i, (sim, env_cfg) in enumerate(env_cfgs.items()):
        if single_rides_along(cfg):
            runs = done[i]
            values, targets = adaptation_metrics(cfg, combined_env_config(env_cfg, pop), runs)
            singles[sim] = ({name: (log[0:1], _plants(values[name], slice(0, 1))) for name, (log, _) in runs.items() if name in cfg.controllers}, targets)
            populations[sim] = {name: _plants(values[name], slice(1, None)) for name in pop.controllers}
            continue
        values, targets = adaptation_metrics(cfg, env_cfg, done[i])
        singles[sim] = ({name: (log, values[name]) for name, (log, _) in done[i].items()}, targets)
        if pop.n_plants:
            populations[sim] = adaptation_metrics(cfg, population_env_config(env_cfg, pop), done[n_sims + i])[0]
    return singles, populations


def latent_targets(targets: LatentTargets, t_final: float) -> dict:
    """The best z of plant 0 (before and, with a payload step, after it) for F_z: label -> (z, (t0, t1))."""
    (z0, _), *after = targets.best
    if not after:
        return {"best z (true plant)": (z0[0], (0.0, t_final))}
    return {"best z before the payload": (z0[0], (0.0, targets.load_time)), "best z after": (after[0][0][0], (targets.load_time, t_final))}


def adaptation_rows(metrics: MetricsConfig) -> list[str]:
    """The table rows of the adaptation measures: eta, the RMS windows, the Gen(z) errors at ERROR_TIMES (alone, then over the best z's)."""
    return ["eta", *(f"rms_{t0:g}_{t1:g}" for t0, t1 in metrics.rms_windows), *(f"gen_err_{t:g}" for t in ERROR_TIMES),
            *(f"gen_err_ratio_{t:g}" for t in ERROR_TIMES), "settle_s", "bound_hit_frac"]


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
            if targets.load_time is not None:  # seconds until Gen(z) stays within 1.5x the loaded plant's best z's error
                values[name]["settle_s"] = latent_settle_time(runs[name][0], targets)
    return values, targets
