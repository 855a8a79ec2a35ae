"""A user's own controllers, plants and scenarios, from the command line.

Two ways in, both loaded before a recipe's config is checked (:func:`metarl.config_check.recipe_config`) and again in
every worker process of a study (local or Ray) before it runs a job:

- **Installed plugins**: a package that declares an entry point in one of :data:`PLUGIN_GROUPS` in its
  ``pyproject.toml``::

      [project.entry-points."metarl.controllers"] mine = "my_pkg.controllers"          # a module that calls
      metarl.loop.registry.register_controller [project.entry-points."metarl.plants"] pendulum = "my_pkg.plants"
      # a module that calls metarl.envs.registry.register_plant [project.entry-points."metarl.scenarios"] mine =
      "my_pkg.scenarios"            # a package (or a callable returning a folder) holding <name>.yaml scenarios

  is registered at start-up, whatever the recipe (``examples/metarl_example_plugin`` is one, tested).
- **Code that is not installed**: ``imports=[my_module]`` (every recipe has the field, :class:`WithPlugins`) imports the
  modules by name, from the folder the recipe is started in or the Python path.

A plugin or module that fails to import is a :class:`PluginError` naming it (and its entry point) before any work
starts.
"""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType

PLUGIN_GROUPS = ("metarl.controllers", "metarl.plants", "metarl.scenarios")
_LOADED: set[str] = set()  # the entry points and modules this process has loaded


class PluginError(ImportError):
    """A plugin or an ``imports`` module that could not be loaded."""


@dataclass
class WithPlugins:
    """A recipe's own code from the command line (every recipe's config has these fields)."""

    imports: list[str] = field(default_factory=list)
    """modules imported before the config is checked and in every worker (your own code that registers controllers,
    plants or scenarios); installed plugins, entry points in the groups metarl.controllers, metarl.plants and
    metarl.scenarios, load without it"""


def scenario_folder(obj) -> Path:
    """The folder of YAML scenarios a ``metarl.scenarios`` entry point names: a package's folder, a callable's answer
    or a path."""
    if isinstance(obj, ModuleType):
        if getattr(obj, "__file__", None) is None:
            raise TypeError(
                f"the module {obj.__name__} has no file (a namespace package): name a package with an __init__.py"
            )
        return Path(obj.__file__).parent
    if callable(obj):
        obj = obj()
    if isinstance(obj, (str, Path)):
        return Path(obj)
    raise TypeError(
        "a metarl.scenarios entry point names a package, a folder or a callable returning a folder; got "
        f"{type(obj).__name__}"
    )


def load_plugins(imports=()) -> list[str]:
    """Load every installed plugin (:data:`PLUGIN_GROUPS`) and import the modules ``imports``, each once per process;
    the ``metarl.scenarios`` folders are registered with :func:`metarl.benchmark.scenarios.register_scenario_folder`.
    Returns what this call loaded ("group:name" or the module's name)."""
    loaded = []
    for group in PLUGIN_GROUPS:
        for ep in entry_points(group=group):
            key = f"{group}:{ep.name}"
            if key in _LOADED:
                continue
            try:
                obj = ep.load()
                if group == "metarl.scenarios":
                    # function-local: the benchmark package imports its study, which loads the plugins (this module)
                    from metarl.benchmark.scenarios import register_scenario_folder

                    register_scenario_folder(scenario_folder(obj), ep.name)
            except Exception as err:
                raise PluginError(
                    f"the plugin {ep.name!r} (entry point {group}: {ep.name} = {ep.value!r}"
                    f"{f', of {ep.dist.name}' if ep.dist is not None else ''}) failed to load: {type(err).__name__}: "
                    f"{err}"
                ) from err
            _LOADED.add(key)
            loaded.append(key)
    for name in imports:
        if name in _LOADED:
            continue
        if (
            "" not in sys.path and str(Path.cwd()) not in sys.path
        ):  # a module beside the command, as `python -m` finds it
            sys.path.insert(0, str(Path.cwd()))
        try:
            importlib.import_module(name)
        except Exception as err:
            raise PluginError(f"imports: the module {name!r} failed to import: {type(err).__name__}: {err}") from err
        _LOADED.add(name)
        loaded.append(name)
    return loaded
