"""The benchmark: controllers x scenarios x plants, a leaderboard and its figures (metarl.benchmark).

    python recipes/benchmark.py          # the paper's controllers, every scenario, 50 plants
    python recipes/benchmark.py scenarios=[paper_sim1,sensor_noise] n_plants=200 launcher=ray
    python recipes/benchmark.py controllers=[oracle,oracle_nod,cgan_z0,my_controller]   # a controller of your own

The rows land in ``out`` (a fixed folder, so that the same command started again after a kill resumes: only the jobs
without a row file run): ``rows/*.json`` (one per job), ``rows.csv`` (every row; pandas.read_csv reads it),
``leaderboard.md`` / ``leaderboard.json``, ``F_eta.png`` (eta per controller and scenario) and ``F_iae_cdf.png``;
``targets/`` caches the best latents the Gen(z) errors are measured against (one search per scenario and batch).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import hydra
from hydra.utils import to_absolute_path

from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.benchmark import StudyConfig, plan_study, run_study, write_results
from metarl.config_check import recipe_config

log = logging.getLogger("benchmark")


@dataclass
class BenchmarkRecipe(StudyConfig):
    """Configuration of the benchmark recipe (the study's fields; see metarl.benchmark.StudyConfig)."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list (the joblib launcher for -m sweeps)"""


store_recipe("benchmark", BenchmarkRecipe)


@hydra.main(version_base=None, config_name="benchmark")
def main(cfg) -> None:
    cfg: BenchmarkRecipe = recipe_config(cfg)
    jobs, descriptions, out = plan_study(cfg, to_absolute_path)
    rows = run_study(jobs, out, cfg.workers, cfg.launcher, cfg.ray_address, cfg.progress)
    text = write_results(rows, out, descriptions)
    log.info("results in %s\n%s", out, text)


if __name__ == "__main__":
    main()
