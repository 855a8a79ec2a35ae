"""A run's per-step scalars and figures through ``torchrl.record.loggers``.

wandb runs offline unless ``online=true`` (nothing leaves the machine; ``wandb sync <run dir>``
uploads later); ``csv`` writes ``<out>/csv/<name>/scalars/<scalar>.csv`` (step, value) and
copies the figures beside them. Scalars are read off a closed loop's log: for a batch of B plants
the value logged is the plant mean. The step of every scalar is the control period k (t = k dt).
``read_wandb_history`` reads an offline wandb run back without a server.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path

import torch

from metarl import keys

LOGGER_BACKENDS = ("wandb", "csv", "none")


@dataclass
class LoggerConfig:
    """Where a run's per-step scalars and figures go."""

    backend: str = "wandb"
    """wandb (offline unless online=true), csv (plain files), or none"""
    online: bool = False
    """wandb only: sync to the W&B server as the run goes (needs network and a login); false = nothing leaves the
    machine"""
    project: str = "metarl"
    """wandb project name"""
    every: int = 100
    """control periods between logged per-step scalars (a multiple of the recipe's log_every)"""

    def __post_init__(self):
        if self.backend not in LOGGER_BACKENDS:
            raise ValueError(f"unknown logger backend {self.backend!r}; choose from {LOGGER_BACKENDS}")
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")

    def check_rate(self, log_every: int) -> None:
        """The scalars are read off a log kept every ``log_every`` periods: ``every`` must be a multiple."""
        if self.backend != "none" and self.every % log_every:
            raise ValueError(
                f"logger.every ({self.every}) must be a multiple of log_every ({log_every}): the scalars are read off "
                "the kept log"
            )


# name -> (log key, reduction of one entry (B, d) to named scalars)
SCALARS = {
    "tracking_error": keys.POS,  # x_d - x, per joint (rad)
    "u": keys.ACTION,  # applied control, per joint
    "z": keys.LATENT_Z,  # the CGAN latent, per component
    "lambda_min": keys.REPLAY_LAMBDA_MIN,  # lambda_min(Pi) of eq4.11
    "td_error": keys.CRITIC_TD,  # continuous TD error (eq3.20)
    "discriminator": keys.FAULT_SCORE,  # D(C_u | C_xd, omega) of the fault detector
}
MAX_COMPONENTS = 8  # vectors longer than this (e.g. 162 muscle activations) are logged as their norm


def make_logger(cfg: LoggerConfig, out: Path, name: str):
    """A torchrl logger writing under ``out`` (None for backend none)."""
    if cfg.backend == "none":
        return None
    out = Path(out)
    if cfg.backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=name, log_dir=str(out / "csv"))
    from torchrl.record.loggers import WandbLogger

    os.environ.setdefault("WANDB_SILENT", "true")
    # offline: torchrl's WandbLogger sets WANDB_MODE before wandb.init
    return WandbLogger(
        exp_name=name, offline=not cfg.online, save_dir=str(out), project=cfg.project, log_env_packages=False
    )


