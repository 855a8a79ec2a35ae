"""Every recipe command line in the README and docs/ parses into its recipe's config (Hydra's compose
on the recipe's own node, then the config dataclasses' checks): a documented command that a user
copies does not fail on its overrides. The quick ones run elsewhere (test_recipes.py and others)."""

import dataclasses
import math
import re
import shlex
from pathlib import Path

import pytest
from recipe_config import recipe_config

ROOT = Path(__file__).resolve().parents[1]
PAGES = [
    ROOT / "README.md",
    *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "config.md"),
]  # config.md: the fields' docstrings
_MISSING = object()
CONFIG_NAMES = {"calibrate_metrics.py": "manipulator"}  # recipes whose node has another name than the file


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(page, script, overrides) of every `python recipes/<script>.py ...` line (continuations joined)."""
    found = []
    for page in PAGES:
        text = page.read_text().replace("\\\n", " ")
        for match in re.finditer(r"python recipes/(\w+\.py)([^`\n]*)", text):
            script, rest = match.group(1), match.group(2)
            args = shlex.split(rest, comments=True)
            overrides = []
            for arg in args:
                if arg == "-m" or arg.startswith("hydra") or arg.startswith("--"):
                    continue  # the launcher and Hydra's own settings are not the recipe's config
                key, _, value = arg.partition("=")
                if "," in value and value[:1] not in "[{'\"":  # a sweep: its first value
                    value = value.split(",")[0]
                overrides.append(f"{key}={value}")
            found.append((page.name, script, overrides))
    return found


COMMANDS = documented_commands()


def test_the_pages_document_commands():
    scripts = {script for _, script, _ in COMMANDS}
    assert {"manipulator.py", "spine.py", "train_cgan.py", "fault_detection.py"} <= scripts, scripts
    assert len(COMMANDS) >= 20


@pytest.mark.parametrize(
    "page, script, overrides", COMMANDS, ids=[f"{p}:{s}:{' '.join(o)[:60]}" for p, s, o in COMMANDS]
)
def test_documented_command_parses(page, script, overrides, monkeypatch, tmp_path):
    if any(
        o.startswith("env.plant=my_pendulum") for o in overrides
    ):  # the worked example's plant, as docs/adding_a_plant.md writes it
        block = re.search(
            r"<!-- example: my_pendulum.py -->\n```python\n(.*?)```",
            (ROOT / "docs" / "adding_a_plant.md").read_text(),
            re.S,
        )
        (tmp_path / "my_pendulum.py").write_text(block.group(1))
        monkeypatch.syspath_prepend(str(tmp_path))
    if any(
        "example_" in o for o in overrides
    ):  # the README's plugin example, as if `pip install -e examples/metarl_example_plugin`
        from importlib.metadata import EntryPoint

        import metarl.plugins as plugins

        toml = (ROOT / "examples" / "metarl_example_plugin" / "pyproject.toml").read_text()
        declared = {
            g: re.findall(r"^(\w+) = \"([\w.]+)\"", block, re.M)
            for g, block in re.findall(r'\[project\.entry-points\."([\w.]+)"\]\n(.*?)(?:\n\n|\Z)', toml, re.S)
        }
        monkeypatch.syspath_prepend(str(ROOT / "examples" / "metarl_example_plugin"))
        monkeypatch.setattr(
            plugins, "entry_points", lambda group: [EntryPoint(n, v, group) for n, v in declared.get(group, [])]
        )
        from metarl.benchmark.scenarios import PLUGIN_SCENARIO_DIRS
        from metarl.envs.registry import PLANTS
        from metarl.loop.registry import CONTROLLERS

        saved = [
            (reg, reg.copy()) for reg in (CONTROLLERS, PLANTS, PLUGIN_SCENARIO_DIRS, plugins._LOADED)
        ]  # undone after the test
        try:
            cfg = recipe_config(script, CONFIG_NAMES.get(script, Path(script).stem), overrides)
        finally:
            for reg, copy in saved:
                reg.clear()
                reg.update(copy)
    else:
        cfg = recipe_config(script, CONFIG_NAMES.get(script, Path(script).stem), overrides)
    assert dataclasses.is_dataclass(cfg), type(cfg)
    for key, value in (o.split("=", 1) for o in overrides if "=" in o and not o.startswith(("+", "~"))):
        if any(c in value for c in "[]{}$,'\""):
            continue  # a list, a dict, an interpolation: Hydra's grammar, checked by the parse above
        node = cfg
        for part in key.split("."):
            node = getattr(node, part, _MISSING)
        if node is not _MISSING and not dataclasses.is_dataclass(node):  # a field (not a config group's choice)
            if isinstance(node, bool):
                assert node == (value.lower() == "true"), (key, node, value)
            elif isinstance(node, (int, float)):
                assert math.isclose(float(node), float(value), rel_tol=1e-12), (key, node, value)
            else:
                assert str(node) == value or (node is None and value in ("null", "None")), (key, node, value)


def test_plant_parameters_override_in_both_syntaxes():
    for overrides in (["env.params={m2: 5.0, g: 9.81}"], ["env.params.m2=5.0", "env.params.g=9.81"]):
        cfg = recipe_config("manipulator.py", "manipulator", overrides)
        assert cfg.env.params == {"m2": 5.0, "g": 9.81}
    from metarl.envs import TrackingEnv

    env = TrackingEnv(recipe_config("manipulator.py", "manipulator", ["env.params.m2=5.0"]).env)
    assert float(env.nominal[env.plant.param_names.index("m2")]) == 5.0
    with pytest.raises(ValueError, match=r"unknown parameters \['m9'\]"):
        TrackingEnv(recipe_config("manipulator.py", "manipulator", ["env.params.m9=1.0"]).env)
