"""The paper's manipulator simulations: Table 4, Figs. F_Result_x / F_Result_u, z(t), and a population.

sim1: Table 2 plant, +25 % payload on link 2 at 22 s, no disturbance; sim2: disturbance eq5.2.
Controllers: RISE alone (Table 3 gains, beta = 0), RISE + the exact inverse dynamics of the
true plant (an oracle bound, not a controller), the RISE-NN baseline with adaptive beta,
RISE + the CGAN policy with z fixed at 0 (cgan_z0) or at the best z for each true plant
(cgan_best: what perfect adaptation could reach), and the paper's two adaptive controllers
(beta = 0): indirect (EKF -> adaptor -> z) and direct (Meta-RL: critic + continuous TD +
concurrent-learning replay -> adaptor -> z). Without gains.cgan_checkpoint the CGAN is trained
first (~2 min) and cached under cgan_cache; the indirect adaptor is trained (~20 s) and cached
beside it. Then the same simulations over population.n_plants random plants within +-50 %
(the analytic model, batched) give mean +- 95 % CI and the paired ratio to the baseline.

    python recipes/manipulator.py                                   # defaults
    python recipes/manipulator.py controllers=[rise,baseline] env.backend=torch
    python recipes/manipulator.py env.uncertainty_pct=50 env.batch_size=20 env.backend=torch
    python recipes/manipulator.py -m gains.rise.k=10,20,40          # a Hydra sweep

Outputs (in the Hydra run folder): table.md, metrics.json, F_Result_x_<sim>.png,
F_Result_u_<sim>.png (and *_zoom.png around the payload step), F_z_<sim>.png (z(t) of the
adaptive controllers beside the best z of the true plant), table_population.md,
log_<sim>_<controller>.pt (decimated logs, torch.load(weights_only=True)).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import OmegaConf

from metarl.agents.networks import RecurrentConfig
from metarl.agents.residual_env import ResidualEnvConfig
from metarl.agents.sac import SACConfig
from metarl.agents.store import ensure_agent
from metarl.analysis.adaptation_metrics import ERROR_TIMES, LatentTargets, generator_errors, latent_settle_time
from metarl.analysis.metrics import PAPER_TABLE_4, MetricsConfig, adaptation_efficiency, markdown_table, median_table, summarize, summarize_median, write_json
from metarl.analysis.plotting import plot_controls, plot_latent, plot_tracking
from metarl.analysis.run_logging import LoggerConfig, log_run
from metarl.analysis.sweeps import config_record, explicit_fields, store_recipe
from metarl.benchmark.leaderboard import HOLD_TOL  # rad: the oracle holds a plant when its RMS x-tilde over the last RMS window is at most this
from metarl.data.family import FAMILY_MODES
from metarl.data.steady_state import SteadyStateDataConfig
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.presets import arm_recipe_defaults, store_plant_presets
from metarl.loop.controllers import CONTROLLERS, ControllersConfig, adaptive_controllers, cgan_controllers, make_policy, same_without_disturbance, tunable_parameters
from metarl.loop.experiment import DIVERGED, SIMULATIONS, run_jobs, save_log, simulation_env_config, validate_names
from metarl.loop.fused import resolve_engine
from metarl.modules.cgan import CGANConfig
from metarl.training.cgan import CGANTrainConfig, cgan_for_envs, load_cgan

log = logging.getLogger("manipulator")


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
    controllers: list[str] = field(default_factory=lambda: ["oracle", "oracle_nod", "baseline", "cgan_z0", "cgan_best", "indirect", "direct_paper", "direct"])
    """controllers of the population study (any of the recipe's; eta needs cgan_z0 and oracle_nod)"""
    engine: str = "auto"
    """modules (the TorchRL module chain of torch modules), compiled (the same chain, its laws compiled), fused (metarl.loop.fused: the direct controller compiled whole, torch backend) or auto (fused where it applies, else each law compiled where its compiled form wins: below 128 plants, the EKF with an analytic Jacobian at every size); the same numbers; when the single run rides along, the recipe's engine applies"""


@dataclass
class ManipulatorRecipe:
    """Configuration of the manipulator recipe."""

    defaults: list = field(default_factory=arm_recipe_defaults)
    """Hydra's defaults list: the plant preset (plant=<name>: a standard arm of metarl/conf/plant; table2, the paper's, by default), sweeps (-m) through the joblib launcher (hydra/launcher=ray_cluster for a Ray cluster)"""
    env: TrackingEnvConfig = field(default_factory=lambda: TrackingEnvConfig(uncertainty_pct=0.0, backend="compiled"))
    """plants: by default one plant with Table 2's values (the paper's single run) on the analytic model (compiled step), riding in the population's batch (env.backend=mujoco: on MuJoCo, run apart)"""
    gains: ControllersConfig = field(default_factory=ControllersConfig)
    """controller gains"""
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    """weights of eq5.1 and the recovery tolerance"""
    controllers: list[str] = field(default_factory=lambda: ["rise", "oracle", "oracle_nod", "baseline", "cgan_z0", "cgan_best", "indirect", "direct_paper", "direct"])
    """controllers to run (rise, oracle, oracle_nod, baseline, cgan_z0, cgan_nominal, cgan_best, cgan_ideal, indirect, direct_paper, direct, direct_nominal; sac / rl2: the residual SAC agent of metarl.agents / its LSTM variant, trained and cached on first use)"""
    population: PopulationConfig = field(default_factory=PopulationConfig)
    """the population study"""
    cgan_data: SteadyStateDataConfig = field(default_factory=lambda: SteadyStateDataConfig(n_samples=40000))
    """data of the CGAN trained when gains.cgan_checkpoint is not given"""
    cgan_model: CGANConfig = field(default_factory=CGANConfig)
    """sizes of that CGAN"""
    cgan_train: CGANTrainConfig = field(default_factory=CGANTrainConfig)
    """its optimisation"""
    cgan_cache: str = "checkpoints"
    """folder (relative to where the recipe is started) caching trained CGANs by a hash of their settings"""
    agent_env: ResidualEnvConfig = field(default_factory=lambda: ResidualEnvConfig(batch_size=64))
    """training env of the sac controller's agent when gains.sac_checkpoint is not given (recipes/train_agent.py's; its plants
    follow env.params and env.friction, its references cgan_data.trajectories)"""
    agent_sac: SACConfig = field(default_factory=SACConfig)
    """that agent's SAC settings (trained once, cached in cgan_cache by a hash of its settings); also the rl2 agent's"""
    agent_recurrent: RecurrentConfig = field(default_factory=RecurrentConfig)
    """the rl2 controller's recurrence (its LSTMs, its training slices)"""
    cgan_data_follows_env: bool = True
    """the CGAN's data follows the env's nominal plant, friction and reference (metarl.data.family.covering_data) in every cgan_data field not set on the command line"""
    cgan_family: str = "error"
    """when the env's plants or reference lie outside the family the CGAN's data was drawn from (metarl.data.family): error (before any work) or warn"""
    simulations: list[str] = field(default_factory=lambda: ["sim1", "sim2"])
    """simulations to run (sim1: payload step, sim2: disturbance eq5.2)"""
    load_time: float = 22.0
    """time of sim1's payload step (s)"""
    load_frac: float = 0.25
    """size of sim1's payload step (fraction of m2)"""
    log_every: int = 10
    """keep every n-th control period in the logs and figures (metrics use every period)"""
    workers: int = 2
    """simulations run side by side in this many processes (1 = one after the other; same numbers)"""
    engine: str = "auto"
    """closed loop of the single runs: modules, compiled, fused or auto (as population.engine; auto runs the module chain where a replay history is kept)"""
    replay_history: bool = True
    """save what the direct controller's replay was offered and held (replay_<sim>_direct_paper.pt, for notebooks/replay_buffer_analysis.ipynb)"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """per-step scalars and figures (wandb offline by default)"""
    progress: bool = True
    """show a progress bar"""


store_plant_presets()
store_recipe("manipulator", ManipulatorRecipe)

METRICS = ["IAE", "CE", "IAR", "J_p", "recovery_s"]
POPULATION_LOG_EVERY = 100  # control periods between the population's logged entries (z(t) for the Gen(z) errors)


def check(cfg: ManipulatorRecipe, explicit: frozenset[str] = frozenset()) -> dict:
    """Validate everything before simulating: names, gains, env configs, controller chains
    (training and caching the CGAN first if a cgan_* controller needs one). ``explicit``: the cgan_data
    fields set on the command line (kept when the data follow the env)."""
    validate_names(cfg.controllers, CONTROLLERS, "controllers")
    pop = cfg.population
    if pop.n_plants < 0 or not 0 <= pop.uncertainty_pct < 100:
        raise ValueError(f"population needs n_plants >= 0 and 0 <= uncertainty_pct < 100, got {pop}")
    if pop.n_plants:
        validate_names(pop.controllers, CONTROLLERS, "population controllers")
    validate_names(cfg.simulations, SIMULATIONS, "simulations")
    validate_names([cfg.cgan_family], FAMILY_MODES, "cgan_family")
    if cfg.log_every < 1 or cfg.workers < 1:
        raise ValueError(f"log_every and workers must be >= 1, got {cfg.log_every}, {cfg.workers}")
    cfg.logger.check_rate(cfg.log_every)
    env_cfgs = {sim: simulation_env_config(sim, cfg.env, cfg.load_time, cfg.load_frac) for sim in cfg.simulations}
    runs = [(TrackingEnv(job["env_cfg"]), job["names"], job["engine"], job["replay_history"]) for job in simulation_jobs(cfg, env_cfgs)]  # env errors before any training
    for kind in ("sac", "rl2"):  # the agents trained (or found in the cache) before any closed loop
        if any(kind in names for _, names, *_ in runs) and getattr(cfg.gains, f"{kind}_checkpoint") is None:
            agent_env = dataclasses.replace(cfg.agent_env, params=dict(cfg.env.params), friction=cfg.env.friction, trajectories=cfg.cgan_data.trajectories)
            path, _ = ensure_agent(to_absolute_path(cfg.cgan_cache), kind, agent_env, cfg.agent_sac, progress=cfg.progress,
                                   recurrent=cfg.agent_recurrent if kind == "rl2" else None)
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


def single_rides_along(cfg: ManipulatorRecipe) -> bool:
    """The single run (one plant, nominal) rides in the population's batch as its plant 0 when both
    use the same physics: one closed loop per controller and simulation instead of two (the same
    numbers: the plants of a batch are independent, tested)."""
    env, pop = cfg.env, cfg.population
    return bool(pop.n_plants) and env.batch_size == 1 and env.uncertainty_pct == 0 and env.backend == pop.backend


def combined_env_config(env_cfg: TrackingEnvConfig, pop: PopulationConfig) -> TrackingEnvConfig:
    """Plant 0 the nominal plant of ``env_cfg``, plants 1..n the population's draw."""
    return dataclasses.replace(population_env_config(env_cfg, pop), batch_size=pop.n_plants + 1, nominal_first=True)


def simulation_jobs(cfg: ManipulatorRecipe, env_cfgs: dict) -> list[dict]:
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


RUN_COST = {"indirect": 3.0, "direct_paper": 1.3, "direct": 1.3, "direct_nominal": 1.3, "cgan_best": 1.2, "rise": 0.5}  # a closed loop's cost relative to the oracle's (measured, B = 21): the slow ones start first


def run_closed_loops(jobs: list[dict], workers: int) -> list[dict]:
    """run_controllers for every job, one closed loop (controller) per task so that ``workers``
    processes share the work evenly (the slowest first); a controller whose loop equals another's
    exactly under the job's env (same_without_disturbance) is not run twice."""
    tasks, copies = [], []
    for i, job in enumerate(jobs):
        no_d = not job["env_cfg"].events.disturbance
        for name in job["names"]:
            same = same_without_disturbance().get(name)
            if no_d and same in job["names"]:
                copies.append((i, name, same))
            else:
                tasks.append((i, name))
    tasks.sort(key=lambda task: -RUN_COST.get(task[1], 1.0))
    done = [{} for _ in jobs]
    for (i, name), runs in zip(tasks, run_jobs([{**jobs[i], "names": [name]} for i, name in tasks], workers)):
        done[i].update(runs)
    for i, name, same in copies:
        done[i][name] = done[i][same]
    return [{name: done[i][name] for name in job["names"]} for i, job in enumerate(jobs)]


def _plants(values: dict, plants: slice) -> dict:
    return {m: v[plants] for m, v in values.items()}


def simulation_results(cfg: ManipulatorRecipe, env_cfgs: dict, done: list[dict]) -> tuple[dict, dict]:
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


def adaptation_metrics(cfg: ManipulatorRecipe, env_cfg: TrackingEnvConfig, runs: dict) -> tuple[dict, LatentTargets | None]:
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


def population_results(metrics: MetricsConfig, values_per_sim: dict) -> tuple[dict, dict]:
    """Mean +- 95 % CI and median [95 % CI] over random plants, and each controller's paired per-plant ratio to the baseline."""
    import torch

    results, ratios, raw, medians, diverged, held_medians, held_count = {}, {}, {}, {}, {}, {}, {}
    for sim, values in values_per_sim.items():
        held = oracle_holds(metrics, values_per_sim, sim)
        for name, vals in values.items():
            results[f"{sim}/{name}"] = {m: summarize(v[~torch.isnan(v)]) for m, v in vals.items() if m != DIVERGED}
            medians[f"{sim}/{name}"] = {m: summarize_median(v) for m, v in vals.items() if m != DIVERGED}
            if held is not None:
                held_medians[f"{sim}/{name}"] = {m: summarize_median(v[held]) for m, v in vals.items() if m != DIVERGED}
                held_count[sim] = (int(held.sum()), held.numel())
            raw[f"{sim}/{name}"] = {m: v.tolist() for m, v in vals.items()}
            t = vals.get(DIVERGED)
            if t is not None and bool(torch.isfinite(t).any()):
                plants = torch.isfinite(t).nonzero().flatten().tolist()
                diverged[f"{sim}/{name}"] = {"count": len(plants), "of": t.numel(), "plants": plants, "t": [float(t[i]) for i in plants]}
        if "baseline" in values:
            for name, vals in values.items():  # over the plants both kept in the box
                both = ~(torch.isnan(vals["J_p"]) | torch.isnan(values["baseline"]["J_p"]))
                ratios[f"{sim}/{name}"] = {m: summarize((vals[m] / values["baseline"][m])[both]) for m in ("IAE", "CE", "IAR", "J_p")}
                below = (vals["J_p"] < values["baseline"]["J_p"])[both].to(torch.float64)
                ratios[f"{sim}/{name}"]["J_p below baseline"] = {"mean": float(below.mean()) if below.numel() else math.nan}
    return {"summary": results, "median": medians, "ratio_to_baseline": ratios, "per_plant": raw, "diverged": diverged, "median_held": held_medians,
            "held": held_count}, results




def oracle_holds(metrics: MetricsConfig, values_per_sim: dict, sim: str):
    """(B,) bool: the plants on which the oracle (RISE with the true plant's inverse dynamics and d) holds x near x_d, RMS
    x-tilde <= HOLD_TOL over the last of metrics.rms_windows: the simulation's own ``oracle`` if it ran, else sim1's
    oracle_nod (equal to the oracle when d = 0; the plants are the same in every simulation); None without either.
    Where even the exact feedforward cannot hold a plant, every controller's eta there measures RISE failing, not the adaptation."""
    if not metrics.rms_windows:
        return None
    t0, t1 = metrics.rms_windows[-1]
    key = f"rms_{t0:g}_{t1:g}"
    for source in (values_per_sim[sim].get("oracle"), values_per_sim.get("sim1", {}).get("oracle_nod")):
        if source is not None and key in source:
            return source[key] <= HOLD_TOL
    return None


def divergence_text(diverged: dict, n_plants: int) -> str:
    """The population table's account of the plants that left the box: how many and which, per simulation and controller."""
    if not diverged:
        return f"\nEvery plant stayed in the box under every controller (statistics over all {n_plants}).\n"
    rows = [f"| {col} | {d['count']} of {d['of']} | " + ", ".join(f"{p} ({t:.2f} s)" for p, t in zip(d["plants"], d["t"])) + " |"
            for col, d in diverged.items()]
    return ("\n## Plants that left the box\n\nHeld at rest from then on and left out of that controller's statistics (the others' are over "
            "the rest; eta and the paired ratios are NaN for them).\n\n| simulation/controller | diverged | plant (time) |\n|---|---|---|\n"
            + "\n".join(rows) + "\n")


def run(cfg: ManipulatorRecipe, out: Path, explicit: frozenset[str] = frozenset()) -> dict:
    env_cfgs = check(cfg, explicit)
    out.mkdir(parents=True, exist_ok=True)
    results, raw = {}, {}
    common = dict(controllers=cfg.gains, metrics=cfg.metrics, progress=cfg.progress, out_dir=out)
    done = run_closed_loops([{**job, **common} for job in simulation_jobs(cfg, env_cfgs)], cfg.workers)
    singles, pop_values = simulation_results(cfg, env_cfgs, done)
    all_logs = {}
    for sim, env_cfg in env_cfgs.items():
        logs = {}
        runs, targets = singles[sim]
        for name, (trajectory, values) in runs.items():
            logs[name] = all_logs[f"{sim}/{name}"] = trajectory
            results[f"{sim}/{name}"] = {m: summarize(v) for m, v in values.items() if m != DIVERGED}
            raw[f"{sim}/{name}"] = {m: v.tolist() for m, v in values.items()}
            save_log(trajectory, out / f"log_{sim}_{name}.pt", cfg.log_every)
        events = {"payload": cfg.load_time} if env_cfg.events.load_time is not None else {}
        title = f"{sim}: " + ("+%d %% payload at %g s" % (round(100 * cfg.load_frac), cfg.load_time) if events else "disturbance eq5.2")
        plot_tracking(logs, out / f"F_Result_x_{sim}.png", title=title, events=events)
        plot_controls(logs, out / f"F_Result_u_{sim}.png", title=title, events=events)
        if any(name in adaptive_controllers() for name in logs):
            plot_latent({n: lg for n, lg in logs.items() if n in adaptive_controllers()}, out / f"F_z_{sim}.png", title=f"{title}: the latent z(t)", events=events,
                        targets=latent_targets(targets, env_cfg.t_final))
        if events:  # a close look at the recovery after the payload
            window = (cfg.load_time - 2.0, min(cfg.load_time + 4.0, env_cfg.t_final))
            plot_tracking(logs, out / f"F_Result_x_{sim}_zoom.png", title=title, events=events, window=window)
            plot_controls(logs, out / f"F_Result_u_{sim}_zoom.png", title=title, events=events, window=window)
    any_env = TrackingEnv(next(iter(env_cfgs.values())))
    n_p = {name: float(tunable_parameters(name, any_env, cfg.gains)) for name in cfg.controllers}
    for col in results:
        results[col]["N_p"] = {"mean": n_p[col.split("/")[1]]}
    table = markdown_table(results, METRICS + adaptation_rows(cfg.metrics) + ["N_p"])
    ratios = {}
    for col, res in results.items():
        sim = col.split("/")[0]
        base = results.get(f"{sim}/baseline")
        if base is not None:
            ratios[col] = {m: {"mean": res[m]["mean"] / base[m]["mean"]} for m in ("IAE", "CE", "IAR", "J_p")}
    paper = {f"{sim}/{name}": {m: {"mean": v} for m, v in vals.items()} for sim, cols in PAPER_TABLE_4.items() for name, vals in cols.items()}
    priors = {name: CONTROLLERS[name].prior(cfg.gains) for name in dict.fromkeys([*cfg.controllers, *cfg.population.controllers]) if CONTROLLERS[name].prior}
    text = "# Manipulator: performance (eq5.1)\n\n" + table
    if priors:
        text += "\nThe adaptive controllers start from: " + "; ".join(f"{name} {p}" for name, p in priors.items()) + ".\n"
        log.info("priors: %s", priors)
    if ratios:
        text += "\n## Ratio to the baseline\n\n" + markdown_table(ratios, ["IAE", "CE", "IAR", "J_p"], digits=3)
    text += "\n## The paper's Table 4\n\n" + markdown_table(paper, ["IAE", "CE", "IAR", "J_p"])
    population = None
    if cfg.population.n_plants:
        population, pop_results = population_results(cfg.metrics, pop_values)
        pop = cfg.population
        pop_text = (f"# Population: {pop.n_plants} random plants within +-{pop.uncertainty_pct:g} % (seed {pop.seed}, {pop.backend} backend)\n\n"
                    "Median [95 % CI of the median, distribution-free] over the plants (eta: over the plants where the oracle_nod beats cgan_z0).\n\n"
                    + median_table(population["median"], METRICS + adaptation_rows(cfg.metrics))
                    + "\n## Mean +- 95 % CI (Student t) over the plants\n\n" + markdown_table(pop_results, METRICS + adaptation_rows(cfg.metrics)))
        if population["held"]:
            t0, t1 = cfg.metrics.rms_windows[-1]
            counts = ", ".join(f"{sim} {n} of {of}" for sim, (n, of) in population["held"].items())
            pop_text += (f"\n## Over the plants the oracle holds\n\nMedian [95 % CI] over the plants where oracle_nod keeps RMS x̃ ≤ {HOLD_TOL} rad over "
                         f"[{t0:g}, {t1:g}] s ({counts}): the headline of adaptation (elsewhere RISE itself fails).\n\n"
                         + median_table(population["median_held"], METRICS + adaptation_rows(cfg.metrics)))
        pop_text += divergence_text(population["diverged"], pop.n_plants)
        if population["ratio_to_baseline"]:
            pop_text += ("\n## Paired ratio to the baseline (per plant, then mean +- 95 % CI)\n\n"
                         + markdown_table(population["ratio_to_baseline"], ["IAE", "CE", "IAR", "J_p", "J_p below baseline"], digits=3))
        (out / "table_population.md").write_text(pop_text)
        text += "\n" + pop_text.replace("# Population", "## Population", 1).replace("\n## Paired", "\n### Paired")
    (out / "table.md").write_text(text)
    config = config_record(cfg)
    write_json({"config": config, "summary": results, "per_plant": raw, "population": population}, out / "metrics.json")
    log_run(cfg.logger, out, "manipulator", config, all_logs, cfg.log_every, any_env.dt, sorted(out.glob("F_*.png")), results)
    log.info("results in %s\n%s", out, text)
    return results


@hydra.main(version_base=None, config_name="manipulator")
def main(cfg) -> None:
    hydra_cfg = HydraConfig.get()
    run(OmegaConf.to_object(cfg), Path(hydra_cfg.runtime.output_dir), explicit_fields(hydra_cfg.overrides.task, "cgan_data"))


if __name__ == "__main__":
    main()
