"""The plant registry: plants by name (or by import path) for configs."""

from __future__ import annotations

import importlib

from metarl.envs.friction import FrictionConfig
from metarl.envs.manipulator import Manipulator2DoF
from metarl.envs.plant import EulerLagrangePlant

PLANTS: dict[str, type[EulerLagrangePlant]] = {}


def register_plant(cls: type[EulerLagrangePlant]) -> type[EulerLagrangePlant]:
    """Make a plant class available by its ``name`` (usable as a decorator)."""
    if not cls.name:
        raise ValueError("a plant class needs a name")
    PLANTS[cls.name] = cls
    return cls


def make_plant(name: str, friction: FrictionConfig | None = None) -> EulerLagrangePlant:
    """A registered plant by name, or any plant class by import path ``"package.module:Class"``."""
    if ":" in name:
        module, _, attr = name.partition(":")
        try:
            cls = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as err:
            raise ValueError(f"cannot import plant {name!r}: {err}") from err
        if not (isinstance(cls, type) and issubclass(cls, EulerLagrangePlant)):
            raise ValueError(f"{name!r} is not an EulerLagrangePlant subclass")
        return cls(friction)
    if name not in PLANTS:
        raise ValueError(f"unknown plant {name!r}; registered plants: {sorted(PLANTS)} (or give 'module:Class')")
    return PLANTS[name](friction)


register_plant(Manipulator2DoF)
