import math

import pytest
import torch

from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.modules.cgan import CGANConfig
from metarl.training.cgan import CGANTrainConfig, build_cgan, load_cgan, train_cgan
from metarl.training.cgan_loss import CGANLoss


@pytest.fixture(scope="module")
def data():
    return make_steady_state_data(SteadyStateDataConfig(n_samples=256, samples_per_period=32))


def small_cgan(data, **kw):
    return build_cgan(CGANConfig(hidden=32, **kw), data, seed=0)


def test_losses_equal_log2_when_the_discriminator_says_one_half(data):
    cgan = small_cgan(data)
    last = cgan.discriminator[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    out = CGANLoss(cgan, torch.Generator().manual_seed(0))(data[:64])
    assert float(out["loss_discriminator"].detach()) == pytest.approx(math.log(2), rel=1e-6)
    assert float(out["loss_generator"].detach()) == pytest.approx(math.log(2), rel=1e-6)
    assert float(out["d_real"]) == pytest.approx(0.5) and float(out["d_fake"]) == pytest.approx(0.5)


def test_gradients_flow_only_where_they_should_and_input_is_untouched(data):
    cgan = small_cgan(data)
    batch = data[:64]
    before = batch.clone()
    out = CGANLoss(cgan, torch.Generator().manual_seed(0))(batch)
    out["loss_discriminator"].backward()
    assert all(p.grad is None for p in cgan.generator.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in cgan.discriminator.parameters() if p.dim() > 1)
    cgan.zero_grad()
    out["loss_generator"].backward()
    assert all(p.grad is not None for p in cgan.generator.parameters())
    assert (batch == before).all()


def test_standardisation_is_the_training_statistics(data):
    per_dim = small_cgan(data, target_scaling="per_dim").normalize_target(data["u_coeffs"])
    assert torch.allclose(per_dim.mean(0), torch.zeros(per_dim.shape[-1]), atol=1e-4)
    assert torch.allclose(per_dim.std(0), torch.ones(per_dim.shape[-1]), atol=1e-3)
    # global (the default): one scale for all coefficients, the RMS of the centred targets
    flat = data["u_coeffs"].flatten(1).double()
    rms = (flat - flat.mean(0)).pow(2).mean().sqrt()
    cgan = small_cgan(data)
    target = cgan.normalize_target(data["u_coeffs"])
    assert torch.allclose(target.mean(0), torch.zeros(target.shape[-1]), atol=1e-4)
    torch.testing.assert_close(target.double(), ((flat - flat.mean(0)) / rms), rtol=1e-4, atol=1e-5)
    z = torch.zeros(3, 2)
    C = cgan.generate(z, data["x_coeffs"][:3], data["omega"][:3])
    assert C.shape == (3, 2, 11) and C.dtype == torch.float64


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_checkpoint_resume_is_exact_and_loads_with_weights_only(data, tmp_path, ema):
    meta = {"data": dataset_hash(data)}
    cfg = CGANTrainConfig(steps=20, batch_size=32, checkpoint_every=10, ema_decay=ema)
    straight = small_cgan(data)
    train_cgan(straight, data, cfg, meta, checkpoint=tmp_path / "a.pt", progress=False)
    # the same run interrupted after 10 steps, then resumed from its checkpoint
    first = small_cgan(data)
    train_cgan(
        first,
        data,
        CGANTrainConfig(steps=10, batch_size=32, checkpoint_every=10, ema_decay=ema),
        meta,
        checkpoint=tmp_path / "b.pt",
        progress=False,
    )
    resumed = small_cgan(data)
    history = train_cgan(resumed, data, cfg, meta, checkpoint=tmp_path / "b.pt", progress=False)
    assert len(history["loss_generator"]) == 20
    for p, q in zip(straight.parameters(), resumed.parameters()):
        assert torch.equal(p, q)
    loaded, loaded_meta = load_cgan(tmp_path / "a.pt")
    assert loaded_meta["data"] == meta["data"]
    z = torch.randn(5, 2)
    assert torch.equal(
        loaded.generate(z, data["x_coeffs"][:5], data["omega"][:5]),
        straight.generate(z, data["x_coeffs"][:5], data["omega"][:5]),
    )
    assert not list(tmp_path.glob(".*tmp*"))


def test_checkpoint_of_other_data_is_refused_and_missing_is_clear(data, tmp_path):
    cgan = small_cgan(data)
    train_cgan(
        cgan,
        data,
        CGANTrainConfig(steps=2, batch_size=16),
        {"data": "aaa"},
        checkpoint=tmp_path / "c.pt",
        progress=False,
    )
    with pytest.raises(ValueError, match="other data"):
        train_cgan(
            small_cgan(data),
            data,
            CGANTrainConfig(steps=4, batch_size=16),
            {"data": "bbb"},
            checkpoint=tmp_path / "c.pt",
            progress=False,
        )
    with pytest.raises(FileNotFoundError, match="no CGAN checkpoint"):
        load_cgan(tmp_path / "missing.pt")
