"""The conditional GAN of the steady-state policy (Mirza & Osindero 2014; eq16).

Generator Gen(z | C_xd, omega) -> C_uss and discriminator D(C_uss | C_xd, omega) -> (0, 1), both
MLPs on standardised inputs. The label is the flattened C_xd with omega; the target the
flattened C_uss. The standardisation constants come from the training set and are buffers, so
a checkpoint carries them. Networks run in float32; inputs are converted at the boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

GENERATOR_FORMS = ("mlp", "affine")


@dataclass
class CGANConfig:
    """Sizes of the CGAN."""

    latent_dim: int = 2
    """l_z, the dimension of the latent z (the policy's tunable parameters)"""
    hidden: int = 256
    """width of the hidden layers"""
    layers: int = 3
    """hidden layers of the generator"""
    disc_layers: int = 2
    """hidden layers of the discriminator"""
    encoder_layers: int = 2
    """hidden layers of an encoder E(C_uss | C_xd, omega) -> (mu, log var) of z used in
    training only (the cVAE-GAN term of the loss, Larsen et al. 2016; Zhu et al. 2017);
    0 = no encoder, the plain CGAN"""
    target_scaling: str = "global"
    """standardise C_uss per coefficient (per_dim) or by one common std (global: the large
    low harmonics keep their weight, as in the relative coefficient error)"""
    generator_form: str = "mlp"
    """the generator in z: mlp (one MLP of [z, label]) or affine (Gen = g0(C) + G1(C) z, one MLP of the label
    giving g0 and G1, after Blanke & Lelarge 2023's task-affine models: dGen/dz = G1(C) whatever z)"""

    def __post_init__(self):
        for name, least in (("latent_dim", 1), ("hidden", 1), ("layers", 1), ("disc_layers", 1), ("encoder_layers", 0)):
            if getattr(self, name) < least:
                raise ValueError(f"{name} must be >= {least} (a CGAN size), got {getattr(self, name)}")
        if self.target_scaling not in ("per_dim", "global"):
            raise ValueError(f"target_scaling must be per_dim or global, got {self.target_scaling!r}")
        if self.generator_form not in GENERATOR_FORMS:
            raise ValueError(f"generator_form must be one of {GENERATOR_FORMS}, got {self.generator_form!r}")


class GeneratorConstants(NamedTuple):
    """What the compiled generator takes from :class:`CGAN` (float32 numpy views)."""

    weights: tuple
    """the Linear layers' weights, (out, in) each"""
    biases: tuple
    """their biases"""
    slope: float
    """the LeakyReLU's negative slope"""
    target_std: np.ndarray
    target_mean: np.ndarray


def mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods, d = [], n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.LeakyReLU(0.2)]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


class AffineInLatent(nn.Module):
    """Gen(z | label) = g0(label) + G1(label) z on standardised inputs and targets: one MLP of the label gives g0
    (target_dim) and G1 (target_dim x l_z). Called, as the MLP generator, on [z, label]."""

    def __init__(self, latent_dim: int, label_dim: int, target_dim: int, hidden: int, layers: int):
        super().__init__()
        self.latent_dim, self.target_dim = latent_dim, target_dim
        self.net = mlp(label_dim, target_dim * (1 + latent_dim), hidden, layers)

    def parts(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z (..., l_z), g0 (..., target_dim), G1 (..., target_dim, l_z)) of the input [z, label]."""
        z, out = h[..., : self.latent_dim], self.net(h[..., self.latent_dim :])
        return (
            z,
            out[..., : self.target_dim],
            out[..., self.target_dim :].unflatten(-1, (self.target_dim, self.latent_dim)),
        )

    def value_and_jacobian(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Gen (..., target_dim), dGen/dz = G1 (..., target_dim, l_z)) at the input [z, label]."""
        z, g0, G1 = self.parts(h)
        return g0 + (G1 @ z.unsqueeze(-1)).squeeze(-1), G1

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.value_and_jacobian(h)[0]


