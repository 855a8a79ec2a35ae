"""The generator trained for adaptation: the CGAN's generator fine-tuned through the tracking law's closed loop.

    python recipes/meta_generator.py          # the benchmark's Table 2 CGAN, the default tracking law
    python recipes/meta_generator.py cgan_checkpoint=checkpoints/cgan_ecfcff51b5d6.pt meta.steps=50

Trains (or finds, cached beside the CGAN and keyed by its settings: metarl.training.meta_generator) the generator that
``gains.direct.generator=meta`` runs, and compares it with the CGAN's: the best-z error on the paper's reference and off
it, and the conditioning of the tracking law's regressor (metarl.analysis.generator_quality). Outputs in the run folder:
F_meta_learning_curve.png and meta_generator.json.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path

from metarl.analysis.generator_quality import generator_quality
from metarl.analysis.metrics import write_json
from metarl.analysis.plotting import plot_meta_learning_curve
from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.benchmark.scenarios import load_scenario, scenario_env_config, scenario_names
from metarl.config_check import recipe_config
from metarl.envs import TrackingEnv
from metarl.modules.latent_window import LatentAdaptationConfig
from metarl.modules.meta_generator_config import MetaGeneratorConfig
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANSourceConfig, cgan_for_envs, load_cgan, stored_data_config
from metarl.training.meta_generator import ensure_meta_generator

log = logging.getLogger("meta_generator")


@dataclass
class MetaGeneratorRecipe(WithPlugins):
    """Configuration of the meta-trained generator's recipe."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list (the joblib launcher for -m sweeps)"""
    cgan_checkpoint: str | None = None
    """the CGAN to fine-tune; None: the benchmark's CGAN of the Table 2 arm (trained and cached as python
    recipes/benchmark.py does)"""
    cgan: CGANSourceConfig = field(default_factory=CGANSourceConfig)
    """that CGAN's settings when cgan_checkpoint is None"""
    direct: LatentAdaptationConfig = field(default_factory=lambda: LatentAdaptationConfig(law="tracking"))
    """the tracking law the generator is trained through (its gain, scaling, leakage, dead zone, start)"""
    meta: MetaGeneratorConfig = field(default_factory=MetaGeneratorConfig)
    """the training"""
    quality_plants: int = 200
    """plants of the comparison (a seed of its own)"""
    quality_references: int = 5
    """references within the CGAN's ranges the plants are split over, off the paper's reference"""
    progress: bool = True
    """show a progress bar"""


store_recipe("meta_generator", MetaGeneratorRecipe)


def benchmark_cgan(source: CGANSourceConfig, progress: bool) -> str:
    """The CGAN the benchmark trains for the Table 2 arm: one covering every Table 2 scenario's plants and
    references."""
    scenarios = [load_scenario(name) for name in scenario_names()]
    envs = [
        TrackingEnv(scenario_env_config(s, 2, 1, source.data.trajectories)) for s in scenarios if s.plant == "table2"
    ]
    source = dataclasses.replace(source, cache=to_absolute_path(source.cache), follows_env=True)
    path, _ = cgan_for_envs(envs, source, None, explicit=frozenset({"trajectories"}), progress=progress)
    return path


@hydra.main(version_base=None, config_name="meta_generator")
def main(cfg) -> None:
    cfg: MetaGeneratorRecipe = recipe_config(cfg)
    if cfg.quality_plants < cfg.quality_references or cfg.quality_references < 1:
        raise ValueError(
            f"quality_plants must be >= quality_references >= 1, got {cfg.quality_plants}, {cfg.quality_references}"
        )
    out = Path(HydraConfig.get().runtime.output_dir)
    path = to_absolute_path(cfg.cgan_checkpoint) if cfg.cgan_checkpoint else benchmark_cgan(cfg.cgan, cfg.progress)
    cgan, meta = load_cgan(path)
    data_cfg = stored_data_config(meta)
    law = dataclasses.replace(cfg.direct, law="tracking")
    tuned_path = ensure_meta_generator(path, data_cfg, law, cfg.meta, cfg.progress)
    tuned, _ = load_cgan(tuned_path)
    curve = {k: v.tolist() for k, v in torch.load(tuned_path, weights_only=True)["history"].items()}
    plot_meta_learning_curve(curve, out / "F_meta_learning_curve.png")
    quality = {
        name: generator_quality(g, data_cfg, cfg.quality_plants, cfg.quality_references, seed=2000)
        for name, g in (("cgan", cgan), ("meta", tuned))
    }
    report = {
        "cgan": str(path),
        "meta": str(tuned_path),
        "seconds": curve["seconds"],
        "validation_iae": {"cgan": curve["reference_val_iae"], "meta": curve["best_val_iae"]},
        "quality": quality,
    }
    write_json(report, out / "meta_generator.json")
    log.info("meta-trained generator %s\n%s", tuned_path, report)


if __name__ == "__main__":
    main()
