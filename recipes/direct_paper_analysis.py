"""Why the paper's direct law does not adapt here: its critic's dV-hat/dz against the period cost's gradient.

Runs the paper's direct controller (``direct_paper``, eq4.10-eq4.14) on the Table 2 plant without
events, with and without a probing noise on u, and at each of ``times`` compares the critic's
period-averaged dV-hat/dz with a central difference of the period cost over twin plants with z
held at z(t) +- h (metarl.loop.critic_analysis). Writes F_critic_gradient.png and critic_gradient.json.

    python recipes/direct_paper_analysis.py
    python recipes/direct_paper_analysis.py probe_std=5.0 'times=[2,5,10]'
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path

from metarl.analysis.metrics import write_json
from metarl.analysis.plotting import plot_critic_gradient
from metarl.analysis.sweeps import explicit_fields, store_recipe
from metarl.config_check import recipe_config, settings_named
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.presets import arm_recipe_defaults, store_plant_presets
from metarl.loop.controllers import GainsConfig
from metarl.loop.critic_analysis import critic_gradient_study
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANSourceConfig, cgan_for_envs

log = logging.getLogger("direct_paper_analysis")


@dataclass
class DirectPaperAnalysis(WithPlugins):
    """Configuration of the critic-gradient study of the paper's direct law."""

    defaults: list = field(default_factory=arm_recipe_defaults)
    """Hydra's defaults list: the plant preset (plant=<name>, metarl/conf/plant), sweeps (-m) through the joblib
    launcher"""
    env: TrackingEnvConfig = field(
        default_factory=lambda: TrackingEnvConfig(uncertainty_pct=0.0, backend="torch", t_final=20.0)
    )
    """the plant (Table 2) and reference; no payload, no disturbance"""
    gains: GainsConfig = field(default_factory=GainsConfig)
    """controller gains (gains.direct_paper: the paper's critic and adaptor)"""
    times: list[float] = field(default_factory=lambda: [2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0])
    """times (s) at which the critic's gradient is compared with the finite difference"""
    h: float = 0.05
    """step of the central difference in z"""
    settle: float = 6.0
    """seconds the twin plants run before their period cost is measured"""
    probe_std: float = 2.0
    """std (N m) of the probing noise of the second run"""
    cgan: CGANSourceConfig = field(default_factory=CGANSourceConfig)
    """the CGAN trained and cached when gains.cgan_checkpoint is not given (data, network, training, cache, family)"""
    progress: bool = True
    """show progress bars"""


store_plant_presets()
store_recipe("direct_paper_analysis", DirectPaperAnalysis)


def check(cfg: DirectPaperAnalysis, explicit: frozenset[str] = frozenset()):
    """Everything checked before any work (the CGAN trained or found, its family checked); returns the gains with it."""
    if cfg.env.batch_size != 1 or not (cfg.h > 0 and cfg.settle > 0 and cfg.probe_std > 0):
        raise ValueError(
            f"one plant (env.batch_size=1) and h, settle, probe_std > 0 needed, got {cfg.env.batch_size}, {cfg.h}, "
            f"{cfg.settle}, {cfg.probe_std}"
        )
    if (
        not cfg.times
        or any(b <= a for a, b in zip(cfg.times, cfg.times[1:]))
        or not 0 < cfg.times[0] <= cfg.times[-1] <= cfg.env.t_final
    ):
        raise ValueError(
            f"times must increase strictly within (0, env.t_final = {cfg.env.t_final} s], got {list(cfg.times)}"
        )
    if cfg.env.events.load_time is not None or cfg.env.events.disturbance:
        raise ValueError(
            "the critic study runs without events (env.events.load_time=null, env.events.disturbance=false)"
        )
    source = dataclasses.replace(cfg.cgan, cache=to_absolute_path(cfg.cgan.cache))
    with settings_named("env", cfg.env):  # env errors named by their setting
        env = TrackingEnv(cfg.env)
    path, _ = cgan_for_envs(
        [env], source, cfg.gains.cgan_checkpoint, explicit, cfg.progress
    )  # the family checked before training
    return dataclasses.replace(cfg.gains, cgan_checkpoint=path)


def run(cfg: DirectPaperAnalysis, out: Path, explicit: frozenset[str] = frozenset()) -> dict:
    gains = check(cfg, explicit)
    out.mkdir(parents=True, exist_ok=True)
    studies = {}
    for label, probe in (("no probing", 0.0), (f"probing noise {cfg.probe_std:g} N m", cfg.probe_std)):
        g = dataclasses.replace(gains, direct_paper=dataclasses.replace(gains.direct_paper, probe_std=probe))
        studies[label] = critic_gradient_study(cfg.env, g, cfg.times, cfg.h, cfg.settle, cfg.progress)
    plot_critic_gradient(studies, out / "F_critic_gradient.png")
    summary = {label: {k: s[k].tolist() for k in ("t", "critic", "fd", "cosine", "z")} for label, s in studies.items()}
    write_json(summary, out / "critic_gradient.json")
    for label, s in studies.items():
        log.info("%s: cosine(dV/dz, -dJ/dz) over time %s", label, [round(float(c), 2) for c in s["cosine"]])
    return summary


@hydra.main(version_base=None, config_name="direct_paper_analysis")
def main(cfg) -> None:
    hydra_cfg = HydraConfig.get()
    run(recipe_config(cfg), Path(hydra_cfg.runtime.output_dir), explicit_fields(hydra_cfg.overrides.task, "cgan.data"))


if __name__ == "__main__":
    main()
