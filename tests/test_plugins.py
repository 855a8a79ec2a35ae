"""Plugins (metarl.plugins): the example package of examples/metarl_example_plugin installed into a fresh virtual
environment adds a controller, a plant and a scenario that every recipe knows; code that is not installed comes in by
``imports=``; a plugin that fails to load is refused naming it."""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "metarl_example_plugin"
STUDY = [
    "scenarios=[example_tiny]",
    "controllers=[oracle_nod,rise,example_zero_ff]",
    "n_plants=2",
    "batch=1",
    "engine=modules",
    "progress=false",
    "metrics.rms_windows=[[1.0,1.5]]",
]


def _run(python: Path, *args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    res = subprocess.run([str(python), *args], cwd=cwd, env=env, capture_output=True, text=True)
    if check and res.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} failed:\n{res.stderr[-3000:]}")
    return res


@pytest.fixture(scope="module")
def plugin_venv(tmp_path_factory) -> Path:
    """A fresh virtual environment that sees this one's packages (metarl, torch: no download) and has the example plugin
    installed into it with pip, as a user installs one: ``pip install -e examples/metarl_example_plugin``."""
    venv = tmp_path_factory.mktemp("venv") / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    purelib = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    parents = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (purelib / "parent_env.pth").write_text("".join(f"import site; site.addsitedir({p!r})\n" for p in parents))
    _run(
        python,
        "-m",
        "pip",
        "install",
        "-q",
        "--no-deps",
        "--no-build-isolation",
        "--no-index",
        "-e",
        str(EXAMPLE),
        cwd=ROOT,
    )
    return python


def test_the_installed_plugin_reaches_the_leaderboard_on_local_workers_and_on_ray(plugin_venv, tmp_path):
    """python recipes/benchmark.py runs the plugin's controller on the plugin's scenario, in worker processes (2 local,
    then
    Ray tasks) that registered the plugin themselves; its zero feedforward leaves RISE's closed loop, so its rows are
    RISE's."""
    boards = {}
    for launcher in ("local", "ray"):
        out = tmp_path / launcher
        _run(
            plugin_venv,
            str(ROOT / "recipes" / "benchmark.py"),
            *STUDY,
            "workers=2",
            f"launcher={launcher}",
            f"out={out}",
            f"hydra.run.dir={tmp_path / ('hydra_' + launcher)}",
            cwd=tmp_path,
        )
        boards[launcher] = json.loads((out / "leaderboard.json").read_text())["example_tiny"]
        assert "example_zero_ff" in (out / "leaderboard.md").read_text()
    for board in boards.values():
        assert (
            board["example_zero_ff"]["IAE"] == board["rise"]["IAE"]
            and board["example_zero_ff"]["IAR"] == board["rise"]["IAR"]
        )
        assert board["rise"]["IAE"]["median"] > 0
    assert boards["ray"]["example_zero_ff"] == boards["local"]["example_zero_ff"]


def test_the_installed_plugins_plant_runs_in_the_manipulator_recipe(plugin_venv, tmp_path):
    """env.plant=example_pendulum, a name only the plugin registers: RISE tracks the pendulum's reference."""
    res = _run(
        plugin_venv,
        str(ROOT / "recipes" / "manipulator.py"),
        "env.plant=example_pendulum",
        "env.reference.offset=[0.3]",
        "env.reference.cos=[[0.4]]",
        "env.reference.sin=[[0.0]]",
        "gains.rise.lambda0=[4.0]",
        "gains.rise.lambda1=[1.0]",
        "env.events.load_param=m",
        "env.backend=torch",
        "controllers=[rise]",
        "simulations=[sim1]",
        "population.n_plants=0",
        "env.t_final=2.0",
        "env.events.load_time=1.0",
        "run.progress=false",
        "logger.backend=none",
        f"hydra.run.dir={tmp_path / 'run'}",
        cwd=tmp_path,
    )
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert "sim1/rise" in json.dumps(metrics), res.stdout[-500:]
    # without the plugin (this environment) the name is unknown, and said so before any work
    bare = _run(
        Path(sys.executable),
        str(ROOT / "recipes" / "manipulator.py"),
        "env.plant=example_pendulum",
        "controllers=[rise]",
        f"hydra.run.dir={tmp_path / 'bare'}",
        cwd=tmp_path,
        check=False,
    )
    assert bare.returncode != 0 and "example_pendulum" in bare.stderr


def test_imports_brings_code_that_is_not_installed(tmp_path):
    """imports=[my_controllers]: a module beside the command registers a controller the benchmark then runs."""
    (tmp_path / "my_controllers.py").write_text(
        (EXAMPLE / "metarl_example_plugin" / "controllers.py").read_text().replace("example_zero_ff", "my_zero_ff")
    )
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "tiny.yaml").write_text(
        (EXAMPLE / "metarl_example_plugin" / "scenarios" / "example_tiny.yaml").read_text()
    )
    study = [s.replace("example_zero_ff", "my_zero_ff").replace("example_tiny", "tiny") for s in STUDY]
    out = tmp_path / "out"
    _run(
        Path(sys.executable),
        str(ROOT / "recipes" / "benchmark.py"),
        *study,
        "imports=[my_controllers]",
        "scenario_dir=scenarios",
        "workers=2",
        f"out={out}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
        cwd=tmp_path,
    )
    board = json.loads((out / "leaderboard.json").read_text())["tiny"]
    assert board["my_zero_ff"]["IAE"] == board["rise"]["IAE"]
    bad = _run(
        Path(sys.executable),
        str(ROOT / "recipes" / "benchmark.py"),
        *study,
        "imports=[no_such_module]",
        f"out={out}",
        f"hydra.run.dir={tmp_path / 'hydra2'}",
        cwd=tmp_path,
        check=False,
    )
    assert bad.returncode != 0 and "imports: the module 'no_such_module' failed to import" in bad.stderr


def test_a_plugin_that_fails_to_load_is_refused_naming_it_and_its_entry_point(monkeypatch):
    from importlib.metadata import EntryPoint

    import metarl.plugins as plugins

    broken = EntryPoint(name="broken", value="no_such_package.controllers", group="metarl.controllers")
    monkeypatch.setattr(plugins, "entry_points", lambda group: [broken] if group == "metarl.controllers" else [])
    with pytest.raises(
        plugins.PluginError,
        match=r"plugin 'broken' \(entry point metarl.controllers: broken = 'no_such_package.controllers'\)",
    ):
        plugins.load_plugins()


def test_a_plugin_scenario_may_not_redefine_a_packaged_one(tmp_path):
    from metarl.benchmark.scenarios import register_scenario_folder

    (tmp_path / "paper_sim1.yaml").write_text("description: x\nplant: table2\n")
    with pytest.raises(ValueError, match=r"would redefine \['paper_sim1 \(of metarl\)'\]"):
        register_scenario_folder(tmp_path, "clashing")


def test_every_recipe_has_imports():
    from hydra.core.config_store import ConfigStore

    import metarl.analysis.sweeps as sweeps

    names = sorted(p.stem for p in (ROOT / "recipes").glob("*.py") if p.stem != "calibrate_metrics")
    sys.path.insert(0, str(ROOT / "recipes"))
    try:
        for name in names:
            __import__(name)
    finally:
        sys.path.remove(str(ROOT / "recipes"))
    repo = ConfigStore.instance().repo
    for name in names:
        assert "imports" in repo[f"{name}.yaml"].node, name
    with pytest.raises(TypeError, match="WithPlugins"):
        from dataclasses import dataclass

        @dataclass
        class NoPlugins:
            x: int = 1

        sweeps.store_recipe("no_plugins_test", NoPlugins)
