"""The paper's manipulator simulations: Table 4, Figs. F_Result_x / F_Result_u, z(t), and a population.

sim1: Table 2 plant, +25 % payload on link 2 at 22 s, no disturbance; sim2: disturbance eq5.2.
Controllers: RISE alone (Table 3 gains, beta = 0), RISE + the exact inverse dynamics of the
true plant (an oracle bound, not a controller), the RISE-NN baseline with adaptive beta,
RISE + the CGAN policy with z fixed at 0 (cgan_z0) or at the best z for each true plant
(cgan_best: what perfect adaptation could reach), and the paper's two adaptive controllers
(beta = 0): indirect (EKF -> adaptor -> z) and direct (Meta-RL: critic + continuous TD +
concurrent-learning replay -> adaptor -> z). Without gains.cgan_checkpoint the CGAN is trained
first (~2 min) and cached under cgan.cache; the indirect adaptor is trained (~20 s) and cached
beside it. Then the same simulations over population.n_plants random plants within
+-env.uncertainty_pct % (50; the analytic model, batched) give mean +- 95 % CI and the paired ratio to the baseline.

    python recipes/manipulator.py                                   # defaults
    python recipes/manipulator.py controllers=[rise,baseline] env.backend=torch
    python recipes/manipulator.py population.n_plants=50 env.uncertainty_pct=30
    python recipes/manipulator.py -m gains.rise.k=10,20,40          # a Hydra sweep

Outputs (in the Hydra run folder): table.md, metrics.json, F_Result_x_<sim>.png,
F_Result_u_<sim>.png (and *_zoom.png around the payload step), F_z_<sim>.png (z(t) of the
adaptive controllers beside the best z of the true plant), table_population.md,
log_<sim>_<controller>.pt (decimated logs, torch.load(weights_only=True)).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig

from metarl.agents.store import AgentsConfig
from metarl.analysis.metrics import MetricsConfig
from metarl.analysis.run_logging import LoggerConfig
from metarl.analysis.sweeps import explicit_fields, store_recipe
from metarl.benchmark.paper import PopulationConfig, RunConfig, check_paper_runs, simulation_jobs, simulation_results
from metarl.benchmark.paper_report import write_paper_report
from metarl.config_check import recipe_config
from metarl.envs import TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.envs.presets import arm_recipe_defaults, store_plant_presets
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_closed_loops
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANSourceConfig


@dataclass
class ManipulatorRecipe(WithPlugins):
    """Configuration of the manipulator recipe."""

    defaults: list = field(default_factory=arm_recipe_defaults)
    """Hydra's defaults list: the plant preset (plant=<name>: a standard arm of metarl/conf/plant; table2, the paper's,
    by default), sweeps (-m) through the joblib launcher (hydra/launcher=ray_cluster for a Ray cluster)"""
    env: TrackingEnvConfig = field(
        default_factory=lambda: TrackingEnvConfig(
            uncertainty_pct=50.0, backend="compiled", events=EventsConfig(load_time=22.0)
        )
    )
    """the plant family: the single run is its nominal plant (Table 2's values, the paper's run), the population's
    plants lie within +-uncertainty_pct %; the analytic model (compiled step; env.backend=mujoco: on MuJoCo); sim1's
    payload step at events.load_time (s) of events.load_frac"""
    gains: GainsConfig = field(default_factory=GainsConfig)
    """every controller's gains and the trained models they load"""
    controllers: list[str] = field(
        default_factory=lambda: [
            "rise",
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
    """controllers to run (rise, oracle, oracle_nod, baseline, cgan_z0, cgan_nominal, cgan_best, cgan_ideal, indirect,
    direct_paper, direct, direct_nominal; nominal_id (RISE + the nominal model's inverse dynamics), slotine_li,
    slotine_li_composite (RISE + adaptive control on the regressor); sac / ppo / rl2: the residual SAC and PPO agents
    of metarl.agents over nominal_id / the SAC's LSTM variant, trained and cached on first use)"""
    simulations: list[str] = field(default_factory=lambda: ["sim1", "sim2"])
    """simulations to run (sim1: payload step, sim2: disturbance eq5.2)"""
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    """weights of eq5.1 and the recovery tolerance"""
    population: PopulationConfig = field(default_factory=PopulationConfig)
    """the population study"""
    cgan: CGANSourceConfig = field(default_factory=CGANSourceConfig)
    """the CGAN trained and cached when gains.cgan_checkpoint is not given"""
    agents: AgentsConfig = field(default_factory=AgentsConfig)
    """the agents trained and cached when gains.<kind>_checkpoint is not given"""
    run: RunConfig = field(default_factory=RunConfig)
    """engine, workers, logs, progress"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """per-step scalars and figures (wandb offline by default)"""


store_plant_presets()
store_recipe("manipulator", ManipulatorRecipe)


def run(cfg: ManipulatorRecipe, out: Path, explicit: frozenset[str] = frozenset()) -> dict:
    """Check everything, run the simulations' closed loops side by side, write the tables and figures."""
    env_cfgs = check_paper_runs(cfg, explicit)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(gains=cfg.gains, metrics=cfg.metrics, progress=cfg.run.progress, out_dir=out)
    done = run_closed_loops([{**job, **common} for job in simulation_jobs(cfg, env_cfgs)], cfg.run.workers)
    return write_paper_report(cfg, out, env_cfgs, *simulation_results(cfg, env_cfgs, done))


@hydra.main(version_base=None, config_name="manipulator")
def main(cfg) -> None:
    hydra_cfg = HydraConfig.get()
    run(recipe_config(cfg), Path(hydra_cfg.runtime.output_dir), explicit_fields(hydra_cfg.overrides.task, "cgan.data"))


if __name__ == "__main__":
    main()