def step_scalars(trajectory, log_every: int, every: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(control periods k (T,), {scalar name: values (T,)}) of a log (B, T_log) kept every ``log_every`` periods,
    sampled every ``every`` periods and averaged over the plants."""
    stride = every // log_every
    steps = torch.arange(0, trajectory.shape[-1] * log_every, every)
    out = {}
    for name, key in SCALARS.items():
        if key not in trajectory.keys(True, True):
            continue
        value = trajectory.get(key)[:, ::stride].to(torch.float64)  # (B, T, d)
        if name == "tracking_error":
            value = trajectory.get(keys.REF_POS)[:, ::stride].to(torch.float64) - value
        value = value.reshape(*value.shape[:2], -1)
        if value.shape[-1] > MAX_COMPONENTS:
            out[f"{name}_norm"] = value.norm(dim=-1).mean(0)
        elif value.shape[-1] == 1:
            out[name] = value[..., 0].mean(0)
        else:
            for j in range(value.shape[-1]):
                out[f"{name}_{j}"] = value[..., j].mean(0)
    return steps, out


def log_trajectory(logger, prefix: str, trajectory, log_every: int, every: int, dt: float) -> int:
    """Log the per-step scalars of a closed loop's log under ``prefix/``; returns the number of rows."""
    if logger is None or trajectory is None or trajectory.batch_dims < 2 or trajectory.shape[-1] == 0:
        return 0
    steps, scalars = step_scalars(trajectory, log_every, every)
    scalars = {f"{prefix}/{name}": v.tolist() for name, v in scalars.items()}
    for i, k in enumerate(steps.tolist()):
        row = {name: v[i] for name, v in scalars.items() if math.isfinite(v[i])}
        row[f"{prefix}/t"] = k * dt  # one step key per prefix: wandb plots every scalar of a run against <prefix>/step
        logger.log_metrics(row, step=int(k))
    return len(steps)


def log_figures(logger, paths) -> None:
    """The recipe's PNG figures: as wandb images, or copied into the CSV log's folder."""
    if logger is None:
        return
    paths = [Path(p) for p in paths if Path(p).exists()]
    from torchrl.record.loggers import CSVLogger

    if isinstance(logger, CSVLogger):
        folder = Path(logger.experiment.log_dir) / "figures"
        folder.mkdir(parents=True, exist_ok=True)
        for p in paths:
            shutil.copyfile(p, folder / p.name)
        return
    import wandb

    logger.experiment.log({f"figures/{p.stem}": wandb.Image(str(p)) for p in paths})


def summary_means(summary: dict) -> dict:
    """A summary of plain values and per-plant lists as {metric: {"mean": ...}} (lists averaged; None and text
    dropped)."""
    out = {}
    for k, v in summary.items():
        if isinstance(v, bool) or v is None:
            continue
        if isinstance(v, (int, float)):
            out[k] = {"mean": float(v)}
        elif isinstance(v, list):
            flat = (
                torch.tensor(v, dtype=torch.float64).flatten()
                if v and all(isinstance(x, (int, float, list)) for x in v)
                else None
            )
            if flat is not None and flat.numel():
                out[k] = {"mean": float(flat.mean())}
    return out


def log_summary(logger, summary: dict) -> None:
    """Final metrics {column: {metric: {"mean": ...}}} as run summary scalars."""
    if logger is None:
        return
    flat = {
        f"summary/{col}/{m}": v["mean"]
        for col, ms in summary.items()
        for m, v in ms.items()
        if isinstance(v, dict) and isinstance(v.get("mean"), (int, float)) and math.isfinite(v["mean"])
    }
    if flat:
        logger.log_metrics(flat)


def close_logger(logger) -> None:
    if logger is None:
        return
    from torchrl.record.loggers import WandbLogger

    if isinstance(logger, WandbLogger):
        logger.experiment.finish()


def read_wandb_history(run_dir: str | os.PathLike) -> list[dict]:
    """The history rows of an offline wandb run (``<save_dir>/wandb/offline-run-*``), read from its
    ``.wandb`` file (a LevelDB-style log of protobuf records) without a server: [{key: value}]."""
    import json

    from wandb.proto import wandb_internal_pb2 as pb

    files = sorted(Path(run_dir).glob("run-*.wandb"))
    if not files:
        raise FileNotFoundError(f"no run-*.wandb file in {run_dir}")
    data, block, pos, chunks, partial = files[0].read_bytes(), 32768, 7, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if length == 0 and kind == 0:
            pos += left
            continue
        body, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        if kind == 1:
            chunks.append(body)
        elif kind == 2:
            partial = body
        elif kind == 3:
            partial += body
        elif kind == 4:
            chunks.append(partial + body)
    rows = []
    for body in chunks:
        record = pb.Record()
        record.ParseFromString(body)
        if record.WhichOneof("record_type") == "history":
            rows.append(
                {(item.key or "/".join(item.nested_key)): json.loads(item.value_json) for item in record.history.item}
            )
    return rows


def log_run(
    cfg: LoggerConfig,
    out: Path,
    name: str,
    config: dict,
    trajectories: dict,
    log_every: int,
    dt: float,
    figures=(),
    summary: dict | None = None,
) -> None:
    """Everything a recipe logs, at its end: the config as hyperparameters, the per-step scalars of
    each {prefix: closed-loop log}, the figures and the final metrics."""
    logger = make_logger(cfg, out, name)
    if logger is None:
        return
    try:
        logger.log_hparams(config)
        for prefix, trajectory in trajectories.items():
            log_trajectory(logger, prefix, trajectory, log_every, cfg.every, dt)
        log_figures(logger, figures)
        if summary:
            log_summary(logger, summary)
    finally:
        close_logger(logger)
