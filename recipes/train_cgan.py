"""Train the CGAN steady-state policy on D2 and draw the diagnostics of Fig. F_CGAN.

    python recipes/train_cgan.py                                  # defaults
    python recipes/train_cgan.py cgan.latent_dim=3 train.steps=20000
    python recipes/train_cgan.py checkpoint=/path/cgan.pt          # resumes if it is there

D1 comes from inverse dynamics over sampled plants and references (metarl.data.steady_state);
the figure's panels (a), (c), (d) use plants held out of training (another seed) on the
paper's default trajectory. Outputs in the run folder: F_CGAN.png, cgan_diagnostics.json and,
unless ``checkpoint`` is given, cgan.pt (atomic; torch.load(..., weights_only=True)).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import OmegaConf
from tensordict import TensorDict

from metarl.analysis.latent_fit import default_trajectory_samples
from metarl.analysis.metrics import write_json
from metarl.analysis.plotting import plot_cgan_diagnostics
from metarl.analysis.sweeps import recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.data.lookup import load_lookup_table
from metarl.data.steady_state import SteadyStateDataConfig, check_data_plant, dataset_hash, make_steady_state_data
from metarl.envs import make_plant
from metarl.fourier import tfs_eval
from metarl.loop.distillation import DistillationConfig, distill_steady_state
from metarl.modules.cgan import CGANConfig
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan

log = logging.getLogger("train_cgan")


@dataclass
class TrainCGANRecipe(WithPlugins):
    """Configuration of the CGAN training recipe."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list: sweeps (-m) run through the joblib launcher (hydra/launcher=ray_cluster for a Ray
    cluster)"""
    data: SteadyStateDataConfig = field(default_factory=lambda: SteadyStateDataConfig(n_samples=40000))
    """D1/D2: plants, references, harmonics"""
    data_source: str = "model"
    """where D1 comes from (the paper's three sources): model (each plant's inverse dynamics along random references,
    data), distillation (a high-gain RISE run on data's plants along its default reference, recorded over its last
    period: metarl.loop.distillation) or lookup (a recorded table, data_file: metarl.data.lookup)"""
    data_file: str | None = None
    """the look-up table of data_source=lookup (.npz or .csv of omega, x_coeffs and u over one period)"""
    distillation: DistillationConfig = field(default_factory=DistillationConfig)
    """the base controller of data_source=distillation and how many plants it runs"""
    cgan: CGANConfig = field(default_factory=CGANConfig)
    """network sizes and l_z"""
    train: CGANTrainConfig = field(default_factory=CGANTrainConfig)
    """optimisation"""
    held_out: int = 500
    """held-out plants on the default trajectory for the diagnostics"""
    checkpoint: str | None = None
    """checkpoint path (resumed if present); None = cgan.pt in the run folder"""
    progress: bool = True
    """show a progress bar"""


store_recipe("train_cgan", TrainCGANRecipe)


def diagnostics(cgan, cfg: TrainCGANRecipe, history: dict, out: Path) -> dict:
    """Fig. F_CGAN and its numbers on held-out plants at the default trajectory."""
    from sklearn.manifold import TSNE

    held = default_trajectory_samples(cfg.data, cfg.held_out, 10_000)
    x, w, real = held["x_coeffs"], held["omega"], held["u_coeffs"]
    g = torch.Generator().manual_seed(cfg.train.seed + 1)
    with torch.no_grad():
        fake = cgan.generate(torch.randn(cfg.held_out, cgan.cfg.latent_dim, generator=g), x, w)
        d_real, d_fake = cgan.score(real, x, w), cgan.score(fake, x, w)
    # one embedding for all points: every (sample, joint) pair is a point of 2 n_u + 1 coefficients
    both = torch.cat([real, fake])  # (2N, n, 2nu+1)
    flat = both.reshape(-1, both.shape[-1]).numpy()
    emb = torch.from_numpy(TSNE(2, random_state=0, init="pca", perplexity=30).fit_transform(flat)).reshape(
        both.shape[0], both.shape[1], 2
    )
    S = cfg.data.samples_per_period
    t = torch.arange(S, dtype=torch.float64) / S * (2 * torch.pi / float(w[0]))
    series = lambda C: tfs_eval(C[:, None].expand(-1, S, -1, -1), t, float(w[0]))  # noqa: E731
    plot_cgan_diagnostics(
        history,
        d_real,
        d_fake,
        emb[: cfg.held_out].numpy(),
        emb[cfg.held_out :].numpy(),
        t.numpy(),
        series(real[:100]).numpy(),
        series(fake[:100]).numpy(),
        out / "F_CGAN.png",
    )
    tail = max(1, len(history["loss_generator"]) // 20)
    return {
        "d_real_held_out_mean": float(d_real.mean()),
        "d_fake_mean": float(d_fake.mean()),
        "loss_generator_last5pct": sum(history.get("loss_adversarial", history["loss_generator"])[-tail:]) / tail,
        "loss_discriminator_last5pct": sum(history["loss_discriminator"][-tail:]) / tail,
    }


DATA_SOURCES = ("model", "distillation", "lookup")


def check(cfg: TrainCGANRecipe) -> None:
    """Everything checked before the data are made."""
    if cfg.data_source not in DATA_SOURCES:
        raise ValueError(f"unknown data_source {cfg.data_source!r}; choose one of {DATA_SOURCES}")
    if (cfg.data_source == "lookup") != (cfg.data_file is not None):
        raise ValueError("data_file is the look-up table of data_source=lookup: give both or neither")
    if cfg.data_file is not None and not Path(to_absolute_path(cfg.data_file)).is_file():
        raise FileNotFoundError(f"no look-up table at {cfg.data_file}")
    if cfg.held_out < 1:
        raise ValueError(f"held_out must be >= 1, got {cfg.held_out}")
    if cfg.checkpoint and not Path(cfg.checkpoint).resolve().parent.is_dir():
        raise FileNotFoundError(f"checkpoint {cfg.checkpoint!r}: its folder does not exist")
    check_data_plant(cfg.data)


def make_data(cfg: TrainCGANRecipe) -> TensorDict:
    """D1/D2 from cfg.data_source (see its field)."""
    if cfg.data_source == "model":
        return make_steady_state_data(cfg.data)
    if cfg.data_source == "lookup":
        return load_lookup_table(to_absolute_path(cfg.data_file), cfg.data.n_u)
    plant = make_plant(cfg.data.plant)
    nominal = plant.nominal_params(1, **cfg.data.params)[0]
    g = torch.Generator().manual_seed(cfg.data.seed)
    params = plant.sample_params(cfg.distillation.plants, nominal, plant.uncertain, cfg.data.uncertainty_pct, g)
    data, dropped = distill_steady_state(
        cfg.data.plant,
        params,
        cfg.data.reference,
        cfg.data.n_u,
        cfg.data.samples_per_period,
        cfg.distillation,
        progress=cfg.progress,
    )
    log.info(
        "distillation: %d plants settled, %d dropped (|x_tilde| > %g rad)",
        len(data),
        dropped,
        cfg.distillation.settle_tol,
    )
    if len(data) == 0:
        raise ValueError("distillation: no plant settled; raise distillation.k or settle_periods")
    return data


@hydra.main(version_base=None, config_name="train_cgan")
def main(cfg) -> None:
    cfg: TrainCGANRecipe = recipe_config(cfg)
    check(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    data = make_data(cfg)
    meta = {"data": dataset_hash(data), "data_config": OmegaConf.to_container(OmegaConf.structured(cfg.data))}
    cgan = build_cgan(cfg.cgan, data, cfg.train.seed)
    checkpoint = Path(cfg.checkpoint) if cfg.checkpoint else out / "cgan.pt"
    history = train_cgan(cgan, data, cfg.train, meta, checkpoint=checkpoint, progress=cfg.progress)
    numbers = diagnostics(cgan, cfg, history, out)
    write_json({"checkpoint": str(checkpoint), "data_hash": meta["data"], **numbers}, out / "cgan_diagnostics.json")
    log.info("checkpoint %s; diagnostics %s", checkpoint, numbers)


if __name__ == "__main__":
    main()