class CGAN(nn.Module):
    """Generator and discriminator with the standardisation of labels and targets.

    Shapes: ``x_coeffs`` (..., n, 2 n_x + 1), ``omega`` (...), ``u_coeffs`` (..., n, 2 n_u + 1),
    ``z`` (..., l_z).
    """

    def __init__(self, cfg: CGANConfig, n_dof: int, n_x: int, n_u: int):
        super().__init__()
        self.cfg, self.n_dof, self.n_x, self.n_u = cfg, n_dof, n_x, n_u
        self.label_dim = n_dof * (2 * n_x + 1) + 1
        self.target_dim = n_dof * (2 * n_u + 1)
        self.generator = (
            AffineInLatent(cfg.latent_dim, self.label_dim, self.target_dim, cfg.hidden, cfg.layers)
            if cfg.generator_form == "affine"
            else mlp(cfg.latent_dim + self.label_dim, self.target_dim, cfg.hidden, cfg.layers)
        )
        self.discriminator = mlp(self.target_dim + self.label_dim, 1, cfg.hidden, cfg.disc_layers)
        self.encoder = (
            mlp(self.target_dim + self.label_dim, 2 * cfg.latent_dim, cfg.hidden, cfg.encoder_layers)
            if cfg.encoder_layers
            else None
        )
        for name, dim in (("label", self.label_dim), ("target", self.target_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    def fit_normalization(self, x_coeffs: torch.Tensor, omega: torch.Tensor, u_coeffs: torch.Tensor) -> None:
        """Standardise labels and targets by the training set's mean and std."""
        label, target = self.label(x_coeffs, omega), u_coeffs.flatten(-2).float()
        self.label_mean.copy_(label.mean(0))
        self.label_std.copy_(label.std(0).clamp(min=1e-6))
        self.target_mean.copy_(target.mean(0))
        std = (
            target.std(0)
            if self.cfg.target_scaling == "per_dim"
            else (target - target.mean(0)).pow(2).mean().sqrt().expand(target.shape[-1])
        )
        self.target_std.copy_(std.clamp(min=1e-6))

    def label(self, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """The raw label vector [C_xd flattened, omega] in float32."""
        if x_coeffs.shape[-2:] != (self.n_dof, 2 * self.n_x + 1):
            raise ValueError(
                f"C_xd must have shape (..., {self.n_dof}, {2 * self.n_x + 1}), got {tuple(x_coeffs.shape)}"
            )
        return torch.cat([x_coeffs.flatten(-2), torch.as_tensor(omega).unsqueeze(-1).to(x_coeffs.dtype)], -1).float()

    def normalized_label(self, x_coeffs, omega):
        """The label (C_xd, omega) standardised as in training, (..., label_dim)."""
        return (self.label(x_coeffs, omega) - self.label_mean) / self.label_std

    def generate_normalized(self, z: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Gen(z | label) in the standardised target space, (..., target_dim)."""
        label = self.normalized_label(x_coeffs, omega)
        z = z.float().expand(*label.shape[:-1], -1)
        return self.generator(torch.cat([z, label], -1))

    def generate(self, z: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """C_uss-hat = Gen(z | C_xd, omega) (eq16), (..., n, 2 n_u + 1), float64."""
        out = self.generate_normalized(z, x_coeffs, omega) * self.target_std + self.target_mean
        return out.double().unflatten(-1, (self.n_dof, 2 * self.n_u + 1))

    def generate_with_jacobian(
        self, z: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """C_uss-hat (B, n, 2 n_u + 1) and its Jacobian dC/dz (B, n, 2 n_u + 1, l_z), float64.

        One forward pass carrying the l_z tangents along (forward mode through the MLP's Linear
        and LeakyReLU layers), for the adaptors' chain rule (eq3.22, eq4.13). Its compiled form is
        :class:`metarl.loop.fused.generator.CompiledCGAN`.
        """
        h = self.generator_input(z, x_coeffs, omega)
        lz = self.cfg.latent_dim
        shape = (self.n_dof, 2 * self.n_u + 1)
        if isinstance(self.generator, AffineInLatent):  # dGen/dz = G1(label), exactly
            out, G1 = self.generator.value_and_jacobian(h)
            C = (out * self.target_std + self.target_mean).double().unflatten(-1, shape)
            return C, (G1 * self.target_std.unsqueeze(-1)).double().unflatten(-2, shape)
        first = self.generator[0]
        tangent = first.weight[:, :lz].T.expand(*h.shape[:-1], lz, -1)  # d(first layer)/dz, (B, l_z, hidden)
        h = first(h)
        for layer in list(self.generator)[1:]:
            if isinstance(layer, nn.Linear):
                h, tangent = layer(h), tangent @ layer.weight.T
            elif isinstance(layer, nn.LeakyReLU):
                slope = torch.where(h > 0, 1.0, layer.negative_slope)
                h, tangent = layer(h), tangent * slope.unsqueeze(-2)
            else:  # pragma: no cover - the generator is built by mlp
                raise TypeError(f"unexpected generator layer {layer}")
        C = (h * self.target_std + self.target_mean).double().unflatten(-1, shape)
        J = (tangent * self.target_std).double().transpose(-1, -2).unflatten(-2, shape)
        return C, J

    @property
    def compiles(self) -> bool:
        """Whether the generator has the compiled form of metarl.loop.fused (the MLP of [z, label])."""
        return self.cfg.generator_form == "mlp"

    def generator_input(self, z: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """[z, standardised label] (..., l_z + label_dim), float32: the generator's input."""
        label = self.normalized_label(x_coeffs, omega)
        return torch.cat([z.float().expand(*label.shape[:-1], -1), label], -1)

    def kernel_constants(self) -> GeneratorConstants:
        """The generator's layers and the target's de-standardisation as numpy views (they follow in-place
        updates of the parameters), for its compiled form (the MLP generator only: see :attr:`compiles`)."""
        if not self.compiles:
            raise ValueError("the affine-in-z generator has no compiled form: its Jacobian is one torch pass")
        linears = [m for m in self.generator if isinstance(m, nn.Linear)]
        slope = next(m.negative_slope for m in self.generator if isinstance(m, nn.LeakyReLU))
        return GeneratorConstants(
            tuple(m.weight.detach().numpy() for m in linears),
            tuple(m.bias.detach().numpy() for m in linears),
            float(slope),
            self.target_std.numpy(),
            self.target_mean.numpy(),
        )

    def normalize_target(self, u_coeffs: torch.Tensor) -> torch.Tensor:
        return (u_coeffs.flatten(-2).float() - self.target_mean) / self.target_std

    def encode_normalized(
        self, target_n: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder's (mu, log var) of z for a standardised target (training aid)."""
        if self.encoder is None:
            raise RuntimeError("this CGAN has no encoder (CGANConfig.encoder_layers = 0)")
        label = self.normalized_label(x_coeffs, omega).expand(*target_n.shape[:-1], -1)
        return self.encoder(torch.cat([target_n, label], -1)).chunk(2, -1)

    def logit_normalized(self, target_n: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Discriminator logit on a standardised target, (...)."""
        label = self.normalized_label(x_coeffs, omega).expand(*target_n.shape[:-1], -1)
        return self.discriminator(torch.cat([target_n, label], -1)).squeeze(-1)

    def score(self, u_coeffs: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """D(C_uss | C_xd, omega) in (0, 1): ~1/2 on the training distribution at the optimum."""
        return torch.sigmoid(self.logit_normalized(self.normalize_target(u_coeffs), x_coeffs, omega))


LOG2 = math.log(2.0)
