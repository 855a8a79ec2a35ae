"""The worked example of a new plant (docs/adding_a_plant.md), executed as written."""

import re
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.envs import ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.meta_rl import DirectPaperConfig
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
            tds[j].set(
                keys.ACTION, torch.full((2, 1), 3.0 * torch.sin(torch.tensor(8e-3 * k)).item(), dtype=torch.float64)
            )
            tds[j] = e.step(tds[j])["next"]
    assert float((tds[0][keys.POS] - tds[1][keys.POS]).abs().max()) < 1e-6


def test_example_plant_tracks_with_rise_and_oracle(pendulum_module):
    env = TrackingEnv(config(pendulum_module, "torch", batch_size=4, t_final=8.0))
    gains = GainsConfig(rise=RISEConfig(lambda0=[4.0], lambda1=[1.0]))
    closed_loop, policy = make_closed_loop("oracle", env, gains)
    log = run_closed_loop(closed_loop, policy, progress=False)
    assert float((log[keys.POS] - log[keys.REF_POS])[:, -1000:].abs().max()) < 1e-2


def test_example_plant_runs_fused_as_the_module_chain(pendulum_module, tmp_path):
    # the fused engine steps the pendulum by its compiled_accel: no edit to metarl/loop/fused
    from generator_forms import with_fused_generator

    from metarl.loop.fused import FusedFeedforwardLoop, resolve_engine
    from metarl.modules.cgan import CGAN, CGANConfig
    from metarl.training.cgan import load_cgan, save_checkpoint

    torch.manual_seed(0)
    cgan = CGAN(CGANConfig(hidden=16), n_dof=1, n_x=1, n_u=5)  # untrained: the plumbing, not the quality
    meta = {
        "cgan": {
            "latent_dim": 2,
            "hidden": 16,
            "layers": 3,
            "disc_layers": 2,
            "encoder_layers": 2,
            "target_scaling": "global",
        },
        "n_dof": 1,
        "n_x": 1,
        "n_u": 5,
    }
    adam = torch.optim.Adam(cgan.parameters())
    save_checkpoint(tmp_path / "pendulum_cgan.pt", cgan, adam, adam, 0, {}, meta, torch.Generator(), None)
    assert torch.equal(load_cgan(tmp_path / "pendulum_cgan.pt")[0].generator[0].weight, cgan.generator[0].weight)
    gains = GainsConfig(
        cgan_checkpoint=str(tmp_path / "pendulum_cgan.pt"),
        rise=RISEConfig(lambda0=[4.0], lambda1=[1.0]),
        direct_paper=DirectPaperConfig(eta_w=1e4, record_every=5, monitor_every=3),
    )  # z moves visibly in 0.6 s
    cfg = config(pendulum_module, "torch", batch_size=3, seed=2, t_final=0.6, uncertainty_pct=30.0)
    for name in ("rise", "direct_paper"):
        assert resolve_engine("auto", name, TrackingEnv(cfg), gains) == "fused"
        loop, policy = make_closed_loop(name, TrackingEnv(cfg), gains)
        chain = run_closed_loop(
            loop, with_fused_generator(policy), progress=False
        )  # torch modules, the fused loop's generator
        fused = FusedFeedforwardLoop(TrackingEnv(cfg), gains, name).run(progress=False)
        assert set(chain.keys(True, True)) == set(fused.keys(True, True))
        if name == "direct_paper":
            assert float(fused[keys.LATENT_Z].abs().max()) > 1e-4  # z adapts
        for key in chain.keys(True, True):
            atol = (
                1e-11 if key == keys.REPLAY_LAMBDA_MIN else 1e-9
            )  # lambda_min(Pi): Sturm bisection against LAPACK, to n eps |Pi|
            torch.testing.assert_close(fused[key], chain[key], rtol=1e-9, atol=atol, msg=lambda m: f"{name} {key}: {m}")
