"""The benchmark's named tasks: ``metarl/conf/scenario/<name>.yaml``, one documented task each.

A scenario names a plant family (an arm preset and its uncertainty), how the references are drawn (the paper's, or one
per plant at random within the CGAN's ranges, seeded), the events (a payload step, a disturbance, a fault such as a
friction change), x(0), the sensor and actuator models, and the regulator's gains when they differ from Table 3's.
:func:`scenario_env_config` turns it into the TrackingEnvConfig of a batch of its plants.

The ``paper_*`` scenarios keep the paper's gains and family, as the paper has them (the oracle does not hold a third of
a +-50 % family with them: docs/benchmark.md); every other scenario is designed to be well posed: its gains hold its
family under the oracle (RISE plus the true plant's inverse dynamics).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from metarl.data.family import draw_references
from metarl.data.steady_state import TrajectoryRanges
from metarl.envs import TrackedReferenceConfig, TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.envs.faults import FaultConfig
from metarl.envs.presets import preset_params
from metarl.envs.sensing import ActuatorConfig, SensorConfig
from metarl.modules.rise import RISEConfig

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "conf" / "scenario"
REFERENCE_DRAWS = ("paper", "random")


@dataclass
class ScenarioConfig:
    """A benchmark task (see the module docstring)."""

    description: str = ""
    """what the task is and why, in a sentence or two"""
    plant: str = "table2"
    """the arm: a preset of metarl/conf/plant (its nominal parameters)"""
    uncertainty_pct: float = 50.0
    """every uncertain parameter uniform within +-p % of the preset's nominal"""
    references: str = "paper"
    """paper (the paper's x_d for every plant) or random (one per plant within the CGAN's reference ranges, on the
    paper's omega)"""
    reference: TrackedReferenceConfig = field(default_factory=TrackedReferenceConfig)
    """the paper's reference by default; with recording.rate_hz > 0 (or samples) known only as samples, its controllers
    encoding it online (references must then be paper)"""
    reference_seed: int = 0
    """seed of the random references (offset from the plants' seed, so each population draws its own)"""
    t_final: float = 40.0
    """episode length (s)"""
    events: EventsConfig = field(default_factory=EventsConfig)
    """the payload step and the disturbance (eq5.2)"""
    fault: FaultConfig = field(default_factory=FaultConfig)
    """a change of the plant mid-run (e.g. kind=friction)"""
    x0_on_reference: bool = False
    """start each plant on its reference at rest (else at x = 0, the paper's)"""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """encoder noise, quantisation and the velocity estimate (off: the true state)"""
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    """torque saturation and input delay (off)"""
    rise: RISEConfig = field(default_factory=RISEConfig)
    """the regulator's gains for this family (Table 3's in the paper_* scenarios)"""

    def __post_init__(self):
        if self.references not in REFERENCE_DRAWS:
            raise ValueError(f"scenario references must be one of {REFERENCE_DRAWS}, got {self.references!r}")
        if self.references == "random" and self.reference.sampled:
            raise ValueError("a scenario's sampled reference is every plant's: it needs references=paper")
        if not 0 <= self.uncertainty_pct < 100:
            raise ValueError(f"scenario uncertainty_pct must be in [0, 100), got {self.uncertainty_pct}")


PLUGIN_SCENARIO_DIRS: dict[str, Path] = {}  # the metarl.scenarios plugins' folders, by entry point (metarl.plugins)


def register_scenario_folder(folder: str | Path, plugin: str) -> Path:
    """Add the YAML scenarios of ``folder`` (a plugin's: ``plugin`` names it in errors) to every study's known
    scenarios; a name that a packaged scenario or another plugin already has is refused."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"the scenario plugin {plugin!r} names {folder}, which is not a folder")
    taken = {p.stem: "metarl" for p in SCENARIO_DIR.glob("*.yaml")}
    taken.update(
        {p.stem: other for other, d in PLUGIN_SCENARIO_DIRS.items() if other != plugin for p in d.glob("*.yaml")}
    )
    clash = sorted(name for name in (p.stem for p in folder.glob("*.yaml")) if name in taken)
    if clash:
        raise ValueError(f"the scenario plugin {plugin!r} would redefine {[f'{n} (of {taken[n]})' for n in clash]}")
    PLUGIN_SCENARIO_DIRS[plugin] = folder
    return folder


def _scenario_dirs(extra_dir: str | Path | None) -> list[Path]:
    """Where scenarios are looked up, first match wins: ``extra_dir``, the packaged ones, the plugins'."""
    return ([Path(extra_dir)] if extra_dir else []) + [SCENARIO_DIR, *PLUGIN_SCENARIO_DIRS.values()]


def scenario_names(extra_dir: str | Path | None = None) -> list[str]:
    """The packaged scenarios' names, the plugins' and those of the YAML files in ``extra_dir`` (a user's own tasks)."""
    return sorted({p.stem for d in _scenario_dirs(extra_dir) for p in d.glob("*.yaml")})


def load_scenario(name: str, extra_dir: str | Path | None = None) -> ScenarioConfig:
    """The scenario ``name`` (its YAML over the dataclass: an unknown field is an error naming it), from ``extra_dir``
    first."""
    candidates = [d / f"{name}.yaml" for d in _scenario_dirs(extra_dir)]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise ValueError(f"unknown scenario {name!r}; known: {scenario_names(extra_dir)}")
    node = OmegaConf.merge(OmegaConf.structured(ScenarioConfig), OmegaConf.load(path))
    scenario = OmegaConf.to_object(node)
    preset_params(scenario.plant)  # an unknown preset fails here, naming the presets
    return scenario


def scenario_env_config(
    scenario: ScenarioConfig,
    population: int,
    seed: int,
    ranges: TrajectoryRanges,
    backend: str = "torch",
    first: int = 0,
    n_plants: int | None = None,
) -> TrackingEnvConfig:
    """The TrackingEnvConfig of plants ``first .. first + n_plants - 1`` (all by default) of the scenario's
    ``population`` plants drawn from ``seed`` (each plant the same whatever batch it runs in), each with its reference
    when they are random."""
    n_plants = population - first if n_plants is None else n_plants
    base = scenario.reference
    cfg = TrackingEnvConfig(
        plant="manipulator2dof",
        backend=backend,
        batch_size=n_plants,
        population=population,
        first_plant=first,
        params=preset_params(scenario.plant),
        uncertainty_pct=scenario.uncertainty_pct,
        seed=seed,
        reference=base,
        events=scenario.events,
        fault=scenario.fault,
        t_final=scenario.t_final,
        x0_on_reference=scenario.x0_on_reference,
        sensor=scenario.sensor,
        actuator=scenario.actuator,
        on_divergence="hold",
    )
    if scenario.references == "random":
        refs = draw_references(ranges, population, 2, base.omega, seed * 7919 + scenario.reference_seed)
        cfg = dataclasses.replace(cfg, plant_references=refs[first : first + n_plants])
    return cfg
