"""The conditional generator as the steady-state policy in the loop (eq16), and the best-z search."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.data.steady_state import pad_harmonics
from metarl.fourier import tfs_kernel
from metarl.modules.cgan import CGAN
from metarl.modules.tensor_module import TensorModule, as_numpy


class CGANPolicyOutput(NamedTuple):
    """What :class:`CGANPolicy` returns each step."""

    coeffs: torch.Tensor
    """(B, n, 2 n_u + 1) C_uss-hat = Gen(z | C_xd, omega)"""
    u: torch.Tensor
    """(B, n) u_ss-hat = C_uss-hat Phi(t) (eq16)"""
    z: torch.Tensor
    """(B, l_z) the z used this step (logged)"""
    next_z: torch.Tensor
    """(B, l_z) that z, carried"""


class AdaptiveCGANPolicyOutput(NamedTuple):
    """What :class:`AdaptiveCGANPolicy` returns each step."""

    coeffs: torch.Tensor
    """(B, n, 2 n_u + 1) C_uss-hat, linearised about the last refresh"""
    u: torch.Tensor
    """(B, n) u_ss-hat = C_uss-hat Phi(t) (eq16)"""
    du_dz: torch.Tensor
    """(B, n, l_z) du_ss-hat/dz = Phi^T dGen/dz(z_k)"""
    next_c_hold: torch.Tensor
    """(B, n, 2 n_u + 1) the held Gen(z_k), carried"""
    next_j_hold: torch.Tensor
    """(B, n, 2 n_u + 1, l_z) the held dGen/dz(z_k), carried"""
    next_z_hold: torch.Tensor
    """(B, l_z) z_k, carried"""


class CGANPolicy(nn.Module):
    """u_ss-hat = Gen(z | C_xd, omega) Phi_omega^{n_u}(t)  (eq16) with z fixed per plant.

    z is per-plant carried state: at the first step (``is_init``) it is set to ``z_init``
    (B, l_z) and afterwards carried unchanged (an adaptive z goes through
    :class:`AdaptiveCGANPolicy`). The generator is shared by the batch and runs in float32; the
    control is float64. Its output is cached while z and the label do not change.
    """

    def __init__(self, cgan: CGAN, z_init: torch.Tensor):
        super().__init__()
        if z_init.ndim != 2 or z_init.shape[-1] != cgan.cfg.latent_dim or not torch.isfinite(z_init).all():
            raise ValueError(f"z_init must be a finite (B, {cgan.cfg.latent_dim}) tensor, got {tuple(z_init.shape)}")
        self.cgan = cgan.eval()
        self.z_init = z_init.to(torch.float64)
        self._cache = None  # (z, C_xd, omega, C)

    def _generate(self, z, x_coeffs, omega):
        c = self._cache
        if (
            c is not None
            and c[0].shape == z.shape
            and c[1].shape == x_coeffs.shape
            and torch.equal(c[0], z)
            and torch.equal(c[1], x_coeffs)
            and torch.equal(c[2], omega)
        ):
            return c[3]
        with torch.no_grad():
            C = self.cgan.generate(z, x_coeffs, omega)
        self._cache = (z.clone(), x_coeffs.clone(), omega.clone(), C)
        return C

    def forward(self, t, x_coeffs, omega, is_init, z) -> CGANPolicyOutput:
        z = torch.where(is_init, self.z_init, z)
        if x_coeffs.shape[-1] != 2 * self.cgan.n_x + 1:  # a reference with fewer harmonics than the CGAN's labels
            x_coeffs = pad_harmonics(x_coeffs, self.cgan.n_x)
        phi = tfs_kernel(t.squeeze(-1), omega.squeeze(-1), self.cgan.n_u)  # (B, 2 n_u + 1)
        C = self._generate(z, x_coeffs, omega.squeeze(-1))  # (B, n, 2 n_u + 1)
        u = (C * phi.unsqueeze(-2)).sum(-1)
        return CGANPolicyOutput(C, u, z, z)  # z: the one used this step (logged), and carried


class SwitchedLatent(nn.Module):
    """z = z_before until ``t_switch``, z_after from then on (B, l_z) each: a latent bound, not a controller."""

    def __init__(self, z_before: torch.Tensor, z_after: torch.Tensor, t_switch: float):
        super().__init__()
        self.z_before, self.z_after, self.t_switch = (
            z_before.to(torch.float64),
            z_after.to(torch.float64),
            float(t_switch),
        )

    def forward(self, t):
        return torch.where(t >= self.t_switch - 1e-9, self.z_after, self.z_before)


def make_switched_latent(z_before: torch.Tensor, z_after: torch.Tensor, t_switch: float) -> TensorModule:
    """The latent of the cgan_ideal bound, written each step before the CGAN policy (which then holds it)."""
    return TensorModule(
        SwitchedLatent(z_before, z_after, t_switch), in_keys={"t": keys.TIME}, out_keys={"z": keys.LATENT_Z}
    )


def make_cgan_policy(cgan: CGAN, z_init: torch.Tensor) -> TensorModule:
    return TensorModule(
        CGANPolicy(cgan, z_init),
        in_keys={
            "t": keys.TIME,
            "x_coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "is_init": keys.IS_INIT,
            "z": keys.LATENT_Z,
        },
        out_keys={"coeffs": keys.FF_COEFFS, "u": keys.FF_U, "z": keys.LATENT_Z, "next_z": ("next", *keys.LATENT_Z)},
    )


class AdaptiveCGANPolicy(nn.Module):
    """eq16 for a z written every step by an adaptor, with the generator refreshed every
    ``refresh_every`` control periods and linearised in between:

        C_uss-hat(z) = Gen(z_k) + dGen/dz(z_k) (z - z_k),   z_k = z at the last refresh,

    (a first-order hold; exact at the refresh steps, error O(|z - z_k|^2) between them), so the
    generator and its Jacobian, the costliest part of an adaptive step, run once per refresh.
    Also returns du_ss-hat/dz = Phi^T dGen/dz(z_k) (B, n, l_z) for the direct adaptor (eq3.22).
    The held Gen(z_k), dGen/dz(z_k) and z_k are per-plant carried state; a plant refreshes at
    its first step and whenever round(t / dt) is a multiple of ``refresh_every``.
    """

    def __init__(self, cgan: CGAN, dt: float, refresh_every: int = 1):
        super().__init__()
        if refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1, got {refresh_every}")
        self.cgan, self.dt, self.refresh_every = cgan.eval(), dt, refresh_every

    def forward(self, t, x_coeffs, omega, z, is_init, c_hold, j_hold, z_hold) -> AdaptiveCGANPolicyOutput:
        c_hold, j_hold, z_hold = self.refresh(t, x_coeffs, omega, z, is_init, c_hold, j_hold, z_hold)
        C, u, du_dz = self.held_output(t, omega, c_hold, j_hold, z, z_hold)
        return AdaptiveCGANPolicyOutput(C, u, du_dz, c_hold, j_hold, z_hold)

    def refresh(self, t, x_coeffs, omega, z, is_init, c_hold, j_hold, z_hold):
        """The held Gen(z_k), dGen/dz(z_k) and z_k, evaluated afresh at a reset and every ``refresh_every`` periods."""
        refresh_np = as_numpy(is_init) | (
            (np.rint(as_numpy(t) / self.dt) % self.refresh_every) == 0
        )  # (B, 1); numpy: tiny masks
        if not refresh_np.any():
            return c_hold, j_hold, z_hold
        if x_coeffs.shape[-1] != 2 * self.cgan.n_x + 1:
            x_coeffs = pad_harmonics(x_coeffs, self.cgan.n_x)
        with torch.no_grad():
            C_new, J_new = self.cgan.generate_with_jacobian(z, x_coeffs, omega.squeeze(-1))
        if refresh_np.all():
            return C_new, J_new, z
        r = torch.from_numpy(refresh_np)
        return (
            torch.where(r.view(-1, 1, 1), C_new, c_hold),
            torch.where(r.view(-1, 1, 1, 1), J_new, j_hold),
            torch.where(r, z, z_hold),
        )

    def held_output(self, t, omega, c_hold, j_hold, z, z_hold):
        """C = Gen(z_k) + dGen/dz(z_k) (z - z_k), u = C Phi(t) (eq16) and du/dz = Phi^T dGen/dz(z_k)."""
        C = c_hold + (j_hold * (z - z_hold)[:, None, None, :]).sum(-1)
        phi = tfs_kernel(t.squeeze(-1), omega.squeeze(-1), self.cgan.n_u)  # (B, 2 n_u + 1)
        u = (C * phi.unsqueeze(-2)).sum(-1)
        du_dz = (j_hold * phi[:, None, :, None]).sum(-2)
        return C, u, du_dz


HOLD_C, HOLD_J, HOLD_Z = ("ff", "gen_hold"), ("ff", "jac_hold"), ("ff", "z_hold")


def make_adaptive_cgan_policy(cgan: CGAN, dt: float, refresh_every: int) -> TensorModule:
    return TensorModule(
        AdaptiveCGANPolicy(cgan, dt, refresh_every),
        in_keys={
            "t": keys.TIME,
            "x_coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "z": keys.LATENT_Z,
            "is_init": keys.IS_INIT,
            "c_hold": HOLD_C,
            "j_hold": HOLD_J,
            "z_hold": HOLD_Z,
        },
        out_keys={
            "coeffs": keys.FF_COEFFS,
            "u": keys.FF_U,
            "du_dz": keys.FF_DU_DZ,
            "next_c_hold": ("next", *HOLD_C),
            "next_j_hold": ("next", *HOLD_J),
            "next_z_hold": ("next", *HOLD_Z),
        },
    )


def adaptive_cgan_state(cgan: CGAN, batch: int) -> dict:
    """Carried state of the adaptive CGAN policy (the held generator output, Jacobian and z)."""
    f64, shape, lz = torch.float64, (cgan.n_dof, 2 * cgan.n_u + 1), cgan.cfg.latent_dim
    return {
        HOLD_C: (Unbounded((batch, *shape), dtype=f64), 0.0),
        HOLD_J: (Unbounded((batch, *shape, lz), dtype=f64), 0.0),
        HOLD_Z: (Unbounded((batch, lz), dtype=f64), 0.0),
    }


def cgan_state(cgan: CGAN, batch: int) -> dict:
    """Carried state of the CGAN policy, key -> (spec, initial value)."""
    return {keys.LATENT_Z: (Unbounded((batch, cgan.cfg.latent_dim), dtype=torch.float64), 0.0)}


def best_latent(
    cgan: CGAN,
    x_coeffs: torch.Tensor,
    omega: torch.Tensor,
    target: torch.Tensor,
    starts: int = 16,
    iters: int = 400,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """argmin_z |Gen(z | C_xd, omega) - C_uss| per sample (generator fixed), by Adam from
    ``starts`` random starts; the error is measured in the raw coefficient space (the
    standardised output times the training std), the space of the returned relative error.

    Returns (z (N, l_z) float64, relative coefficient error |C-hat - C| / |C| (N,)).
    """
    g = torch.Generator().manual_seed(seed)
    N = target.shape[0]
    z = torch.randn(starts, N, cgan.cfg.latent_dim, generator=g).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=0.05)
    goal = cgan.normalize_target(target)
    xs, ws = x_coeffs.expand(starts, *x_coeffs.shape), omega.expand(starts, *omega.shape)
    for p in cgan.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(iters):
            loss = (((cgan.generate_normalized(z, xs, ws) - goal) * cgan.target_std) ** 2).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        for p in cgan.parameters():
            p.requires_grad_(True)
    with torch.no_grad():
        err = (cgan.generate(z, xs, ws) - target).flatten(-2).norm(dim=-1) / target.flatten(-2).norm(
            dim=-1
        )  # (starts, N)
        best = err.argmin(0)
        idx = torch.arange(N)
        return z[best, idx].double(), err[best, idx]
