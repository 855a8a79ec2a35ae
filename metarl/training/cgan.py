"""Training the CGAN on D2, with resumable, atomic checkpoints."""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from metarl.data.family import FAMILY_MODES, check_family, covering_data
from metarl.data.steady_state import SteadyStateDataConfig, check_data_plant, dataset_hash, make_steady_state_data
from metarl.io import atomic_save, cached, load_artefact, settings_hash
from metarl.modules.cgan import CGAN, CGANConfig
from metarl.training.cgan_loss import CGANLoss

log = logging.getLogger(__name__)

CHECKPOINT_KEYS = (
    "meta",
    "step",
    "model",
    "opt_generator",
    "opt_discriminator",
    "history",
    "rng",
)  # what save_checkpoint writes


@dataclass
class CGANTrainConfig:
    """Optimisation of the CGAN."""

    steps: int = 6000
    """optimisation steps (one generator and one discriminator update each)"""
    batch_size: int = 512
    """samples per step"""
    lr_generator: float = 1e-4
    """Adam learning rate of the generator"""
    lr_discriminator: float = 4e-4
    """Adam learning rate of the discriminator (two time-scale: faster than the generator)"""
    beta1: float = 0.5
    """Adam beta1 (the DCGAN setting)"""
    r1_gamma: float = 1.0
    """weight of the R1 penalty on the discriminator (0 = plain CGAN losses)"""
    reconstruction_weight: float = 10.0
    """weight of the cVAE-GAN reconstruction term (needs cgan.encoder_layers >= 1; 0 = off)"""
    kl_weight: float = 0.01
    """weight of the encoder's KL term to the N(0, I) prior"""
    seed: int = 0
    """seed of the initialisation, the batches and z"""
    checkpoint_every: int = 1000
    """steps between checkpoints"""
    ema_decay: float = 0.999
    """decay of an exponential moving average of the generator's weights, used after training
    (Yazici et al. 2019); 0 = the last weights"""

    def __post_init__(self):
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.steps < 1 or self.batch_size < 1 or self.checkpoint_every < 1:
            raise ValueError(f"steps, batch_size and checkpoint_every must be >= 1, got {self}")
        for name in ("lr_generator", "lr_discriminator"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")


def build_cgan(cfg: CGANConfig, data: TensorDict, seed: int) -> CGAN:
    """A CGAN sized for ``data`` (D2) with its standardisation fitted, initialised from ``seed``."""
    torch.manual_seed(seed)
    n_dof, cx = data["x_coeffs"].shape[-2:]
    cu = data["u_coeffs"].shape[-1]
    cgan = CGAN(cfg, n_dof, (cx - 1) // 2, (cu - 1) // 2)
    cgan.fit_normalization(data["x_coeffs"], data["omega"], data["u_coeffs"])
    return cgan


def save_checkpoint(
    path, cgan: CGAN, opt_g, opt_d, step: int, history: dict, meta: dict, rng: torch.Generator, ema: dict | None
) -> None:
    atomic_save(
        {
            "meta": meta,
            "step": step,
            "model": cgan.state_dict(),
            "opt_generator": opt_g.state_dict(),
            "opt_discriminator": opt_d.state_dict(),
            "history": history,
            "rng": rng.get_state(),
            "ema_generator": ema or {},
        },
        path,
    )


def load_cgan(path) -> tuple[CGAN, dict]:
    """A trained CGAN from a checkpoint (``torch.load(..., weights_only=True)``) and its metadata."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no CGAN checkpoint at {path}; train one with recipes/train_cgan.py")
    ckpt = load_artefact(path, "CGAN checkpoint", CHECKPOINT_KEYS)
    meta = ckpt["meta"]
    cgan = CGAN(CGANConfig(**meta["cgan"]), meta["n_dof"], meta["n_x"], meta["n_u"])
    cgan.load_state_dict(ckpt["model"])
    if ckpt.get("ema_generator"):
        cgan.generator.load_state_dict(ckpt["ema_generator"])
    return cgan.eval(), meta


def stored_data_config(meta: dict):
    """The SteadyStateDataConfig a checkpoint's CGAN was trained on (from its metadata)."""
    from omegaconf import OmegaConf

    if "data_config" not in meta:
        raise ValueError(
            "this CGAN checkpoint does not record its data settings (train it with recipes/train_cgan.py or "
            "ensure_cgan)"
        )
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(SteadyStateDataConfig), meta["data_config"]))


