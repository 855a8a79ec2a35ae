"""Does the latent encode the uncertainty? The best-z fit of a trained CGAN on held-out plants."""

from __future__ import annotations

import dataclasses

import torch

from metarl.data.steady_state import SteadyStateDataConfig, make_steady_state_data, sample_references
from metarl.envs import ReferenceConfig, make_plant
from metarl.modules.cgan import CGAN
from metarl.modules.cgan_policy import best_latent


def pca_reconstruction_error(train: torch.Tensor, test: torch.Tensor, rank: int) -> torch.Tensor:
    """Relative error of the best rank-``rank`` affine (PCA, fitted on ``train``) reconstruction of ``test``."""
    X, Y = train.flatten(1), test.flatten(1)
    mu = X.mean(0)
    V = torch.linalg.svd(X - mu, full_matrices=False).Vh[:rank].T
    return (((Y - mu) @ V @ V.T + mu) - Y).norm(dim=1) / Y.norm(dim=1)


def default_trajectory_samples(data_cfg: SteadyStateDataConfig, n: int, seed_offset: int):
    """``n`` samples of the default trajectory from a draw of its own (seed + ``seed_offset``),
    so the plants are outside the training draw."""
    on_default = dataclasses.replace(data_cfg.trajectories, default_fraction=1.0, perturbed_fraction=0.0)
    return make_steady_state_data(
        dataclasses.replace(data_cfg, n_samples=n, seed=data_cfg.seed + seed_offset, trajectories=on_default)
    )


def latent_fit(cgan: CGAN, data_cfg: SteadyStateDataConfig, held_out: int = 500, pca_fit: int = 4000) -> dict:
    """On ``held_out`` plants outside the training draw (another seed), on the default trajectory:
    the best-z relative coefficient errors (N,), the rank-l_z PCA errors of the same plants
    (PCA fitted on ``pca_fit`` other samples of the default trajectory), and the mean
    discriminator output on the real and on generated samples."""
    held = default_trajectory_samples(data_cfg, held_out, 10_000)
    fit_set = default_trajectory_samples(data_cfg, pca_fit, 20_000)
    x, w, C = held["x_coeffs"], held["omega"], held["u_coeffs"]
    g = torch.Generator().manual_seed(data_cfg.seed)
    with torch.no_grad():
        d_real = float(cgan.score(C, x, w).mean())
        d_fake = float(
            cgan.score(cgan.generate(torch.randn(held_out, cgan.cfg.latent_dim, generator=g), x, w), x, w).mean()
        )
    _, gen = best_latent(cgan, x, w, C)
    return {
        "generator": gen,
        "pca": pca_reconstruction_error(fit_set["u_coeffs"], C, cgan.cfg.latent_dim),
        "d_real": d_real,
        "d_fake": d_fake,
    }


def held_out_references(data_cfg: SteadyStateDataConfig, n: int, seed_offset: int = 30_000) -> list:
    """``n`` references drawn from the data's random-reference ranges with a seed of their own (not the training
    draw's), as ReferenceConfigs: the held-out references of the latent study."""

    g = torch.Generator().manual_seed(data_cfg.seed + seed_offset)
    random_only = dataclasses.replace(
        data_cfg, trajectories=dataclasses.replace(data_cfg.trajectories, default_fraction=0.0, perturbed_fraction=0.0)
    )
    C, omega = sample_references(random_only, n, make_plant(data_cfg.plant).n_dof, g)
    nx = (C.shape[-1] - 1) // 2
    return [
        ReferenceConfig(
            offset=(C[i, :, 0] / 2).tolist(),
            cos=C[i, :, 1 : nx + 1].tolist(),
            sin=C[i, :, nx + 1 :].tolist(),
            omega=float(omega[i]),
        )
        for i in range(n)
    ]


def latent_fit_held_out(
    cgan: CGAN, data_cfg: SteadyStateDataConfig, references: int = 5, held_out: int = 100, pca_fit: int = 1000
) -> dict:
    """:func:`latent_fit` on each of ``references`` held-out references (held-out plants on each, the PCA bound fitted
    per
    reference on other plants of it): the errors of all, concatenated."""
    fits = [
        latent_fit(cgan, dataclasses.replace(data_cfg, reference=ref), held_out, pca_fit)
        for ref in held_out_references(data_cfg, references)
    ]
    return {k: torch.cat([f[k] for f in fits]) for k in ("generator", "pca")}
