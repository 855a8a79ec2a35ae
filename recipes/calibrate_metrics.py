"""Calibrate the weights Q, R1, R2 of eq5.1 once against the paper's Table 4.

Runs the baseline (RISE-NN, adaptive beta) in sim1 on the Table 2 plant with unit weights and
prints the scalars q, r1, r2 that make its IAE, CE and IAR equal the paper's 16.43, 30.55 and
49.25. Those numbers are the defaults in metarl/analysis/metrics.py (CALIBRATED_Q, _R1, _R2):

    python recipes/calibrate_metrics.py            # prints and writes calibration.json
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig

# the manipulator recipe's config: same plant, gains and simulation
from manipulator import ManipulatorRecipe  # noqa: F401  (registers the "manipulator" config)

from metarl.analysis.metrics import PAPER_TABLE_4, write_json
from metarl.benchmark.paper import single_env_config
from metarl.config_check import recipe_config
from metarl.loop.experiment import run_controller, simulation_env_config

log = logging.getLogger("calibrate")


@hydra.main(version_base=None, config_name="manipulator")
def main(cfg) -> None:
    cfg: ManipulatorRecipe = recipe_config(cfg)
    unit = dataclasses.replace(cfg.metrics, q=[1.0], r1=[1.0], r2=[1.0])
    env_cfg = simulation_env_config(
        "sim1", single_env_config(cfg.env), cfg.env.events.load_time, cfg.env.events.load_frac
    )
    _, values = run_controller("baseline", env_cfg, cfg.gains, unit, progress=cfg.run.progress)
    target = PAPER_TABLE_4["sim1"]["baseline"]
    weights = {w: target[m] / float(values[m][0]) for w, m in (("q", "IAE"), ("r1", "CE"), ("r2", "IAR"))}
    raw = {m: float(values[m][0]) for m in ("IAE", "CE", "IAR")}
    out = Path(HydraConfig.get().runtime.output_dir)
    write_json({"unit_weight_metrics": raw, "weights": weights, "target": target}, out / "calibration.json")
    log.info(
        "unit-weight metrics %s -> CALIBRATED_Q = %.6g, CALIBRATED_R1 = %.6g, CALIBRATED_R2 = %.6g",
        raw,
        weights["q"],
        weights["r1"],
        weights["r2"],
    )


if __name__ == "__main__":
    main()
