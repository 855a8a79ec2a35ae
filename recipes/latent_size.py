"""How large must the latent be? The l_z ablation: the manipulator recipe swept over l_z, collected into one table and
figure.

Step 1, the sweep (a Hydra multirun through the joblib launcher; each job trains and caches its CGAN, then runs the
population; on a Ray cluster add ``hydra/launcher=ray_cluster hydra.launcher.ray.init.address=<head>:6379``):

    python recipes/manipulator.py -m cgan.model.latent_dim=2,3,4,6,8 population.n_plants=50 hydra.launcher.n_jobs=1 \\
        'controllers=[oracle_nod,cgan_z0,cgan_ideal,indirect,direct]'
        'population.controllers=[oracle_nod,cgan_z0,cgan_ideal,indirect,direct]'

Step 2, this recipe on the sweep's folder:

    python recipes/latent_size.py sweep=multirun/<date>/<time>

Per l_z it reports, from each job's metrics.json (medians [95 % CI] over the population's plants that the oracle holds)
and its CGAN (the job's gains.cgan_checkpoint): the best-z error of the generator against the rank-l_z PCA bound on the
tuned (default) reference and on held-out random references (plants and references outside the training draw; the PCA
bound fitted per reference, on other plants); cgan_ideal's eta and recovery (sim1); direct's and indirect's eta (sim1,
sim2); the time until Gen(z) stays within 1.5x the loaded best's after the payload (settle_s, sim1). Outputs:
latent_size.md, latent_size.json, F_latent_size.png.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path

from metarl.analysis.latent_fit import latent_fit, latent_fit_held_out
from metarl.analysis.metrics import summarize_median, write_json
from metarl.analysis.plotting import plot_latent_size
from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.plugins import WithPlugins
from metarl.training.cgan import load_cgan, stored_data_config

log = logging.getLogger("latent_size")

ROWS = (
    ("sim1", "cgan_ideal", "eta"),
    ("sim1", "cgan_ideal", "recovery_s"),
    ("sim1", "direct", "eta"),
    ("sim2", "direct", "eta"),
    ("sim1", "indirect", "eta"),
    ("sim2", "indirect", "eta"),
    ("sim1", "direct", "settle_s"),
    ("sim1", "indirect", "settle_s"),
)


@dataclass
class LatentSizeRecipe(WithPlugins):
    """Configuration of the l_z study's collection."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list (the joblib launcher)"""
    sweep: str = ""
    """the multirun folder of the manipulator recipe swept over cgan.model.latent_dim"""
    held_out: int = 300
    """held-out plants per reference kind for the best-z fit"""
    pca_fit: int = 3000
    """samples (other seeds) the PCA bound is fitted on"""
    references: int = 5
    """held-out references (each with held_out / references plants, its own PCA bound)"""


store_recipe("latent_size", LatentSizeRecipe)


def job_rows(run_dir: Path, held_out: int, pca_fit: int, references: int) -> tuple[int, dict]:
    """(l_z, {row: {median, lo, hi, n}}) of one finished job of the sweep."""
    metrics = json.loads((run_dir / "metrics.json").read_text())
    cfg = metrics["config"]
    lz = int(cfg["cgan"]["model"]["latent_dim"])
    population = metrics.get("population") or {}
    held = population.get("median_held") or {}
    if not held:
        raise ValueError(
            f"{run_dir}: the job ran no population with oracle_nod (population.n_plants > 0 and oracle_nod among its "
            "controllers)"
        )
    rows = {}
    for sim, name, metric in ROWS:
        cell = held.get(f"{sim}/{name}", {}).get(metric)
        if cell is not None:
            rows[f"{sim}/{name}/{metric}"] = cell
    cgan, meta = load_cgan(cfg["gains"]["cgan_checkpoint"])
    data_cfg = stored_data_config(meta)
    for kind, fit in (
        ("tuned", latent_fit(cgan, data_cfg, held_out, pca_fit)),
        ("held_out", latent_fit_held_out(cgan, data_cfg, references, held_out // references, pca_fit // references)),
    ):
        rows[f"best_z_error/{kind}"] = summarize_median(fit["generator"])
        rows[f"pca_bound/{kind}"] = summarize_median(fit["pca"])
    rows["held"] = {
        "median": float(population["held"]["sim1"][0]),
        "lo": math.nan,
        "hi": math.nan,
        "n": population["held"]["sim1"][1],
    }
    return lz, rows


def markdown(study: dict) -> str:
    names = sorted({k for rows in study.values() for k in rows})
    lines = [
        "# How large the latent must be (medians [95 % CI] over the plants the oracle holds)",
        "",
        "| row | " + " | ".join(f"l_z = {lz}" for lz in sorted(study)) + " |",
        "|---|" + "---|" * len(study),
    ]
    for name in names:
        cells = []
        for lz in sorted(study):
            c = study[lz].get(name)
            cells.append(
                "–"
                if c is None
                else f"{c['median']:.3g}" + ("" if not math.isfinite(c["lo"]) else f" [{c['lo']:.3g}, {c['hi']:.3g}]")
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def check(cfg: LatentSizeRecipe) -> list[Path]:
    """The sweep's finished jobs, after every check."""
    for name in ("held_out", "pca_fit", "references"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.held_out < cfg.references:
        raise ValueError(
            f"held_out ({cfg.held_out}) must be at least references ({cfg.references}): each reference gets held_out / "
            "references plants"
        )
    sweep = Path(to_absolute_path(cfg.sweep)) if cfg.sweep else None
    if sweep is None or not sweep.is_dir():
        raise FileNotFoundError(f"sweep= must name the manipulator recipe's multirun folder, got {cfg.sweep!r}")
    jobs = sorted(p.parent for p in sweep.glob("*/metrics.json"))
    if not jobs:
        raise FileNotFoundError(f"no finished job (a metrics.json) under {sweep}")
    return jobs


@hydra.main(version_base=None, config_name="latent_size")
def main(cfg) -> None:
    cfg: LatentSizeRecipe = recipe_config(cfg)
    jobs = check(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    study = dict(job_rows(job, cfg.held_out, cfg.pca_fit, cfg.references) for job in jobs)
    text = markdown(study)
    (out / "latent_size.md").write_text(text)
    write_json({str(lz): rows for lz, rows in study.items()}, out / "latent_size.json")
    plot_latent_size(study, out / "F_latent_size.png")
    log.info("results in %s\n%s", out, text)


if __name__ == "__main__":
    main()
