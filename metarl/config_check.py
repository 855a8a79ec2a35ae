"""The check every recipe's config passes before any work: each number in it finite, each seed >= 0.

A recipe's config is a tree of dataclasses, dicts and lists (what Hydra makes of the command line).
:func:`check_config_values` walks all of it, the fields no controller of the run reads included, and
refuses a NaN anywhere and an infinity where the field's default is not itself infinite (``inf`` means
"never" only for such fields, e.g. ``reset_ratio``), naming the field as the command line spells it.
The per-field checks (names, ranges, lengths, files) are the configs' own ``__post_init__`` and the
recipes' ``check`` functions; ``tools/validation_audit.py`` measures what all of them refuse.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

from omegaconf import DictConfig, ListConfig, OmegaConf

from metarl.plugins import load_plugins


def check_config_values(cfg, where: str = "", default=None) -> None:
    """Raise ValueError naming the first non-finite number (or negative seed) in ``cfg`` (a dataclass, dict, list or
    number)."""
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
    """The recipe's dataclass from Hydra's config, its numbers checked (:func:`check_config_values`). A config class
    that refuses its values (its ``__post_init__``) is named as the command line spells it: "gains.direct_paper.eta_v
    must be ...", or "gains.direct_paper: ..." where the message does not start with one of its fields. The installed
    plugins and the config's ``imports`` are loaded first (metarl.plugins), so that their controllers, plants and
    scenarios are known names."""

    load_plugins(list(cfg.get("imports") or []) if isinstance(cfg, DictConfig) else [])
    try:
        obj = OmegaConf.to_object(cfg)
    except ValueError as err:
        where = _refusing_node(cfg)
        if not where:
            raise
        raise ValueError(_named(where, str(err), OmegaConf.select(cfg, where))) from err
    check_config_values(obj)
    return obj


def _refusing_node(cfg, where: str = "") -> str:
    """The path of the deepest structured node of ``cfg`` whose conversion raises ValueError ("" if none of its
    children does)."""
    children = (
        cfg.items_ex(resolve=False)
        if isinstance(cfg, DictConfig)
        else enumerate(cfg)
        if isinstance(cfg, ListConfig)
        else ()
    )
    for key, child in children:
        if not isinstance(child, (DictConfig, ListConfig)):
            continue
        path = f"{where}[{key}]" if isinstance(cfg, ListConfig) else f"{where}.{key}" if where else str(key)
        try:
            OmegaConf.to_object(child)
        except ValueError:
            return _refusing_node(child, path) or path
    return ""


@contextlib.contextmanager
def settings_named(where: str, node):
    """ValueErrors raised inside (e.g. by building an env from the config ``node`` at ``where``) named as the command
    line spells the setting, as :func:`recipe_config` names a config's own refusals: "env.substeps must be >= 1"."""
    try:
        yield
    except ValueError as err:
        named = _named(where, str(err), node)
        if named == str(err):
            raise
        raise ValueError(named) from err


def _named(where: str, message: str, node) -> str:
    """``message`` of the node at ``where`` (a DictConfig or a dataclass) with the setting's path: "<where>.<field> ..."
    when it starts with one of the node's fields (or a field of one: "reference.offset, cos and sin: ..."),
    "<parent>.<name>.<field> ..." when it starts with the node's own name and a field ("rise.lambda0 and ..." at
    gains.rise), else "<where>: ..."."""
    if message.startswith(where):
        return message
    first = message.split(" ", 1)[0].rstrip(":,")
    if isinstance(node, DictConfig):
        fields = set(node.keys())
    elif dataclasses.is_dataclass(node):
        fields = {f.name for f in dataclasses.fields(node)}
    else:
        fields = set()
    head, _, rest = first.partition(".")
    parent, _, name = where.rpartition(".")
    if first in fields or (rest and head in fields):
        return f"{where}.{message}"
    if rest and head == name and rest.partition(".")[0] in fields:
        return f"{parent}.{message}" if parent else message
    return f"{where}: {message}"
