"""The check every recipe's config passes before any work: each number in it finite, each seed >= 0.

A recipe's config is a tree of dataclasses, dicts and lists (what Hydra makes of the command line).
:func:`check_config_values` walks all of it, the fields no controller of the run reads included, and
refuses a NaN anywhere and an infinity where the field's default is not itself infinite (``inf`` means
"never" only for such fields, e.g. ``reset_ratio``), naming the field as the command line spells it.
The per-field checks (names, ranges, lengths, files) are the configs' own ``__post_init__`` and the
recipes' ``check`` functions; ``tools/validation_audit.py`` measures what all of them refuse.
"""

from __future__ import annotations

import dataclasses
import math

from omegaconf import OmegaConf


def check_config_values(cfg, where: str = "", default=None) -> None:
    """Raise ValueError naming the first non-finite number (or negative seed) in ``cfg`` (a dataclass, dict, list or number)."""
    if isinstance(cfg, bool) or cfg is None or isinstance(cfg, str):
        return
    if isinstance(cfg, int) and (where == "seed" or where.endswith((".seed", "_seed"))) and cfg < 0:
        raise ValueError(f"{where} must be >= 0 (a seed), got {cfg}")
    if isinstance(cfg, (int, float)):
        if math.isnan(cfg) or (math.isinf(cfg) and not (isinstance(default, float) and math.isinf(default))):
            raise ValueError(f"{where or 'the value'} must be finite, got {cfg}")
        return
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        for f in dataclasses.fields(cfg):
            if f.name == "defaults":  # Hydra's defaults list
                continue
            check_config_values(getattr(cfg, f.name), f"{where}.{f.name}" if where else f.name, _default_of(f))
    elif isinstance(cfg, dict):
        for key, value in cfg.items():
            check_config_values(value, f"{where}.{key}" if where else str(key))
    elif isinstance(cfg, (list, tuple)):
        for i, value in enumerate(cfg):
            check_config_values(value, f"{where}[{i}]")


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    return None


def recipe_config(cfg):
    """The recipe's dataclass from Hydra's config, its numbers checked (:func:`check_config_values`)."""
    obj = OmegaConf.to_object(cfg)
    check_config_values(obj)
    return obj