def train_cgan(
    cgan: CGAN,
    data: TensorDict,
    cfg: CGANTrainConfig,
    meta: dict,
    checkpoint: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Train ``cgan`` on ``data`` (D2); resume from ``checkpoint`` if it exists and matches.

    ``meta`` (configs and the data set's hash) is stored in the checkpoint; a checkpoint with
    other metadata is an error, not silently resumed. Returns the history of the losses and
    of the mean discriminator outputs (one entry per step).
    """
    meta = {
        **meta,
        "cgan": cgan_settings(cgan.cfg),
        "n_dof": cgan.n_dof,
        "n_x": cgan.n_x,
        "n_u": cgan.n_u,
        "train": dataclasses.asdict(cfg),
    }
    rng = torch.Generator().manual_seed(cfg.seed)
    loss_fn = CGANLoss(cgan, rng, cfg.r1_gamma, cfg.reconstruction_weight, cfg.kl_weight)
    g_params = list(cgan.generator.parameters()) + (list(cgan.encoder.parameters()) if cgan.encoder is not None else [])
    opt_g = torch.optim.Adam(g_params, lr=cfg.lr_generator, betas=(cfg.beta1, 0.999))
    d_params = list(cgan.discriminator.parameters())
    opt_d = torch.optim.Adam(d_params, lr=cfg.lr_discriminator, betas=(cfg.beta1, 0.999))
    history = {"loss_generator": [], "loss_discriminator": [], "d_real": [], "d_fake": []}
    if cfg.reconstruction_weight > 0:
        history.update(loss_adversarial=[], loss_reconstruction=[], loss_kl=[])
    ema = {k: v.detach().clone() for k, v in cgan.generator.state_dict().items()} if cfg.ema_decay > 0 else None
    start = 0
    if checkpoint is not None and Path(checkpoint).is_file():
        ckpt = load_artefact(checkpoint, "CGAN checkpoint", CHECKPOINT_KEYS)
        saved = {k: v for k, v in ckpt["meta"].items() if k != "train"}
        wanted = {k: v for k, v in meta.items() if k != "train"}
        if saved != wanted or ckpt["meta"]["train"]["seed"] != cfg.seed:
            raise ValueError(
                f"checkpoint {checkpoint} was made for other data or settings ({saved}); remove it or choose another "
                "path"
            )
        cgan.load_state_dict(ckpt["model"])
        opt_g.load_state_dict(ckpt["opt_generator"])
        opt_d.load_state_dict(ckpt["opt_discriminator"])
        rng.set_state(ckpt["rng"])
        history = {k: list(v) for k, v in ckpt["history"].items()}
        if ema is not None:
            ema = {k: v.clone() for k, v in ckpt["ema_generator"].items()}
        start = ckpt["step"]
        log.info("resumed CGAN training from %s at step %d", checkpoint, start)
    n = data.batch_size[0]
    cgan.train()
    for step in tqdm(
        range(start, cfg.steps), desc="CGAN", disable=not progress, initial=start, total=cfg.steps, mininterval=1.0
    ):
        batch = data[torch.randint(n, (cfg.batch_size,), generator=rng)]
        out = loss_fn(batch)
        opt_g.zero_grad()
        out["loss_generator"].backward(
            inputs=g_params
        )  # only the generator's (and encoder's) gradients: D's are not computed
        opt_g.step()
        if ema is not None:
            with torch.no_grad():
                for k, v in cgan.generator.state_dict().items():
                    ema[k].mul_(cfg.ema_decay).add_(v, alpha=1 - cfg.ema_decay)
        opt_d.zero_grad()
        out["loss_discriminator"].backward(inputs=d_params)
        opt_d.step()
        for key in history:
            history[key].append(float(out[key].detach()))
        if not math.isfinite(history["loss_discriminator"][-1] + history["loss_generator"][-1]):
            raise FloatingPointError(
                f"CGAN training diverged at step {step}: losses {history['loss_discriminator'][-1]}, "
                f"{history['loss_generator'][-1]}"
            )
        if checkpoint is not None and ((step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps):
            save_checkpoint(checkpoint, cgan, opt_g, opt_d, step + 1, history, meta, rng, ema)
    if ema is not None:  # use the averaged generator from here on (the checkpoint keeps both)
        cgan.generator.load_state_dict(ema)
    cgan.eval()
    return history


def cgan_settings(cfg: CGANConfig) -> dict:
    """The CGAN's sizes as they enter its cache key: ``generator_form`` (added after the caches were keyed) only when it
    is not the MLP, so the MLP's cached CGANs keep their names."""
    settings = dataclasses.asdict(cfg)
    if settings["generator_form"] == "mlp":
        del settings["generator_form"]
    return settings


def ensure_cgan(
    data_cfg,
    cgan_cfg: CGANConfig,
    train_cfg: CGANTrainConfig,
    cache_dir: str | Path,
    progress: bool = True,
    data: TensorDict | None = None,
) -> Path:
    """The path of a CGAN trained with these settings, training (or finishing) it if needed.

    ``data`` is the data set made from ``data_cfg`` (default: D2 of
    :func:`~metarl.data.steady_state.make_steady_state_data`, the manipulator's; the spine passes
    its own). The file name carries a hash of the data set and of every setting, so a cached
    checkpoint is only reused for exactly the same data, networks and optimisation.
    """

    if data is None:
        data = make_steady_state_data(data_cfg)
    meta = {"data": dataset_hash(data), "data_config": dataclasses.asdict(data_cfg)}
    path = (
        Path(cache_dir)
        / f"cgan_{settings_hash([meta['data'], cgan_settings(cgan_cfg), dataclasses.asdict(train_cfg)])}.pt"
    )

    def complete(p: Path) -> Path | None:  # a checkpoint short of train_cfg.steps is resumed
        return p if load_artefact(p, "CGAN checkpoint", CHECKPOINT_KEYS)["step"] >= train_cfg.steps else None

    def train() -> Path:
        train_cgan(
            build_cgan(cgan_cfg, data, train_cfg.seed), data, train_cfg, meta, checkpoint=path, progress=progress
        )
        return path

    return cached(path, complete, train, "CGAN")


@dataclass
class CGANSourceConfig:
    """The CGAN a recipe trains (and caches) when ``gains.cgan_checkpoint`` is not given: its data, network, training,
    cache and family."""

    data: SteadyStateDataConfig = field(default_factory=lambda: SteadyStateDataConfig(n_samples=40000))
    """the steady-state data it is trained on"""
    model: CGANConfig = field(default_factory=CGANConfig)
    """its sizes"""
    train: CGANTrainConfig = field(default_factory=CGANTrainConfig)
    """its optimisation"""
    cache: str = "checkpoints"
    """folder (relative to where the recipe is started) caching trained CGANs (and agents) by a hash of their
    settings"""
    follows_env: bool = True
    """the data follow the env's nominal plant, friction and reference (metarl.data.family.covering_data) in every data
    field not set on the command line"""
    family: str = "error"
    """when the env's plants or reference lie outside the family the data were drawn from (metarl.data.family): error
    (before any work) or warn"""

    def __post_init__(self):
        if self.family not in FAMILY_MODES:
            raise ValueError(f"family must be one of {FAMILY_MODES}, got {self.family!r}")


def cgan_for_envs(
    envs: list,
    source: CGANSourceConfig,
    checkpoint: str | None = None,
    explicit: frozenset[str] = frozenset(),
    progress: bool = True,
) -> tuple[str, SteadyStateDataConfig]:
    """The CGAN the controllers on ``envs`` (TrackingEnvs) use, and its data settings: ``checkpoint`` if given,
    else the one of ``source`` trained and cached in ``source.cache``, its data made to follow the envs' nominal plant,
    friction and reference in every field not in ``explicit`` when ``source.follows_env``
    (:func:`~metarl.data.family.covering_data`). Either way the envs are checked against its family first
    (:func:`~metarl.data.family.check_family`: ``source.family`` = error or warn), before any training."""
    data_cfg, family = source.data, source.family
    check_data_plant(data_cfg)  # what was set, before the data follow the envs
    if checkpoint is not None:
        data_cfg = stored_data_config(load_cgan(checkpoint)[1])
        check_family(envs, data_cfg, f"the CGAN {checkpoint}", family)
        return checkpoint, data_cfg
    if source.follows_env and envs:
        data_cfg = covering_data(data_cfg, [env.cfg for env in envs], explicit)
    check_family(envs, data_cfg, "the CGAN of cgan.data", family)
    return str(ensure_cgan(data_cfg, source.model, source.train, source.cache, progress)), data_cfg
