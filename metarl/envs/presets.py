"""Presets of standard 2-link arms: ``python recipes/manipulator.py plant=<preset>``.

Each preset is a config file ``metarl/conf/plant/<name>.yaml`` giving the manipulator's nominal
parameters (``env.params``) from a published source, cited in the file; :func:`store_plant_presets`
registers them as Hydra's config group ``plant`` (applied over the recipe's defaults, before the
command line's overrides), and :func:`arm_recipe_defaults` is the defaults list of the recipes that
run the manipulator (``plant: table2``, the paper's arm, unless told otherwise). With the CGAN's data
following the env (``cgan.follows_env``), a preset's run trains and caches its own CGAN.
"""

from __future__ import annotations

from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

PRESET_DIR = Path(__file__).resolve().parent.parent / "conf" / "plant"
DEFAULT_PRESET = "table2"


def plant_presets() -> dict[str, Path]:
    """Preset name -> its config file."""
    return {path.stem: path for path in sorted(PRESET_DIR.glob("*.yaml"))}


def preset_params(name: str) -> dict[str, float]:
    """The nominal-parameter overrides of preset ``name`` (a ValueError naming the presets when unknown)."""
    presets = plant_presets()
    if name not in presets:
        raise ValueError(f"unknown plant preset {name!r}; known: {sorted(presets)}")
    return dict(OmegaConf.to_container(OmegaConf.load(presets[name])).get("env", {}).get("params", {}))


def store_plant_presets() -> None:
    """Register every preset file as an option of Hydra's ``plant`` group (package ``_global_``: it sets
    ``env.*`` of the recipe's config)."""
    store = ConfigStore.instance()
    for name, path in plant_presets().items():
        store.store(group="plant", name=name, node=OmegaConf.load(path), package="_global_", provider="metarl")


def arm_recipe_defaults() -> list:
    """The defaults list of a recipe on the manipulator: its own config, the plant preset, the joblib launcher."""
    return ["_self_", {"plant": DEFAULT_PRESET}, {"override hydra/launcher": "joblib"}]
