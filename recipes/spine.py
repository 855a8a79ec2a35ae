"""The lumbar spine (MyoTorso): flexion-extension to 50 deg and back, an unknown load after 8 s.

Figs. F_FE_q (the virtual DoF against the reference, every controller), F_FE_Flex and F_FE_Ext
(activations of the right-hand flexors and extensors under the last controller, by default the
direct Meta-RL one), F_FE_z (its latent z against the best latents of the unloaded and the
loaded spine). Controllers (torques on the 3 virtual DoF; computed muscle control,
metarl/modules/cmc.py, turns them into the activations of the paper's 162 muscles): rise = RISE
alone; cgan_z0 = the spine's CGAN steady-state policy with z = 0 + RISE; direct = the same CGAN
with z adapted online by the direct Meta-RL approach (critic, continuous TD, concurrent-learning
replay, adaptor; the manipulator's modules) + RISE. The spine's CGAN is trained on
steady-state torques of spines with sampled masses and loads (metarl/data/spine_steady_state.py)
on first use and cached under cgan.cache (~45 s of data, ~90 s of training).

    python recipes/spine.py                                  # defaults
    python recipes/spine.py controllers=[rise,direct] env.load_force=[0,0,-150] env.batch_size=4 env.uncertainty_pct=20
    python recipes/spine.py -m gains.direct_paper.eta_w=3000,10000,30000   # a Hydra sweep

Outputs (in the Hydra run folder): table_spine.md, spine.json, F_FE_q.png, F_FE_Flex.png,
F_FE_Ext.png, F_FE_z.png, F_FE_error.png (the FE error of every controller), log_spine_<controller>.pt
(torch.load(weights_only=True)).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path

from metarl import keys
from metarl.analysis.metrics import summarize, write_json
from metarl.analysis.plotting import plot_activations, plot_latent, plot_tracking, plot_tracking_error
from metarl.analysis.run_logging import LoggerConfig, log_run, summary_means
from metarl.analysis.sweeps import config_record, recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.envs.spine import muscle_group
from metarl.envs.spine_env import ACTIVATION, SpineEnvConfig
from metarl.loop.experiment import save_log, validate_names
from metarl.loop.fused.spine import run_spine_loop, spine_engine
from metarl.loop.registry import spine_controllers
from metarl.loop.rollout import LOG_KEYS
from metarl.loop.spine import (
    SpineCGANSourceConfig,
    SpineGainsConfig,
    best_spine_latent,
    make_spine_loop,
    spine_gains_with_cgan,
)
from metarl.modules.cmc import CMC_TORQUE
from metarl.plugins import WithPlugins
from metarl.training.cgan import load_cgan

log = logging.getLogger("spine")

FLEXORS = ("rect_abd", "EO", "IO")
EXTENSORS = ("IL", "LTpT", "LTpL", "MF", "QL")


@dataclass
class SpineRecipe(WithPlugins):
    """Configuration of the spine recipe."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list: sweeps (-m) run through the joblib launcher (hydra/launcher=ray_cluster for a Ray
    cluster)"""
    env: SpineEnvConfig = field(default_factory=lambda: SpineEnvConfig(t_final=12.0, load_time=8.0))
    """the spines, the reference (flexion to 50 deg and back, 1.5 s) and the load (100 N down at the torso from 8 s)"""
    controllers: list[str] = field(default_factory=lambda: ["rise", "cgan_z0", "direct_paper", "direct"])
    """controllers to run, each on the same spines (rise, cgan_z0, direct); the last one's activations and z are
    drawn"""
    gains: SpineGainsConfig = field(default_factory=SpineGainsConfig)
    """RISE, the direct approach, CMC and the CGAN checkpoint (None = train and cache the spine's CGAN)"""
    cgan: SpineCGANSourceConfig = field(default_factory=SpineCGANSourceConfig)
    """the spine's CGAN trained and cached when gains.cgan_checkpoint is None (data, network, training, cache)"""
    recovery_tol_deg: float = 2.0
    """recovered once the flexion-extension error stays below this (deg)"""
    log_every: int = 5
    """keep every n-th control period in the logs and figures (metrics use every period)"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """per-step scalars and figures (wandb offline by default)"""
    engine: str = "auto"
    """closed loop: modules, fused or auto (metarl.loop.fused.engine: fused where it runs, else modules); the same
    numbers"""
    progress: bool = True
    """show progress bars"""


store_recipe("spine", SpineRecipe)


def check(cfg: SpineRecipe) -> SpineGainsConfig:
    """Validate everything before simulating (training and caching the spine's CGAN first if a
    controller needs one and no checkpoint is given); returns the gains with the checkpoint."""
    validate_names(cfg.controllers, spine_controllers(), "controllers")
    if cfg.log_every < 1 or not (math.isfinite(cfg.recovery_tol_deg) and cfg.recovery_tol_deg > 0):
        raise ValueError(f"log_every >= 1 and recovery_tol_deg > 0 needed, got {cfg.log_every}, {cfg.recovery_tol_deg}")
    cfg.logger.check_rate(cfg.log_every)
    for c in cfg.controllers:
        spine_engine(cfg.engine, c, cfg.gains)
    make_spine_loop(
        dataclasses.replace(cfg.env, batch_size=1), "rise", cfg.gains
    )  # env and RISE/CMC errors before any training
    gains = (
        cfg.gains
        if cfg.gains.cgan_checkpoint is None
        else dataclasses.replace(cfg.gains, cgan_checkpoint=to_absolute_path(cfg.gains.cgan_checkpoint))
    )
    gains = spine_gains_with_cgan(
        gains,
        cfg.controllers,
        cfg.cgan.data,
        cfg.cgan.model,
        cfg.cgan.train,
        to_absolute_path(cfg.cgan.cache),
        cfg.progress,
    )
    for c in cfg.controllers:
        if c != "rise":
            make_spine_loop(dataclasses.replace(cfg.env, batch_size=1), c, gains)
    return gains


def summarise(trajectory, cfg: SpineRecipe, period: float) -> dict:
    t = trajectory[keys.TIME][0, :, 0]
    err = torch.rad2deg(trajectory[keys.POS] - trajectory[keys.REF_POS])  # (B, T, 3)
    fe = err[..., 0]
    summary = {"rms_fe_deg_before_load": None, "rms_fe_deg_after": None, "recovery_s": None}
    t_load = cfg.env.load_time
    if t_load is not None:
        before = (t >= t_load - period) & (t < t_load)
        summary["rms_fe_deg_before_load"] = fe[:, before].pow(2).mean(-1).sqrt().tolist()
        outside = (t >= t_load) & (fe.abs() > cfg.recovery_tol_deg).any(0)
        last = int(outside.nonzero().max()) if bool(outside.any()) else None
        summary["recovery_s"] = 0.0 if last is None else float(t[last] - t_load)
        reconverged = t >= (t_load if last is None else float(t[last]))
        summary["rms_fe_deg_after"] = fe[:, reconverged].pow(2).mean(-1).sqrt().tolist()
        summary["rms_fe_deg_last_period"] = fe[:, t >= t[-1] - period].pow(2).mean(-1).sqrt().tolist()
    else:
        summary["rms_fe_deg_after"] = fe[:, t >= period].pow(2).mean(-1).sqrt().tolist()
    summary["max_other_dof_error_deg"] = float(err[:, t >= period, 1:].abs().max())
    summary["saturated_muscles_max"] = int((trajectory[ACTIVATION] >= 0.999).sum(-1).max())
    return summary


def run(cfg: SpineRecipe, out: Path) -> dict:
    gains = check(cfg)
    out.mkdir(parents=True, exist_ok=True)
    logs, summaries = {}, {}
    for name in cfg.controllers:
        extra = (keys.LATENT_Z,) if name != "rise" else ()
        trajectory, env, wall = run_spine_loop(
            cfg.env,
            name,
            gains,
            cfg.engine,
            log_keys=(*LOG_KEYS, ACTIVATION, CMC_TORQUE, ("spine", "markers"), *extra),
            progress=cfg.progress,
            desc=f"spine {name}",
            partial_log_path=out / f"partial_log_spine_{name}.pt",
        )
        real_time = cfg.env.t_final / wall
        period = 2 * math.pi / env.reference.omega
        summaries[name] = {**summarise(trajectory, cfg, period), "real_time_factor": real_time}
        logs[name] = trajectory[:, :: cfg.log_every]
        save_log(logs[name], out / f"log_spine_{name}.pt", cfg.log_every)
    t_load = cfg.env.load_time
    events = {"load": t_load} if t_load is not None else {}
    last = cfg.controllers[-1]
    names = [env._base.actuator(int(i)).name for i in env.muscles]
    plot_tracking(
        logs,
        out / "F_FE_q.png",
        title="flexion-extension: the virtual DoF (negative flex_extension = flexion)",
        events=events,
    )
    plot_tracking_error(logs, out / "F_FE_error.png", joint=0, title="flexion-extension tracking error", events=events)
    for fig, groups, label in (("F_FE_Flex", FLEXORS, "flexors"), ("F_FE_Ext", EXTENSORS, "extensors")):
        cols = [k for k, n in enumerate(names) if muscle_group(n) in groups and n.endswith("_r")]
        plot_activations(
            logs[last],
            cols,
            [names[k] for k in cols],
            out / f"{fig}.png",
            title=f"activations of the right-hand {label} ({last})",
            events=events,
        )
    best = {}
    if last != "rise":
        cgan, _ = load_cgan(gains.cgan_checkpoint)
        spans = {"best z, no load": ([0.0, 0.0, 0.0], (0.0, t_load if t_load is not None else cfg.env.t_final))}
        if t_load is not None:
            spans["best z, loaded"] = (cfg.env.load_force, (t_load, cfg.env.t_final))
        for label, (force, span) in spans.items():
            z, rel = best_spine_latent(cgan, env, force)
            best[label] = {"z": z[0].tolist(), "relative_error": float(rel[0])}
            spans[label] = (z[0], span)
        plot_latent(
            {last: logs[last]},
            out / "F_FE_z.png",
            title=f"the latent z of {last} (plant 0)",
            events=events,
            targets=spans,
        )
    text = (
        "# Spine: flexion-extension to 50 deg and back (1.5 s) on MyoTorso (162 muscles), torques -> CMC\n\n"
        f"Load {cfg.env.load_force} N at the torso from {t_load} s; {cfg.env.batch_size} plant(s), uncertainty "
        f"+-{cfg.env.uncertainty_pct:g} %.\n\n"
        "| controller | FE RMS before the load (deg) | FE RMS once re-converged (deg, target <= 2) | FE RMS over the "
        "last period (deg) | "
        f"recovery (s, target <= 1.5; within {cfg.recovery_tol_deg:g} deg for good) | max LB / AR error (deg) | most "
        "muscles saturated | speed (x real time, target >= 5) |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    for name, s in summaries.items():
        text += (
            f"| {name} | {fmt(s['rms_fe_deg_before_load'])} | {fmt(s['rms_fe_deg_after'])} | "
            f"{fmt(s.get('rms_fe_deg_last_period'))} | {s['recovery_s']} | "
            f"{s['max_other_dof_error_deg']:.3f} | {s['saturated_muscles_max']} | {s['real_time_factor']:.2f} |\n"
        )
    first = cfg.controllers[0]
    key = "rms_fe_deg_last_period" if t_load is not None else "rms_fe_deg_after"
    ratios = {
        name: [a / b for a, b in zip(summaries[name][key], summaries[first][key])] for name in cfg.controllers[1:]
    }
    if ratios:
        text += (
            f"\nFE RMS over the last period relative to {first}, per plant: "
            + "; ".join(f"{name} {fmt(r)}" for name, r in ratios.items())
            + "\n"
        )
    if best:
        z_end = logs[last][keys.LATENT_Z][0, -1].tolist()
        text += (
            f"\n{last} (plant 0): z at the end {', '.join(f'{v:.3f}' for v in z_end)}; "
            + "; ".join(
                f"{k}: {', '.join(f'{x:.3f}' for x in v['z'])} (generator error there {v['relative_error']:.3f})"
                for k, v in best.items()
            )
            + "\n"
        )
    (out / "table_spine.md").write_text(text)
    write_json(
        {
            "config": config_record(cfg),
            "cgan_checkpoint": gains.cgan_checkpoint,
            "summary": summaries,
            "ratio_to_first": ratios,
            "best_latent": best,
        },
        out / "spine.json",
    )
    log_run(
        cfg.logger,
        out,
        "spine",
        config_record(cfg),
        {f"spine/{n}": lg for n, lg in logs.items()},
        cfg.log_every,
        env.dt,
        sorted(out.glob("F_*.png")),
        {n: summary_means(s) for n, s in summaries.items()},
    )
    log.info("results in %s\n%s", out, text)
    return summaries


def fmt(values, digits: int = 3) -> str:
    """One plant's value, or mean +- 95 % CI (Student t) over several (the per-plant values are in spine.json)."""
    if values is None:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    s = summarize(torch.tensor(values, dtype=torch.float64))
    return f"{s['mean']:.{digits}f} ± {s['ci95']:.{digits}f} (n = {s['n']})"


@hydra.main(version_base=None, config_name="spine")
def main(cfg) -> None:
    run(recipe_config(cfg), Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
