"""Does the latent really encode the uncertainty? The best-z fit on held-out plants per l_z.

For each latent size l_z, a CGAN is trained on D2 (as recipes/train_cgan.py does). On plants held
out of training, on the paper's default trajectory, the best z (generator fixed) reproduces the
true C_uss; the relative coefficient error |C-hat - C| / |C| is set beside the best rank-l_z
affine (PCA) reconstruction of the same held-out set (fitted on other samples of the default
trajectory), and the mean discriminator output on held-out real and on generated samples.

    python recipes/cgan_latent_study.py                      # l_z = 1, 2, 3, 4
    python recipes/cgan_latent_study.py 'latent_dims=[2]' train.steps=3000

Outputs: latent_study.md, latent_study.json, F_latent_study.png (error distributions).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig

from metarl.analysis.latent_fit import latent_fit
from metarl.analysis.metrics import write_json
from metarl.analysis.plotting import plot_latent_study
from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.data.steady_state import SteadyStateDataConfig, check_data_plant, dataset_hash, make_steady_state_data
from metarl.modules.cgan import CGANConfig
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan

log = logging.getLogger("latent_study")


@dataclass
class LatentStudyRecipe(WithPlugins):
    """Configuration of the latent study."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list: sweeps (-m) run through the joblib launcher (hydra/launcher=ray_cluster for a Ray
    cluster)"""
    data: SteadyStateDataConfig = field(default_factory=lambda: SteadyStateDataConfig(n_samples=40000))
    """training data (D1/D2)"""
    cgan: CGANConfig = field(default_factory=CGANConfig)
    """network sizes (latent_dim is set per study entry)"""
    train: CGANTrainConfig = field(default_factory=CGANTrainConfig)
    """optimisation"""
    latent_dims: list[int] = field(default_factory=lambda: [1, 2, 3, 4])
    """latent sizes l_z to study"""
    held_out: int = 500
    """held-out plants on the default trajectory"""
    pca_fit: int = 4000
    """samples of the default trajectory (other seeds) the PCA bound is fitted on"""
    progress: bool = True
    """show progress bars"""


store_recipe("cgan_latent_study", LatentStudyRecipe)


def check(cfg: LatentStudyRecipe) -> None:
    """Everything checked before the data are made."""
    if not cfg.latent_dims or min(cfg.latent_dims) < 1 or len(set(cfg.latent_dims)) != len(cfg.latent_dims):
        raise ValueError(f"latent_dims must be a non-empty list of distinct sizes >= 1, got {cfg.latent_dims}")
    if cfg.held_out < 1 or cfg.pca_fit < 1:
        raise ValueError(f"held_out and pca_fit must be >= 1, got {cfg.held_out}, {cfg.pca_fit}")
    check_data_plant(cfg.data)


@hydra.main(version_base=None, config_name="cgan_latent_study")
def main(cfg) -> None:
    cfg: LatentStudyRecipe = recipe_config(cfg)
    check(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    data = make_steady_state_data(cfg.data)
    rows, errors = {}, {}
    for lz in cfg.latent_dims:
        cgan = build_cgan(dataclasses.replace(cfg.cgan, latent_dim=lz), data, cfg.train.seed)
        train_cgan(
            cgan,
            data,
            cfg.train,
            {"data": dataset_hash(data)},
            checkpoint=out / f"cgan_lz{lz}.pt",
            progress=cfg.progress,
        )
        fit = latent_fit(cgan, cfg.data, cfg.held_out, cfg.pca_fit)
        gen, pca, d_real, d_fake = fit["generator"], fit["pca"], fit["d_real"], fit["d_fake"]
        errors[lz] = (gen, pca)
        rows[lz] = {
            "generator_median": float(gen.median()),
            "generator_p90": float(gen.quantile(0.9)),
            "pca_median": float(pca.median()),
            "pca_p90": float(pca.quantile(0.9)),
            "ratio_of_medians": float(gen.median() / pca.median()),
            "d_real": d_real,
            "d_fake": d_fake,
        }
        log.info("l_z = %d: %s", lz, rows[lz])
    lines = [
        "# Latent study: best-z fit on held-out plants (default trajectory, relative coefficient error)",
        "",
        "| l_z | generator median | generator p90 | PCA median | PCA p90 | median ratio (<= 1.1 wanted) | D real | D "
        "generated |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for lz, r in rows.items():
        lines.append(
            f"| {lz} | {r['generator_median']:.4f} | {r['generator_p90']:.4f} | {r['pca_median']:.4f} | "
            f"{r['pca_p90']:.4f} | {r['ratio_of_medians']:.2f} | {r['d_real']:.3f} | {r['d_fake']:.3f} |"
        )
    (out / "latent_study.md").write_text("\n".join(lines) + "\n")
    write_json(rows, out / "latent_study.json")
    plot_latent_study({lz: (g.numpy(), p.numpy()) for lz, (g, p) in errors.items()}, out / "F_latent_study.png")
    log.info("\n%s", "\n".join(lines))


if __name__ == "__main__":
    main()
