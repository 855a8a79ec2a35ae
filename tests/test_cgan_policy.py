import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.fourier import tfs_eval
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.cgan import CGANConfig
from metarl.modules.cgan_policy import best_latent, make_cgan_policy
from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data = make_steady_state_data(SteadyStateDataConfig(n_samples=512, samples_per_period=32))
    cgan = build_cgan(CGANConfig(hidden=32), data, seed=0)
    path = tmp_path_factory.mktemp("ckpt") / "cgan.pt"
    train_cgan(
        cgan,
        data,
        CGANTrainConfig(steps=30, batch_size=64),
        {"data": dataset_hash(data)},
        checkpoint=path,
        progress=False,
    )
    return cgan, path


def test_policy_output_is_the_generated_series_and_z_is_carried(trained):
    cgan, _ = trained
    z0 = torch.tensor([[0.3, -1.0], [1.2, 0.4]], dtype=torch.float64)
    module = make_cgan_policy(cgan, z0)
    C_x = torch.tensor([[math.pi / 2, 0.2, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64).expand(2, -1, -1)
    td = TensorDict(
        {
            keys.TIME: torch.tensor([[0.13], [0.71]], dtype=torch.float64),
            keys.REF_COEFFS: C_x.clone(),
            keys.REF_OMEGA: torch.full((2, 1), 2 * math.pi, dtype=torch.float64),
            keys.IS_INIT: torch.ones(2, 1, dtype=torch.bool),
            keys.LATENT_Z: torch.zeros(2, 2, dtype=torch.float64),
        },
        batch_size=[2],
    )
    module(td)
    C = cgan.generate(z0, C_x, torch.full((2,), 2 * math.pi, dtype=torch.float64))
    torch.testing.assert_close(td[keys.FF_COEFFS], C, rtol=1e-6, atol=1e-5)  # the generator runs in float32
    u = torch.stack([tfs_eval(C[i], torch.tensor(t), 2 * math.pi) for i, t in enumerate((0.13, 0.71))])
    torch.testing.assert_close(td[keys.FF_U], u, rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(td["next", *keys.LATENT_Z], z0)
    td.set(keys.IS_INIT, torch.zeros(2, 1, dtype=torch.bool)).set(keys.LATENT_Z, torch.ones(2, 2, dtype=torch.float64))
    module(td)
    torch.testing.assert_close(td["next", *keys.LATENT_Z], torch.ones(2, 2, dtype=torch.float64))  # carried, not reset
    with pytest.raises(ValueError, match="z_init"):
        make_cgan_policy(cgan, torch.zeros(2, 3))


def test_best_latent_recovers_a_generated_target(trained):
    cgan, _ = trained
    g = torch.Generator().manual_seed(3)
    z_true = torch.randn(8, 2, generator=g) * 0.7
    C_x = torch.tensor([[math.pi / 2, 0.2, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64).expand(8, -1, -1)
    w = torch.full((8,), 2 * math.pi, dtype=torch.float64)
    with torch.no_grad():
        target = cgan.generate(z_true, C_x, w)
    _, err = best_latent(cgan, C_x, w, target, starts=8, iters=300)
    assert err.max() < 1e-2


@pytest.mark.parametrize("name", ["cgan_z0", "cgan_best"])
def test_cgan_controllers_run_in_the_loop(trained, name):
    _, path = trained
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.2))
    closed_loop, policy = make_closed_loop(name, env, GainsConfig(cgan_checkpoint=str(path)))
    check_env_specs(closed_loop)
    log = run_closed_loop(closed_loop, policy, progress=False)
    assert torch.isfinite(log[keys.ACTION]).all() and log[keys.FF_U].abs().sum() > 0
    reference = closed_loop.rollout(200, policy, break_when_any_done=False)
    torch.testing.assert_close(log[keys.ACTION], reference[keys.ACTION], rtol=0, atol=0)


def test_cgan_controller_without_checkpoint_is_a_clear_error(tmp_path):
    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    with pytest.raises(ValueError, match="cgan_checkpoint"):
        make_closed_loop("cgan_z0", env, GainsConfig())
    with pytest.raises(FileNotFoundError, match="no CGAN checkpoint"):
        make_closed_loop("cgan_z0", env, GainsConfig(cgan_checkpoint=str(tmp_path / "none.pt")))


def test_pca_bound_matches_scikit_learn():
    from sklearn.decomposition import PCA

    from metarl.analysis.latent_fit import pca_reconstruction_error

    g = torch.Generator().manual_seed(0)
    train = (
        torch.randn(300, 2, 11, generator=g, dtype=torch.float64) * torch.linspace(3, 0.1, 11, dtype=torch.float64) + 5
    )
    test = (
        torch.randn(50, 2, 11, generator=g, dtype=torch.float64) * torch.linspace(3, 0.1, 11, dtype=torch.float64) + 5
    )
    for rank in (1, 3):
        pca = PCA(rank).fit(train.flatten(1).numpy())
        rec = torch.from_numpy(pca.inverse_transform(pca.transform(test.flatten(1).numpy())))
        expected = (rec - test.flatten(1)).norm(dim=1) / test.flatten(1).norm(dim=1)
        torch.testing.assert_close(pca_reconstruction_error(train, test, rank), expected, rtol=1e-8, atol=1e-10)


def test_fourier_encoder_in_the_loop_learns_the_reference():
    """The encoder, fed the env's x_d samples, converges to the env's designed C_xd (independent)."""
    from torchrl.data import Composite
    from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

    from metarl.modules.fourier_encoder import FourierEncoderConfig, encoder_state, make_fourier_encoder

    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=20.0))
    cfg = FourierEncoderConfig(omega0=0.9 * 2 * math.pi)
    state = encoder_state(cfg, 2, 2)
    primer = TensorDictPrimer(
        Composite({k: s for k, (s, _) in state.items()}, shape=(2,)),
        default_value={k: v for k, (_, v) in state.items()},
        reset_key="_reset",
    )
    loop = TransformedEnv(env, Compose(InitTracker(), primer))
    encoder = make_fourier_encoder(cfg, env.dt)
    from tensordict.nn import TensorDictSequential

    from metarl.modules.tensor_module import TensorModule as TM

    # any action: the plant does not matter here
    hold = TM(torch.nn.Identity(), in_keys={"input": keys.REF_VEL}, out_keys={"u": keys.ACTION})
    log = run_closed_loop(
        loop, TensorDictSequential(encoder, hold), log_keys=(keys.TIME, keys.REF_COEFFS, keys.REF_OMEGA), progress=False
    )
    torch.testing.assert_close(
        log[keys.REF_OMEGA][:, -1, 0], torch.full((2,), 2 * math.pi, dtype=torch.float64), atol=5e-3, rtol=0
    )
    torch.testing.assert_close(log[keys.REF_COEFFS][:, -1], env.reference.coeffs.expand(2, -1, -1), atol=0.02, rtol=0)


def test_nominal_latent_is_the_grid_minimum_of_the_nominal_plants_coefficient_error(trained):
    """z_nom (cgan_nominal's and direct_nominal's prior) against an independent search: the nominal plant's steady-state
    control from its inverse dynamics on x_d's samples, its TFS coefficients by least squares (tfs_fit), and the
    generator's relative error on a 0.05 grid over the box |z_j| <= 3. z_nom is the same for every plant of the batch
    (the family's nominal, not the drawn plants)."""
    from metarl.data.steady_state import pad_harmonics
    from metarl.fourier import tfs_fit
    from metarl.loop.controllers import nominal_latent_for

    cgan, _ = trained
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, uncertainty_pct=30.0, seed=4))
    z_nom = nominal_latent_for(env, cgan)
    assert z_nom.shape == (3, 2) and torch.equal(z_nom[0], z_nom[1]) and torch.equal(z_nom[0], z_nom[2])
    w = env.reference.omega
    t = torch.arange(400, dtype=torch.float64) / 400 * (2 * math.pi / w)
    p = env.plant.prepare(env.nominal.reshape(1, -1).expand(len(t), -1))
    u = env.plant.inverse_dynamics(env.reference(t, 0), env.reference(t, 1), env.reference(t, 2), p)  # (T, n)
    target = tfs_fit(t, u, w, cgan.n_u)  # (n, 2 n_u + 1)
    grid = torch.linspace(-3, 3, 121, dtype=torch.float64)
    zs = torch.cartesian_prod(grid, grid)
    label = pad_harmonics(env.reference.coeffs, cgan.n_x).expand(len(zs), -1, -1)
    with torch.no_grad():
        err = (cgan.generate(zs, label, torch.full((len(zs),), w, dtype=torch.float64)) - target).flatten(1).norm(
            dim=-1
        ) / target.norm()
        err_nom = (
            cgan.generate(z_nom[:1], label[:1], torch.full((1,), w, dtype=torch.float64)) - target
        ).norm() / target.norm()
    assert err_nom <= err.min() * 1.01 + 1e-4, (float(err_nom), float(err.min()), zs[err.argmin()])
