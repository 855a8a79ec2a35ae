"""The generator affine in z (CGANConfig.generator_form=affine, after Blanke & Lelarge 2023): Gen(C, z) = g0(C) + G1(C)
z, its Jacobian G1 exact and z-free, trained, saved and loaded as the MLP generator, and run in the closed loop by the
tracking law."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.loop.fused.generator import GENERATOR_BELOW, CompiledCGAN
from metarl.modules.cgan import CGANConfig
from metarl.training.cgan import CGANTrainConfig, build_cgan, cgan_settings, load_cgan, train_cgan


@pytest.fixture(scope="module")
def data():
    return make_steady_state_data(SteadyStateDataConfig(n_samples=256, samples_per_period=32))


def affine(data, **kw):
    return build_cgan(CGANConfig(hidden=32, generator_form="affine", **kw), data, seed=0)


def test_gen_is_affine_in_z_and_its_jacobian_is_autograds(data):
    """Gen(a z1 + (1 - a) z2) = a Gen(z1) + (1 - a) Gen(z2); generate_with_jacobian's J is autograd's dGen/dz, the same
    at every z; an MLP generator is not affine (the check can fail)."""
    cgan = affine(data, latent_dim=3)
    x, om = data["x_coeffs"][:4], data["omega"][:4]
    g = torch.Generator().manual_seed(1)
    z1, z2 = torch.randn(4, 3, generator=g, dtype=torch.float64), torch.randn(4, 3, generator=g, dtype=torch.float64)
    mix = 0.3 * z1 + 0.7 * z2
    with torch.no_grad():
        torch.testing.assert_close(
            cgan.generate(mix, x, om),
            0.3 * cgan.generate(z1, x, om) + 0.7 * cgan.generate(z2, x, om),
            rtol=1e-4,
            atol=1e-4,
        )
        mlp = build_cgan(CGANConfig(hidden=32, latent_dim=3), data, seed=0)
        gap = (mlp.generate(mix, x, om) - 0.3 * mlp.generate(z1, x, om) - 0.7 * mlp.generate(z2, x, om)).abs().max()
        assert gap > 1e-3
        C1, J1 = cgan.generate_with_jacobian(z1, x, om)
        C2, J2 = cgan.generate_with_jacobian(z2, x, om)
    torch.testing.assert_close(C1, cgan.generate(z1, x, om).detach(), rtol=1e-6, atol=1e-6)
    assert torch.equal(J1, J2)
    jac = torch.autograd.functional.jacobian(lambda v: cgan.generate(v, x, om), z1)  # (B, n, K, B, l_z)
    torch.testing.assert_close(J1, torch.stack([jac[b, :, :, b] for b in range(4)]), rtol=1e-5, atol=1e-6)


def test_the_compiled_cgan_takes_the_torch_pass_for_the_affine_generator(data):
    cgan = affine(data)
    compiled = CompiledCGAN.of(cgan)
    assert not compiled.compiles and cgan.compiles is False
    z = torch.randn(GENERATOR_BELOW - 1, 2, dtype=torch.float64)
    x, om = data["x_coeffs"][: len(z)], data["omega"][: len(z)]
    with torch.no_grad():
        for a, b in zip(compiled.generate_with_jacobian(z, x, om), cgan.generate_with_jacobian(z, x, om)):
            assert torch.equal(a, b)
    with pytest.raises(ValueError, match="no compiled form"):
        cgan.kernel_constants()


def test_the_affine_generator_trains_saves_and_loads_and_keys_its_own_cache(data, tmp_path):
    cgan = affine(data)
    path = tmp_path / "affine.pt"
    history = train_cgan(
        cgan,
        data,
        CGANTrainConfig(steps=20, batch_size=32),
        {"data": dataset_hash(data)},
        checkpoint=path,
        progress=False,
    )
    assert len(history["loss_generator"]) == 20
    loaded, _ = load_cgan(path)
    assert loaded.cfg.generator_form == "affine"
    z = torch.randn(3, 2)
    with torch.no_grad():
        assert torch.equal(
            loaded.generate(z, data["x_coeffs"][:3], data["omega"][:3]),
            cgan.generate(z, data["x_coeffs"][:3], data["omega"][:3]),
        )
    # the MLP's cache key has no generator_form (its cached CGANs keep their names); the affine's has
    assert cgan_settings(CGANConfig()) == {
        k: v for k, v in dataclasses.asdict(CGANConfig()).items() if k != "generator_form"
    }
    assert cgan_settings(CGANConfig(generator_form="affine"))["generator_form"] == "affine"


def test_an_unknown_generator_form_is_refused():
    with pytest.raises(ValueError, match="generator_form"):
        CGANConfig(generator_form="quadratic")


def test_the_first_order_hold_of_the_affine_generator_is_the_generator(data):
    """AdaptiveCGANPolicy holds Gen(z_k) + dGen/dz (z - z_k) between refreshes: for the affine generator that is Gen(z)
    itself, so the tracking law's u_ff is Phi^T (g0 + G1 z) exactly and the Slotine-Li argument holds with the regressor
    Phi^T G1."""
    from metarl.modules.cgan_policy import AdaptiveCGANPolicy

    cgan = affine(data)
    B = 3
    x, om = data["x_coeffs"][:B], data["omega"][:B]
    policy = AdaptiveCGANPolicy(cgan, 1e-3, 10**9)
    z0 = torch.zeros(B, 2, dtype=torch.float64)
    nothing = torch.zeros(B, cgan.n_dof, 2 * cgan.n_u + 1, dtype=torch.float64)
    t = torch.full((B, 1), 0.21, dtype=torch.float64)
    with torch.no_grad():
        c, j, zk = policy.refresh(
            t,
            x,
            om[:, None],
            z0,
            torch.ones(B, 1, dtype=torch.bool),
            nothing,
            nothing[..., None].expand(-1, -1, -1, 2),
            z0,
        )
        z = torch.tensor([[1.5, -2.0], [0.3, 0.9], [-2.5, 2.5]], dtype=torch.float64)
        _, held, _ = policy.held_output(t, om[:, None], c, j, z, zk)
        c_true, j_true, _ = policy.refresh(t, x, om[:, None], z, torch.ones(B, 1, dtype=torch.bool), c, j, zk)
        _, fresh, _ = policy.held_output(t, om[:, None], c_true, j_true, z, z)
    torch.testing.assert_close(held, fresh, rtol=1e-4, atol=1e-4)
