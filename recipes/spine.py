"""The lumbar spine (MyoTorso): flexion-extension to 50 deg and back, an unknown load after 8 s.

Figs. F_FE_q (the virtual DoF against the reference), F_FE_Flex and F_FE_Ext (activations of
the right-hand flexors and extensors). The controller produces virtual-DoF torques and computed
muscle control (static optimisation, metarl/modules/cmc.py) turns them into the activations of
the paper's 162 muscles. So far the controller is RISE alone (the CGAN steady-state policy and
its Meta-RL adaptation on spine data are the next part of issue 6).

    python recipes/spine.py                                  # defaults
    python recipes/spine.py env.load_force=[0,0,-200] env.batch_size=4 env.uncertainty_pct=20
    python recipes/spine.py -m gains.k=100,300               # a Hydra sweep

Outputs (in the Hydra run folder): table_spine.md, spine.json, F_FE_q.png, F_FE_Flex.png,
F_FE_Ext.png, log_spine.pt (torch.load(weights_only=True)).
"""

from __future__ import annotations

import dataclasses
import logging
import time
import math
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from metarl import keys
from metarl.envs.spine import muscle_group
from metarl.envs.spine_env import ACTIVATION, SpineEnvConfig
from metarl.experiment import save_log
from metarl.metrics import write_json
from metarl.modules.cmc import CMC_TORQUE, CMCConfig
from metarl.modules.rise import RISEConfig
from metarl.plotting import plot_activations, plot_tracking
from metarl.rollout import LOG_KEYS, run_closed_loop
from metarl.spine_loop import SPINE_RISE, make_spine_loop

log = logging.getLogger("spine")

FLEXORS = ("rect_abd", "EO", "IO")
EXTENSORS = ("IL", "LTpT", "LTpL", "MF", "QL")


@dataclass
class SpineRecipe:
    """Configuration of the spine recipe."""

    env: SpineEnvConfig = field(default_factory=lambda: SpineEnvConfig(t_final=12.0, load_time=8.0))
    """the spines, the reference (flexion to 50 deg and back, 1.5 s) and the load (100 N down at the torso from 8 s)"""
    gains: RISEConfig = field(default_factory=lambda: dataclasses.replace(SPINE_RISE))
    """RISE on the 3 virtual DoF (the paper gives no spine gains; k 300, beta 50, alpha 10, lambda0 10 measured to track)"""
    cmc: CMCConfig = field(default_factory=CMCConfig)
    """the static optimisation"""
    recovery_tol_deg: float = 2.0
    """recovered once the flexion-extension error stays below this (deg)"""
    log_every: int = 5
    """keep every n-th control period in the log and figures (metrics use every period)"""
    progress: bool = True
    """show a progress bar"""


ConfigStore.instance().store(name="spine", node=SpineRecipe)


def run(cfg: SpineRecipe, out: Path) -> dict:
    if cfg.log_every < 1 or not (math.isfinite(cfg.recovery_tol_deg) and cfg.recovery_tol_deg > 0):
        raise ValueError(f"log_every >= 1 and recovery_tol_deg > 0 needed, got {cfg.log_every}, {cfg.recovery_tol_deg}")
    loop, policy = make_spine_loop(cfg.env, cfg.gains, cfg.cmc)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    trajectory = run_closed_loop(loop, policy, log_keys=(*LOG_KEYS, ACTIVATION, CMC_TORQUE, ("spine", "markers")), progress=cfg.progress,
                                 desc="spine", partial_log_path=out / "partial_log_spine.pt")
    real_time = cfg.env.t_final / (time.perf_counter() - t0)
    env = loop.base_env
    t = trajectory[keys.TIME][0, :, 0]
    err = torch.rad2deg(trajectory[keys.POS] - trajectory[keys.REF_POS])  # (B, T, 3)
    fe = err[..., 0]
    summary = {"rms_fe_deg_before_load": None, "rms_fe_deg_after": None, "recovery_s": None}
    t_load = cfg.env.load_time
    period = 2 * math.pi / env.reference.omega
    if t_load is not None:
        before = (t >= t_load - period) & (t < t_load)
        summary["rms_fe_deg_before_load"] = fe[:, before].pow(2).mean(-1).sqrt().tolist()
        outside = (t >= t_load) & (fe.abs() > cfg.recovery_tol_deg).any(0)
        last = int(outside.nonzero().max()) if bool(outside.any()) else None
        summary["recovery_s"] = 0.0 if last is None else float(t[last] - t_load)
        reconverged = t >= (t_load if last is None else float(t[last]))
        summary["rms_fe_deg_after"] = fe[:, reconverged].pow(2).mean(-1).sqrt().tolist()
    else:
        summary["rms_fe_deg_after"] = fe[:, t >= period].pow(2).mean(-1).sqrt().tolist()
    summary["max_other_dof_error_deg"] = float(err[:, t >= period, 1:].abs().max())
    summary["saturated_muscles_max"] = int((trajectory[ACTIVATION] >= 0.999).sum(-1).max())
    names = [env._base.actuator(int(i)).name for i in env.muscles]
    decimated = trajectory[:, :: cfg.log_every]
    logs = {"RISE + CMC": decimated}
    events = {"load": t_load} if t_load is not None else {}
    plot_tracking(logs, out / "F_FE_q.png", title="flexion-extension: the virtual DoF (negative flex_extension = flexion)", events=events)
    for fig, groups, label in (("F_FE_Flex", FLEXORS, "flexors"), ("F_FE_Ext", EXTENSORS, "extensors")):
        cols = [k for k, n in enumerate(names) if muscle_group(n) in groups and n.endswith("_r")]
        plot_activations(decimated, cols, [names[k] for k in cols], out / f"{fig}.png", title=f"activations of the right-hand {label}", events=events)
    save_log(decimated, out / "log_spine.pt", cfg.log_every)
    text = ("# Spine: flexion-extension to 50 deg and back (1.5 s), RISE + CMC on MyoTorso (162 muscles)\n\n"
            f"Load {cfg.env.load_force} N at the torso from {t_load} s; {cfg.env.batch_size} plant(s), uncertainty +-{cfg.env.uncertainty_pct:g} %.\n\n"
            "| | value |\n|---|---|\n"
            f"| FE RMS error over the period before the load (deg) | {fmt(summary['rms_fe_deg_before_load'])} |\n"
            f"| FE RMS error once re-converged (deg, target <= 2) | {fmt(summary['rms_fe_deg_after'])} |\n"
            f"| recovery after the load (s, target <= 1.5; error back within {cfg.recovery_tol_deg:g} deg for good) | {summary['recovery_s']} |\n"
            f"| max error of lateral bending / axial rotation (deg) | {summary['max_other_dof_error_deg']:.3f} |\n"
            f"| most muscles saturated at once | {summary['saturated_muscles_max']} |\n"
            f"| closed loop (CMC included) speed | {real_time:.2f}x real time (target >= 5x) |\n")
    (out / "table_spine.md").write_text(text)
    write_json({"config": OmegaConf.to_container(OmegaConf.structured(cfg)), "summary": summary, "real_time_factor": real_time}, out / "spine.json")
    log.info("results in %s\n%s", out, text)
    return summary


def fmt(values) -> str:
    if values is None:
        return "–"
    return ", ".join(f"{v:.2f}" for v in values)


@hydra.main(version_base=None, config_name="spine")
def main(cfg) -> None:
    run(OmegaConf.to_object(cfg), Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
