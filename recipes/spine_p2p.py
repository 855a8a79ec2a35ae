"""Point-to-point spine motions planned in TFS space: P2POSC (Figs. F_OSC_Mark, F_OSC_Flex,
F_OSC_Ext) and P2PREG (Fig. F_REG), on MyoTorso; the controllers (rise, cgan_z0, direct) produce
virtual-DoF torques and computed muscle control the activations, as in recipes/spine.py.

The desired marker positions (the two C7 markers: at the start, and at the final point, given
here as the markers of ``final_posture`` or explicitly as ``final_markers``) are turned into
joint space by the markers' inverse kinematics (pytorch-kinematics), the trajectory is planned
in TFS space (eq:cost_TP ... eq:cons_sym_TP: least velocity, MyoTorso's range of motion, an
obstacle in joint space kept at a distance by DCCP, zero sine terms), and tracked. P2POSC
reaches the final point at T / 2 and returns, every T = 5 s; P2PREG reaches it after 5 s (a plan
of period 10 s, its first half) and holds it (the controllers' label C_xd is then the constant
posture's). The CGAN controllers use a CGAN trained on point-to-point plans and holds of spines
with sampled masses and loads (``cgan_data.point_to_point``), trained and cached on first use.

    python recipes/spine_p2p.py                      # P2POSC, defaults
    python recipes/spine_p2p.py mode=P2PREG
    python recipes/spine_p2p.py final_posture=[-1.0,0.2,0.2] plan.obstacle=null

Outputs (in the Hydra run folder): F_OSC_Mark.png, F_OSC_Flex.png, F_OSC_Ext.png (P2POSC) or
F_REG.png (P2PREG), F_<mode>_q.png, table_<mode>.md, <mode>.json, log_<mode>_<controller>.pt.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path

from metarl import keys
from metarl.analysis.metrics import write_json
from metarl.analysis.plotting import plot_activations, plot_marker_paths, plot_tracking
from metarl.analysis.run_logging import LoggerConfig, log_run, summary_means
from metarl.analysis.sweeps import config_record, recipe_defaults, store_recipe
from metarl.config_check import recipe_config
from metarl.data.spine_steady_state import PointToPointRanges, SpineSteadyStateDataConfig
from metarl.envs.reference import ReferenceConfig
from metarl.envs.spine import SPINE_DOFS, SpineModelConfig, build_spine_model, muscle_group, virtual_jacobian
from metarl.envs.spine_env import ACTIVATION, MARKER_SITES, MARKERS, SpineEnvConfig
from metarl.fourier import to_offset_cos_sin
from metarl.loop.experiment import save_log, validate_names
from metarl.loop.fused.spine import run_spine_loop, spine_engine
from metarl.loop.registry import spine_controllers
from metarl.loop.rollout import LOG_KEYS
from metarl.loop.spine import SpineCGANSourceConfig, SpineGainsConfig, make_spine_loop, spine_gains_with_cgan
from metarl.planning.marker_ik import MarkerIK, MarkerKinematics
from metarl.planning.tfs_planning import TrajectoryPlanConfig, plan_tfs
from metarl.plugins import WithPlugins

log = logging.getLogger("spine_p2p")
MODES = ("P2POSC", "P2PREG")
FLEXORS = ("rect_abd", "EO", "IO")
EXTENSORS = ("IL", "LTpT", "LTpL", "MF", "QL")


@dataclass
class SpineP2PRecipe(WithPlugins):
    """Configuration of the point-to-point spine recipe."""

    defaults: list = field(default_factory=recipe_defaults)
    """Hydra's defaults list: sweeps (-m) run through the joblib launcher (hydra/launcher=ray_cluster for a Ray
    cluster)"""
    mode: str = "P2POSC"
    """P2POSC (to the final point and back every period) or P2PREG (to the final point, then hold)"""
    final_posture: list[float] = field(default_factory=lambda: [-1.0, 0.15, 0.1])
    """virtual-DoF posture (rad) whose markers are the final point (flexion is negative)"""
    final_markers: list[list[float]] | None = None
    """the final marker positions (m, world frame, one row per C7 marker); None = those of final_posture"""
    plan: TrajectoryPlanConfig = field(
        default_factory=lambda: TrajectoryPlanConfig(obstacle=[-0.5, 0.12, 0.02], obstacle_distance=0.0225)
    )
    """the TFS planner (n_x 3, T = 5 s; an obstacle in joint space at 0.15 rad distance; MyoTorso's range of motion is
    added)"""
    reg_reach_time: float = 5.0
    """P2PREG: the final point is reached at this time (the paper: 5 s; the plan's period is twice it)"""
    t_final: float = 10.0
    """simulated time (s)"""
    controllers: list[str] = field(default_factory=lambda: ["rise", "direct_paper", "direct"])
    """controllers to run on the same plan (rise, cgan_z0, direct); the last one's activations are drawn"""
    gains: SpineGainsConfig = field(default_factory=SpineGainsConfig)
    """RISE, the direct approach, CMC and the CGAN checkpoint (None = train and cache the point-to-point CGAN)"""
    cgan: SpineCGANSourceConfig = field(
        default_factory=lambda: SpineCGANSourceConfig(
            data=SpineSteadyStateDataConfig(point_to_point=PointToPointRanges())
        )
    )
    """the spine's CGAN trained and cached when gains.cgan_checkpoint is None (data, network, training, cache)"""
    log_every: int = 5
    """keep every n-th control period in the log and figures"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """per-step scalars and figures (wandb offline by default)"""
    engine: str = "auto"
    """closed loop: modules, fused or auto (metarl.loop.fused.engine: fused where it runs, else modules); the same
    numbers"""
    progress: bool = True
    """show a progress bar"""


store_recipe("spine_p2p", SpineP2PRecipe)


def reference_from_coeffs(C: np.ndarray, period: float) -> ReferenceConfig:
    """The planned coefficients [a0, a_k, b_k] (kernel [1/2, cos, sin]) as a ReferenceConfig."""
    return ReferenceConfig(*to_offset_cos_sin(C), omega=2 * math.pi / period)


def check(cfg: SpineP2PRecipe) -> None:
    """The config's checks before the spine's model is built (the final markers' shape is checked against it in run)."""
    if cfg.mode not in MODES:
        raise ValueError(f"unknown mode {cfg.mode!r}; choose one of {MODES}")
    validate_names(cfg.controllers, spine_controllers(), "controllers")
    for c in cfg.controllers:
        spine_engine(cfg.engine, c, cfg.gains)
    n = len(SPINE_DOFS)
    if len(cfg.final_posture) != n:
        raise ValueError(f"final_posture needs {n} entries ({', '.join(SPINE_DOFS)}), got {cfg.final_posture}")
    if cfg.plan.obstacle is not None and len(cfg.plan.obstacle) != n:
        raise ValueError(f"plan.obstacle needs {n} entries (a posture), got {cfg.plan.obstacle}")
    for name in ("offset", "cos", "sin"):
        v = getattr(cfg.cgan.data.reference, name)
        if len(v) != n:
            raise ValueError(f"cgan_data.reference.{name} needs {n} entries (one per virtual DoF), got {v}")
    cfg.gains.direct_paper.check_joints(n)
    make_spine_loop(
        SpineEnvConfig(batch_size=1), "rise", cfg.gains
    )  # RISE's lengths, the refresh, CMC, before any training
    reach = cfg.reg_reach_time if cfg.mode == "P2PREG" else cfg.plan.period / 2
    if not (math.isfinite(cfg.t_final) and cfg.t_final > reach) or cfg.log_every < 1 or not cfg.reg_reach_time > 0:
        raise ValueError(
            f"t_final must exceed the time the final point is reached ({reach} s), log_every >= 1, reg_reach_time > 0; "
            f"got {cfg.t_final}, {cfg.log_every}, {cfg.reg_reach_time}"
        )
    cfg.logger.check_rate(cfg.log_every)


def run(cfg: SpineP2PRecipe, out: Path) -> dict:
    check(cfg)
    from myo_sim.build.compose import build_spec

    model = build_spine_model(SpineModelConfig())
    J = virtual_jacobian(model)
    fk = MarkerKinematics(
        build_spec("myotorso").to_xml(), J, [model.joint(i).name for i in range(model.njnt)], list(MARKER_SITES)
    )
    ranges = np.array([model.jnt_range[model.joint(name).id] for name in SPINE_DOFS])  # MyoTorso's range of motion
    q0 = np.zeros(3)  # upright: the start markers are those of q_v = 0
    with torch.no_grad():
        final = (
            fk(torch.tensor([cfg.final_posture], dtype=torch.float64))
            if cfg.final_markers is None
            else torch.tensor([cfg.final_markers], dtype=torch.float64)
        )
    if final.shape != (1, len(MARKER_SITES), 3):
        raise ValueError(f"final_markers needs {len(MARKER_SITES)} rows of 3 coordinates, got {cfg.final_markers}")
    qf, residual = MarkerIK(fk)(final)
    if float(residual[0]) > 1e-4:
        raise ValueError(
            f"the final markers are out of reach: the closest posture leaves them {float(residual[0]):.4f} m away"
        )
    qf = qf[0].numpy()
    period = 2 * cfg.reg_reach_time if cfg.mode == "P2PREG" else cfg.plan.period
    plan_cfg = dataclasses.replace(
        cfg.plan,
        period=period,
        q_min=cfg.plan.q_min or ranges[:, 0].tolist(),
        q_max=cfg.plan.q_max or ranges[:, 1].tolist(),
    )
    C, report = plan_tfs(q0, qf, plan_cfg)
    env_cfg = SpineEnvConfig(
        reference=reference_from_coeffs(C, plan_cfg.period),
        t_final=cfg.t_final,
        hold_after=plan_cfg.period / 2 if cfg.mode == "P2PREG" else None,
    )
    make_spine_loop(
        dataclasses.replace(env_cfg, t_final=env_cfg.control_dt), "rise", cfg.gains
    )  # gain errors before any training
    for c in cfg.controllers:
        spine_engine(cfg.engine, c, cfg.gains)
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
    out.mkdir(parents=True, exist_ok=True)
    summaries, logs = {}, {}
    for name in cfg.controllers:
        trajectory, env, _ = run_spine_loop(
            env_cfg,
            name,
            gains,
            cfg.engine,
            log_keys=(*LOG_KEYS, ACTIVATION, MARKERS),
            progress=cfg.progress,
            desc=f"{cfg.mode} {name}",
            partial_log_path=out / f"partial_log_{cfg.mode}_{name}.pt",
        )
        summaries[name], desired_markers = summarise(trajectory, fk, cfg, plan_cfg, env, qf, report)
        logs[name] = trajectory[:, :: cfg.log_every]
        save_log(logs[name], out / f"log_{cfg.mode}_{name}.pt", cfg.log_every)
    names = [env._base.actuator(int(i)).name for i in env.muscles]
    last = cfg.controllers[-1]
    decimated = logs[last]
    plot_tracking(logs, out / f"F_{cfg.mode}_q.png", title=f"{cfg.mode}: the virtual DoF against the plan")
    if cfg.mode == "P2POSC":
        plot_marker_paths(
            decimated[MARKERS][0].numpy(),
            desired_markers[:: cfg.log_every].numpy(),
            list(MARKER_SITES),
            out / "F_OSC_Mark.png",
            title=f"P2POSC ({last}): the C7 markers, desired (dashed) and tracked; final point at T/2 = "
            f"{plan_cfg.period / 2:g} s",
        )
        for fig, groups, label in (("F_OSC_Flex", FLEXORS, "flexors"), ("F_OSC_Ext", EXTENSORS, "extensors")):
            cols = [k for k, n in enumerate(names) if muscle_group(n) in groups and n.endswith("_r")]
            plot_activations(
                decimated,
                cols,
                [names[k] for k in cols],
                out / f"{fig}.png",
                title=f"P2POSC ({last}): activations of the right-hand {label}",
            )
    else:
        plot_tracking(
            logs,
            out / "F_REG.png",
            title=f"P2PREG: reach q_f at {plan_cfg.period / 2:g} s and hold",
            events={"q_f reached": plan_cfg.period / 2},
        )
    fmt = lambda v: ", ".join(f"{x:.2f}" for x in v)  # noqa: E731
    cols = " | ".join(cfg.controllers)
    row = lambda label, f: f"| {label} | " + " | ".join(f(summaries[c]) for c in cfg.controllers) + " |\n"  # noqa: E731
    obstacle = lambda s: f"{s['obstacle_distance_min']:.4f}" if s["obstacle_distance_min"] is not None else "–"  # noqa: E731
    text = (
        f"# Spine {cfg.mode}: planned in TFS space, torques -> CMC on MyoTorso\n\n"
        f"Final posture from the markers' IK: {fmt(np.degrees(qf))} deg; plan: {report['status']}, cost "
        f"{report['cost']:.4f}, "
        f"least squared distance to the obstacle {report.get('min_obstacle_distance2', float('nan')):.4f} rad^2 "
        f"(wanted >= {plan_cfg.obstacle_distance:g}).\n\n"
        f"| | {cols} |\n|---|"
        + "---|" * len(cfg.controllers)
        + "\n"
        + row("tracked: least squared distance to the obstacle (rad^2)", obstacle)
        + row(
            "RMS / max tracking error per DoF (deg)", lambda s: f"{fmt(s['rms_error_deg'])} / {fmt(s['max_error_deg'])}"
        )
        + (
            row("RMS tracking error per DoF once q_f is reached (deg)", lambda s: fmt(s["rms_error_deg_after_reach"]))
            if cfg.mode == "P2PREG"
            else ""
        )
        + row("marker RMS / max error (mm)", lambda s: f"{s['marker_rms_mm']:.2f} / {s['marker_max_mm']:.2f}")
        + row(
            "right-hand flexors saturated within 0.25 s of the final point",
            lambda s: str(s["flexors_saturated_near_final_point"]),
        )
    )
    (out / f"table_{cfg.mode}.md").write_text(text)
    write_json(
        {
            "config": config_record(cfg),
            "cgan_checkpoint": gains.cgan_checkpoint,
            "q_f_deg": np.degrees(qf).tolist(),
            "plan": report,
            "summary": summaries,
            "coeffs": C.tolist(),
        },
        out / f"{cfg.mode}.json",
    )
    log_run(
        cfg.logger,
        out,
        f"spine_{cfg.mode}",
        config_record(cfg),
        {f"{cfg.mode}/{n}": lg for n, lg in logs.items()},
        cfg.log_every,
        env.dt,
        sorted(out.glob("F_*.png")),
        {f"{cfg.mode}/{n}": summary_means(s) for n, s in summaries.items()},
    )
    log.info("results in %s\n%s", out, text)
    return summaries


def summarise(trajectory, fk, cfg: SpineP2PRecipe, plan_cfg, env, qf, report) -> tuple[dict, torch.Tensor]:
    t = trajectory[keys.TIME][0, :, 0]
    err = torch.rad2deg(trajectory[keys.POS] - trajectory[keys.REF_POS])[0]
    after_first = t >= plan_cfg.period / 2 if cfg.mode == "P2PREG" else t >= 0
    with torch.no_grad():
        desired_markers = fk(trajectory[keys.REF_POS][0])  # (T, 2, 3)
    marker_err = (trajectory[MARKERS][0] - desired_markers).norm(dim=-1)  # (T, 2) m
    names = [env._base.actuator(int(i)).name for i in env.muscles]
    flexors = [k for k, n in enumerate(names) if muscle_group(n) in FLEXORS and n.endswith("_r")]
    near_end = (t % plan_cfg.period - plan_cfg.period / 2).abs() < 0.25
    return {
        "rms_error_deg": err.pow(2).mean(0).sqrt().tolist(),
        "max_error_deg": err.abs().max(0).values.tolist(),
        "rms_error_deg_after_reach": err[after_first].pow(2).mean(0).sqrt().tolist() if cfg.mode == "P2PREG" else None,
        "marker_rms_mm": float(1000 * marker_err.pow(2).mean().sqrt()),
        "marker_max_mm": float(1000 * marker_err.max()),
        "flexors_saturated_near_final_point": int(
            (trajectory[ACTIVATION][0][near_end][:, flexors] >= 0.999).any(0).sum()
        ),
        "obstacle_distance_min": float(
            ((trajectory[keys.POS][0] - torch.tensor(plan_cfg.obstacle, dtype=torch.float64)) ** 2).sum(-1).min()
        )
        if plan_cfg.obstacle
        else None,
    }, desired_markers


@hydra.main(version_base=None, config_name="spine_p2p")
def main(cfg) -> None:
    run(recipe_config(cfg), Path(HydraConfig.get().runtime.output_dir))


if __name__ == "__main__":
    main()
