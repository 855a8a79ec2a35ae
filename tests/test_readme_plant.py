"""The worked example of a new plant (docs/adding_a_plant.md), executed as written."""

import re
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.envs import ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import ControllersConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.rise import RISEConfig

README = Path(__file__).resolve().parents[1] / "docs" / "adding_a_plant.md"


@pytest.fixture
def pendulum_module(tmp_path, monkeypatch):
    text = README.read_text()
    block = re.search(r"<!-- example: my_pendulum.py -->\n```python\n(.*?)```", text, re.S)
    assert block, "docs/adding_a_plant.md lost its worked example"
    (tmp_path / "my_pendulum.py").write_text(block.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "my_pendulum:Pendulum"


def config(plant, backend, **kw):
    ref = ReferenceConfig(offset=[0.3], cos=[[0.4]], sin=[[0.0]])
    return TrackingEnvConfig(plant=plant, backend=backend, reference=ref, **kw)


@pytest.mark.parametrize("backend", ["torch", "mujoco"])
def test_example_plant_specs(pendulum_module, backend):
    check_env_specs(TrackingEnv(config(pendulum_module, backend, batch_size=3)))


def test_example_plant_backends_agree(pendulum_module):
    envs = [TrackingEnv(config(pendulum_module, b, batch_size=2, seed=1, t_final=1.0)) for b in ("torch", "mujoco")]
    tds = [e.reset() for e in envs]
    for k in range(1000):
        for j, e in enumerate(envs):
            tds[j].set(keys.ACTION, torch.full((2, 1), 3.0 * torch.sin(torch.tensor(8e-3 * k)).item(), dtype=torch.float64))
            tds[j] = e.step(tds[j])["next"]
    assert float((tds[0][keys.POS] - tds[1][keys.POS]).abs().max()) < 1e-6


def test_example_plant_tracks_with_rise_and_oracle(pendulum_module):
    env = TrackingEnv(config(pendulum_module, "torch", batch_size=4, t_final=8.0))
    gains = ControllersConfig(rise=RISEConfig(lambda0=[4.0], lambda1=[1.0]))
    closed_loop, policy = make_closed_loop("oracle", env, gains)
    log = run_closed_loop(closed_loop, policy, progress=False)
    assert float((log[keys.POS] - log[keys.REF_POS])[:, -1000:].abs().max()) < 1e-2
