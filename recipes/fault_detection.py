"""The conditional discriminator as a fault detector: Fig. F_Fault_Curve and a measured detector.

The paper's scenario: the RISE loop on the Table 2 plant (the CGAN trained on +-50 %
uncertainty), the arm overloaded by +60 % of the second link's mass at 18 s; the filtered
discriminator verdict against the ideal band [0.45, 0.55], and the detection delay.

Beyond the paper: ``study.n_healthy`` random healthy plants within the training range and
``study.n_per_fault`` random plants for each fault (payload +40 ... +100 %, friction x3,
actuator effectiveness -30 %, a sensor bias), all with the same fault time: false-alarm rate,
detection rate and delay per fault, for the paper's band and for a band centred on each
plant's own verdict at the end of the transient (``center=learned``), and ROC curves over the
band's width.

    python recipes/fault_detection.py                              # defaults
    python recipes/fault_detection.py detector.filter_tau=2 detector.hold=1
    python recipes/fault_detection.py study.n_healthy=0            # the paper's scenario only
    python recipes/fault_detection.py -m detector.arm_time=5,8,12  # a Hydra sweep

Outputs (in the Hydra run folder): F_Fault_Curve.png, F_Fault_ROC.png, F_Fault_Scores.png
(filtered verdicts of the study's runs), table_fault.md, fault.json, log_scenario_*.pt.
Without gains.cgan_checkpoint the CGAN of the manipulator recipe is trained (~2 min) or taken
from its cache.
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
from metarl.analysis.fault_study import FAULT_CASES, detection_summary, fault_cases, roc_curves, wilson_interval
from metarl.analysis.metrics import MetricsConfig, write_json
from metarl.analysis.plotting import plot_fault_curve, plot_fault_roc, plot_fault_scores
from metarl.analysis.run_logging import LoggerConfig, log_run
from metarl.analysis.sweeps import config_record, explicit_fields, store_recipe
from metarl.config_check import recipe_config, settings_named
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.faults import FaultConfig
from metarl.envs.presets import arm_recipe_defaults, store_plant_presets
from metarl.loop.controllers import CONTROLLERS, GainsConfig, make_closed_loop, make_policy
from metarl.loop.experiment import run_jobs, save_log, validate_names
from metarl.modules.fault_detector import FaultDetectorConfig
from metarl.modules.rise import RISEConfig
from metarl.plugins import WithPlugins
from metarl.training.cgan import CGANSourceConfig, cgan_for_envs

log = logging.getLogger("fault_detection")


@dataclass
class FaultStudyConfig:
    """Healthy and faulty random plants (beyond the paper's single run)."""

    n_healthy: int = 100
    """healthy random plants within the training range (0 = skip the study)"""
    n_per_fault: int = 25
    """random plants per fault case"""
    cases: list[str] = field(default_factory=lambda: list(FAULT_CASES))
    """fault cases (payload40, payload60, payload80, payload100, friction3, actuator30, sensor_bias)"""
    sensor_bias: list[float] = field(default_factory=lambda: [0.05, 0.05])
    """offset (rad) of the measured positions in the sensor_bias case"""
    uncertainty_pct: float = 50.0
    """the plants are uniform within +-p % of nominal (the CGAN's training range)"""
    seed: int = 11
    """seed of the plant draws (case i uses seed + 1 + i, the healthy plants seed)"""
    backend: str = "torch"
    """physics of the batched study runs"""


@dataclass
class FaultDetectionRecipe(WithPlugins):
    """Configuration of the fault-detection recipe."""

    defaults: list = field(default_factory=arm_recipe_defaults)
    """Hydra's defaults list: the plant preset (plant=<name>: a standard arm of metarl/conf/plant; table2, the paper's,
    by default), sweeps (-m) through the joblib launcher (hydra/launcher=ray_cluster for a Ray cluster)"""
    env: TrackingEnvConfig = field(
        default_factory=lambda: TrackingEnvConfig(
            uncertainty_pct=0.0, t_final=30.0, fault=FaultConfig(kind="payload", time=18.0, payload_frac=0.6)
        )
    )
    """the paper's scenario: the Table 2 plant, +60 % of m2 at 18 s"""
    controller: str = "rise"
    """the watched closed loop (the paper: RISE)"""
    gains: GainsConfig = field(default_factory=lambda: GainsConfig(rise=RISEConfig(k=100.0, beta=100.0)))
    """controller gains; the paper gives none for this figure, and Table 3's RISE alone (k 20,
    beta 0) tracks with ~0.4 rad of error, so its control is far from any steady-state control
    (the discriminator then says ~0.45 whatever the plant, measured); k 100, beta 100 track to ~0.05 rad"""
    detector: FaultDetectorConfig = field(default_factory=FaultDetectorConfig)
    """band, filter, hold and arming time of the detector"""
    study: FaultStudyConfig = field(default_factory=FaultStudyConfig)
    """the measured detector"""
    roc_points: int = 101
    """band half-widths of the ROC curves (0.5 / roc_points ... 0.5)"""
    cgan: CGANSourceConfig = field(default_factory=CGANSourceConfig)
    """the CGAN trained and cached when gains.cgan_checkpoint is not given (data, network, training, cache, family)"""
    log_every: int = 10
    """keep every n-th control period in the logs (the ROC reads the kept entries)"""
    workers: int = 2
    """simulations run side by side in this many processes"""
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    """per-step scalars of the scenario's two runs (incl. the discriminator's verdict) and the figures (wandb offline
    by default)"""
    progress: bool = True
    """show a progress bar"""


store_plant_presets()
store_recipe("fault_detection", FaultDetectionRecipe)


def check(cfg: FaultDetectionRecipe, explicit: frozenset[str] = frozenset()) -> dict:
    """Validate everything before simulating; returns the env config of every run."""
    validate_names([cfg.controller], CONTROLLERS, "controller")
    st = cfg.study
    if st.n_healthy < 0 or st.n_per_fault < 1 or not 0 <= st.uncertainty_pct < 100:
        raise ValueError(f"study needs n_healthy >= 0, n_per_fault >= 1, 0 <= uncertainty_pct < 100, got {st}")
    if st.n_healthy:
        validate_names(st.cases, FAULT_CASES, "fault cases")
    if cfg.env.fault.kind == "none":
        raise ValueError("env.fault.kind is none: the scenario needs a fault (e.g. env.fault.kind=payload)")
    if cfg.roc_points < 2 or cfg.log_every < 1 or cfg.workers < 1:
        raise ValueError(
            f"roc_points >= 2, log_every >= 1, workers >= 1 needed, got {cfg.roc_points}, {cfg.log_every}, "
            f"{cfg.workers}"
        )
    cfg.logger.check_rate(cfg.log_every)
    if cfg.detector.score_every % cfg.log_every:
        raise ValueError(
            f"log_every = {cfg.log_every} must divide detector.score_every = {cfg.detector.score_every} (the study "
            "re-reads every verdict)"
        )
    if cfg.detector.arm_time >= cfg.env.fault.time:
        raise ValueError(
            f"detector.arm_time = {cfg.detector.arm_time} s must come before the fault at {cfg.env.fault.time} s"
        )
    runs = {
        "scenario_fault": cfg.env,
        "scenario_healthy": dataclasses.replace(cfg.env, fault=dataclasses.replace(cfg.env.fault, kind="none")),
    }
    if st.n_healthy:
        base = dataclasses.replace(cfg.env, uncertainty_pct=st.uncertainty_pct, backend=st.backend)
        runs["healthy"] = dataclasses.replace(
            base, batch_size=st.n_healthy, seed=st.seed, fault=dataclasses.replace(cfg.env.fault, kind="none")
        )
        for i, (case, fault) in enumerate(fault_cases(st.cases, cfg.env.fault.time, st.sensor_bias).items()):
            runs[case] = dataclasses.replace(base, batch_size=st.n_per_fault, seed=st.seed + 1 + i, fault=fault)
    with settings_named("env", cfg.env):  # env errors before any training, the scenario's named by their setting
        envs = [TrackingEnv(runs["scenario_fault"]), TrackingEnv(runs["scenario_healthy"])]
    envs += [TrackingEnv(env_cfg) for case, env_cfg in runs.items() if not case.startswith("scenario_")]
    if not CONTROLLERS[cfg.controller].needs_cgan:
        make_policy(cfg.controller, envs[0], cfg.gains, cfg.progress)  # and the controller's gains
    source = dataclasses.replace(cfg.cgan, cache=to_absolute_path(cfg.cgan.cache))
    path, data = cgan_for_envs(
        envs, source, cfg.gains.cgan_checkpoint, explicit, cfg.progress
    )  # the family checked before training
    cfg.cgan = dataclasses.replace(cfg.cgan, data=data)
    cfg.gains = dataclasses.replace(cfg.gains, cgan_checkpoint=path)
    for env in envs:
        make_closed_loop(
            cfg.controller, env, cfg.gains, cfg.detector, cfg.progress
        )  # builds every module: bad gains fail here
    return runs


def run(cfg: FaultDetectionRecipe, out: Path, explicit: frozenset[str] = frozenset()) -> dict:
    runs = check(cfg, explicit)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(
        names=[cfg.controller],
        gains=cfg.gains,
        metrics=MetricsConfig(),
        progress=cfg.progress,
        out_dir=out,
        log_every=cfg.log_every,
        fault_detector=cfg.detector,
    )
    done = run_jobs([dict(env_cfg=env_cfg, tag=name, **common) for name, env_cfg in runs.items()], cfg.workers)
    logs = {name: d[cfg.controller][0] for name, d in zip(runs, done)}
    dt_log = cfg.env.control_dt * cfg.log_every
    t_fault = cfg.env.fault.time
    for name in ("scenario_fault", "scenario_healthy"):
        save_log(logs[name], out / f"log_{name}.pt", cfg.log_every)
    alarm = float(logs["scenario_fault"][keys.FAULT_TIME][0, -1, 0])
    healthy_alarm = float(logs["scenario_healthy"][keys.FAULT_TIME][0, -1, 0])
    delay = alarm - t_fault if math.isfinite(alarm) and alarm >= t_fault else math.nan
    plot_fault_curve(
        logs["scenario_fault"],
        logs["scenario_healthy"],
        cfg.detector,
        t_fault,
        out / "F_Fault_Curve.png",
        title=f"{cfg.controller} on the Table 2 plant: {describe(cfg.env.fault)} at {t_fault:g} s",
    )
    scenario = {
        "alarm_time_s": alarm,
        "delay_s": delay,
        "healthy_alarm_time_s": healthy_alarm,
        "filtered_before_fault": float(
            logs["scenario_fault"][keys.FAULT_FILTERED][0, int((t_fault - 0.5) / dt_log), 0]
        ),
        "filtered_at_end": float(logs["scenario_fault"][keys.FAULT_FILTERED][0, -1, 0]),
    }
    text = (
        f"# Fault detection with the conditional discriminator\n\n## The paper's scenario (Fig. F_Fault_Curve)\n\n"
        f"{cfg.controller} (k {cfg.gains.rise.k:g}, beta {cfg.gains.rise.beta:g}) on the Table 2 plant, "
        f"{describe(cfg.env.fault)} at {t_fault:g} s; "
        f"band {cfg.detector.band}, filter tau {cfg.detector.filter_tau:g} s, hold {cfg.detector.hold:g} s, armed at "
        f"{cfg.detector.arm_time:g} s.\n\n"
        f"| | value |\n|---|---|\n| filtered verdict 0.5 s before the fault | {scenario['filtered_before_fault']:.3f} "
        "|\n"
        f"| filtered verdict at the end | {scenario['filtered_at_end']:.3f} |\n| alarm time (s) | {alarm:.2f} |\n"
        f"| detection delay (s) | {delay:.2f} |\n| alarm on the same plant without the fault | "
        f"{'none' if not math.isfinite(healthy_alarm) else f'{healthy_alarm:.2f} s'} |\n"
    )
    study = None
    if cfg.study.n_healthy:
        traces = {
            name: (lg[keys.FAULT_FILTERED][..., 0], lg[keys.TIME][0, :, 0])
            for name, lg in logs.items()
            if not name.startswith("scenario")
        }
        omega = cfg.env.reference.omega
        in_range = {
            name: faulty_plants_in_range(runs[name], cfg.study.uncertainty_pct)
            for name in traces
            if runs[name].fault.kind in ("payload", "friction")
        }
        study = {}
        for center in ("band", "learned"):
            det = dataclasses.replace(cfg.detector, center=center)
            study[center] = detection_summary(traces, det, cfg.env.control_dt, omega, t_fault, in_range)
        half_widths = torch.linspace(0.5 / cfg.roc_points, 0.5, cfg.roc_points).tolist()
        roc = {
            center: roc_curves(
                traces,
                dataclasses.replace(cfg.detector, center=center),
                cfg.env.control_dt,
                omega,
                t_fault,
                half_widths,
            )
            for center in ("band", "learned")
        }
        plot_fault_roc(
            roc, half_width=0.5 * (cfg.detector.band[1] - cfg.detector.band[0]), path=out / "F_Fault_ROC.png"
        )
        plot_fault_scores(traces, cfg.detector, t_fault, out / "F_Fault_Scores.png")
        text += study_table(cfg, study)
        study["roc"] = roc
    (out / "table_fault.md").write_text(text)
    config = config_record(cfg)
    write_json({"config": config, "scenario": scenario, "study": study}, out / "fault.json")
    log_run(
        cfg.logger,
        out,
        "fault_detection",
        config,
        {name: logs[name] for name in ("scenario_fault", "scenario_healthy")},
        cfg.log_every,
        cfg.env.control_dt,
        sorted(out.glob("F_*.png")),
        {"scenario": {k: {"mean": v} for k, v in scenario.items()}},
    )
    log.info("results in %s\n%s", out, text)
    return {"scenario": scenario, "study": study}


def faulty_plants_in_range(env_cfg: TrackingEnvConfig, pct: float) -> torch.Tensor:
    """(B,) bool: the plant's parameters once the fault is present are inside the training box."""
    env = TrackingEnv(env_cfg)
    params = env.fault.params(env.base_params)
    lo, hi = env.nominal * (1 - pct / 100), env.nominal * (1 + pct / 100)
    return ((params >= lo - 1e-12) & (params <= hi + 1e-12)).all(-1)


def describe(fault: FaultConfig) -> str:
    return {
        "payload": f"+{100 * fault.payload_frac:.0f} % of m2",
        "friction": f"friction x{fault.friction_factor:g}",
        "actuator": f"actuator effectiveness -{100 * fault.actuator_loss:.0f} %",
        "sensor_bias": f"sensor bias {fault.sensor_bias} rad",
        "none": "no fault",
    }[fault.kind]


def study_table(cfg: FaultDetectionRecipe, study: dict) -> str:
    st, det = cfg.study, cfg.detector
    text = (
        f"\n## The measured detector\n\n{st.n_healthy} healthy plants and {st.n_per_fault} plants per fault within "
        f"+-{st.uncertainty_pct:g} % "
        f"(seed {st.seed}, {st.backend} backend), fault at {cfg.env.fault.time:g} s, run to {cfg.env.t_final:g} s; "
        "detector as above. "
        "Rates with 95 % Wilson intervals. A faulty run alarmed before the fault counts as a false alarm, not a "
        "detection. "
        "In range: the faulty plant's parameters are still inside the training box (parameter faults only).\n"
    )
    for center, rows in study.items():
        title = {
            "band": f"the paper's band {det.band}",
            "learned": f"the band's width around each plant's verdict at {det.arm_time:g} s (center=learned)",
        }[center]
        text += (
            f"\n### {title}\n\n| case | runs | false alarm (healthy: any; faulty: before the fault) | detected | delay "
            "median (s) | delay IQR (s) | detected in range | detected out of range | verdict at arming: median [5-95 "
            "%] | median abs change to the end |\n"
            "|---|---|---|---|---|---|---|---|---|---|\n"
        )
        for case, r in rows.items():
            text += (
                f"| {case} | {r['runs']} | {fmt_rate(r['early'], r['runs'])} | "
                f"{fmt_rate(r['detected'], r['runs']) if case != 'healthy' else '–'} | "
                f"{fmt_time(r['delay_median'])} | {fmt_time(r['delay_q25'])}–{fmt_time(r['delay_q75'])} | "
                f"{fmt_rate(r['detected_in'], r['in_range']) if 'in_range' in r else '–'} | "
                f"{fmt_rate(r['detected_out'], r['runs'] - r['in_range']) if 'in_range' in r else '–'} | "
                f"{r['verdict_median']:.3f} [{r['verdict_q05']:.3f}–{r['verdict_q95']:.3f}] | {r['shift_median']:.3f} "
                "|\n"
            )
    return text


def fmt_time(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.2f}"


def fmt_rate(k: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {k / n:.2f} [{lo:.2f}, {hi:.2f}]"


@hydra.main(version_base=None, config_name="fault_detection")
def main(cfg) -> None:
    hydra_cfg = HydraConfig.get()
    run(recipe_config(cfg), Path(hydra_cfg.runtime.output_dir), explicit_fields(hydra_cfg.overrides.task, "cgan.data"))


if __name__ == "__main__":
    main()
