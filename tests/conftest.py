import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("WANDB_MODE", "offline")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    """A tiny CGAN trained for a few steps: the plumbing of the CGAN controllers, not their quality."""
    import dataclasses

    from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
    from metarl.modules.cgan import CGANConfig
    from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan

    data_cfg = SteadyStateDataConfig(n_samples=512, samples_per_period=32)
    data = make_steady_state_data(data_cfg)
    cgan = build_cgan(CGANConfig(hidden=32), data, seed=0)
    path = tmp_path_factory.mktemp("ckpt") / "cgan.pt"
    meta = {"data": dataset_hash(data), "data_config": dataclasses.asdict(data_cfg)}
    train_cgan(cgan, data, CGANTrainConfig(steps=30, batch_size=64), meta, checkpoint=path, progress=False)
    return path


@pytest.fixture(scope="session")
def recipe_cgan(tmp_path_factory):
    """The CGAN of the recipes' defaults (the fault detector's band needs its discriminator), trained once per test
    session into a temporary folder (~2-4 min), never into the repository's checkpoints/."""
    from metarl.data.steady_state import SteadyStateDataConfig
    from metarl.modules.cgan import CGANConfig
    from metarl.training.cgan import CGANTrainConfig, ensure_cgan

    torch.set_num_threads(
        1
    )  # the other xdist worker runs tests meanwhile: 2 threads on 2 shared cores measured 4x slower
    cache = tmp_path_factory.mktemp("recipe_cgan")
    return ensure_cgan(SteadyStateDataConfig(n_samples=40000), CGANConfig(), CGANTrainConfig(), cache, progress=False)
