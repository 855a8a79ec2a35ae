"""A recipe's config as its command line makes it (Hydra's compose on the recipe's own ConfigStore
node), in this process: for checking what a recipe rejects before it works, without a subprocess."""

import importlib.util
import sys
from pathlib import Path

from hydra import compose, initialize

from metarl.config_check import recipe_config as checked_config

ROOT = Path(__file__).resolve().parents[1]
_loaded = {}


def recipe_module(script: str):
    """recipes/<script> imported as a module (its ConfigStore node registered)."""
    if script not in _loaded:
        if (
            str(ROOT / "recipes") not in sys.path
        ):  # as when run as a script: a recipe may import another (calibrate_metrics -> manipulator)
            sys.path.insert(0, str(ROOT / "recipes"))
        spec = importlib.util.spec_from_file_location(f"recipe_{Path(script).stem}", ROOT / "recipes" / script)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up there
        spec.loader.exec_module(module)
        _loaded[script] = module
    return _loaded[script]


def recipe_config(script: str, config_name: str, overrides: list[str]):
    """The recipe's config object for ``overrides`` (raises what the command line would: Hydra's
    override errors, the config dataclasses' own checks named by their path, the non-finite numbers)."""
    recipe_module(script)
    with initialize(version_base=None):
        cfg = compose(config_name=config_name, overrides=list(overrides))
    return checked_config(cfg)
