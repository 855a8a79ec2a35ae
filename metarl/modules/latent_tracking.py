"""The direct law of adaptive control on the latent: z adapted by the tracking error through the generator's Jacobian.

The windowed laws (:mod:`metarl.modules.latent_window`) fit z to a *prediction* residual, an indirect law on the latent.
This module is the direct law (Slotine & Li 1987; on learned features: CoML, Richards, Azizan, Slotine & Pavone, RSS
2021; Neural-Fly, O'Connell et al., Science Robotics 2022): the feedforward u_ss-hat = Phi(t)^T Gen(z | C_xd, omega)
(eq16) has the regressor

    Y_z(t) = d u_ss-hat / dz = Phi(t)^T dGen(C_xd, z)/dz      (B, n, l_z; AdaptiveCGANPolicy's held du/dz)

and z follows, every control period (explicit Euler), projected onto the box |z_j| <= z_bound,

    z_dot = -Gamma Y_z^T e_dz - sigma (z - z(0))

with e RISE's filtered error (eq18), in the sign convention of ``slotine_li``'s delta_dot = -gamma H^T Y^T e. Robust
adaptive control's modifications (Ioannou & Sun 1996, ch. 8) are options: ``leakage`` sigma (sigma-modification towards
the prior z(0)) and ``dead_zone`` d (e_dz = e max(0, 1 - d / |e|), no adaptation while |e| <= d); both 0 by default.
Gamma carries no number of the Table 2 arm:
- ``gain_scaling=box``: Gamma = gamma h^2 I with h = z_bound, as ``slotine_li`` scales its estimate to its box (z = h
  delta, delta_dot = -gamma h Y^T e);
- ``gain_scaling=jacobian``: Gamma = gamma M^-1, M = (1/T) int_T Y_z^T Y_z dt = sum_n J_n^T D J_n at z(0) on the run's
  reference (D = (1/T) int_T Phi Phi^T dt = diag(1/4, 1/2, ..., 1/2)), so that Y_z z_dot ~ -gamma e: gamma is the rate
  (N m per rad/s per s) at which the feedforward integrates the error, whatever the generator's scale. M is formed at a
  plant's first step from the held Jacobian there and carried.
Where u_ss-hat is affine in z and equals the plant's u_ss at some z*, V = 1/2 s^T M(q) s + 1/2 z~^T Gamma^-1 z~ (s = e /
lambda1) does not rise: the Slotine-Li argument with Y_z for Y (tests/test_latent_tracking.py checks it on such a
plant).

``law=tracking_composite`` adds the prediction error of the windowed estimator, the realized residual
(``law=realized``'s fit of the applied u over the replay's window through the generator at the realized trajectory's
label), weighted as ``slotine_li_composite`` weights its own (Slotine & Li 1989):

    z_dot = -Gamma (Y_z^T e_dz - kappa g / |W|) - sigma (z - z(0)),   g = sum_n J_n^T (P_u - Gen(z | C_x) G)

g is minus the gradient of 1/2 int_W |u - u_ss-hat(C_x)|^2 dt over the replay's window W, kappa = ``prediction_weight``.
The window's fit is formed at the end of each block (T / blocks_per_period) of t >=
``LatentAdaptationConfig.adapt_from`` with a full window, and its rate kappa Gamma g / |W| (``adapt/prediction_rate``)
is held over the next block: z stays continuous, a continuous-time composite law (stepping z by the block's share at its
end gave the same seed-1 medians to the printed digits, IAR included: a ramp and a step of u_ff have one total
variation).

Logged beside z: ``adapt/lambda_min``, lambda_min of (1/t) int_0^t Y_z^T Y_z dt at each block's end (the excitation: z
converges where it stays > 0); ``adapt/residual`` (composite) the realized residual's relative size; the steps taken
(``adapt/updates``) and those the box cut (``adapt/bound_hits``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.data.replay import min_eigenvalue
from metarl.modules.cgan_policy import HOLD_J
from metarl.modules.latent_window import ACC, DITHER, Z_HAT, LatentAdaptationConfig, LatentSource, WindowedLatentUpdate
from metarl.modules.tensor_module import TensorModule, as_numpy


class TrackingUpdateOutput(NamedTuple):
    """What :class:`TrackingLatentUpdate` returns each step: the carried state."""

    next_z_hat: torch.Tensor
    """(B, l_z) z after its step"""
    next_pred: torch.Tensor
    """(B, l_z) tracking_composite: the prediction term's rate kappa Gamma g / |W|, held over a block"""
    next_gain: torch.Tensor
    """(B, l_z, l_z) Gamma (formed at a plant's first step)"""
    next_excitation: torch.Tensor
    """(B, l_z, l_z) int_0^t Y_z^T Y_z dt"""
    next_acc: torch.Tensor
    """(B, 3 n, K) tracking_composite: the block's projections so far"""
    next_lam: torch.Tensor
    """(B, 1) lambda_min of the excitation per unit time, at the last block's end"""
    next_resid: torch.Tensor
    """(B, 1) tracking_composite: the realized residual's relative size at the last update"""
    next_updates: torch.Tensor
    """(B, 1) the steps of z so far"""
    next_hits: torch.Tensor
    """(B, 1) the steps the box cut"""


def period_gram(j: torch.Tensor) -> torch.Tensor:
    """M = (1/T) int_T Y_z^T Y_z dt = sum_n J_n^T D J_n (B, l_z, l_z) of dGen/dz ``j`` (B, n, K, l_z), with D = (1/T)
    int_T Phi Phi^T dt = diag(1/4, 1/2, ..., 1/2) (Phi = [1/2, cos h w t, sin h w t])."""
    K = j.shape[-2]
    D = torch.full((K,), 0.5, dtype=torch.float64)
    D[0] = 0.25
    return torch.einsum("bnkz,k,bnky->bzy", j.to(torch.float64), D, j.to(torch.float64))


def tracking_gain(cfg: LatentAdaptationConfig, j_hold: torch.Tensor) -> torch.Tensor:
    """Gamma (B, l_z, l_z) of the tracking laws from dGen/dz (B, n, K, l_z) at z(0) on the run's reference
    (gain_scaling=jacobian; see the module docstring)."""
    B, lz = j_hold.shape[0], j_hold.shape[-1]
    eye = torch.eye(lz, dtype=torch.float64).expand(B, lz, lz)
    if cfg.gain_scaling == "box":
        return cfg.tracking_gain * cfg.z_bound**2 * eye.clone()
    M = period_gram(j_hold)
    scale = M.diagonal(dim1=-2, dim2=-1).mean(-1).clamp(min=1e-300)[:, None, None]
    return cfg.tracking_gain * torch.linalg.inv(M + 1e-9 * scale * eye)


class TrackingLatentUpdate(nn.Module):
    """z's step of the tracking laws (the module docstring); tracking_composite's block sums and replay are those of a
    :class:`~metarl.modules.latent_window.WindowedLatentUpdate` (``self.window``)."""

    def __init__(self, cfg: LatentAdaptationConfig, cgan, z_init: torch.Tensor, dt: float, omega: float):
        super().__init__()
        self.cfg, self.dt, self.composite = cfg, float(dt), cfg.law == "tracking_composite"
        self.z_init = z_init.to(torch.float64)
        self.window = WindowedLatentUpdate(
            cfg, cgan, dt, omega
        )  # the block's clock; composite: its sums, replay and fit

    def step(self, t, z, e, du_dz, gain, pred=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One tracking step at t (B, 1), with the held prediction rate ``pred`` (B, l_z) of tracking_composite: (z + dt
        z_dot projected onto the box, whether the step is taken (B, 1), whether the box cut it (B, 1))."""
        cfg = self.cfg
        if cfg.dead_zone > 0:
            norm = e.norm(dim=-1, keepdim=True)
            e = e * (1 - cfg.dead_zone / norm.clamp(min=1e-300)).clamp(min=0.0)
        grad = du_dz.mT @ e.unsqueeze(-1)  # Y_z^T e, (B, l_z, 1)
        z_dot = -(gain @ grad).squeeze(-1)
        if cfg.leakage > 0:
            z_dot = z_dot - cfg.leakage * (z - self.z_init)
        if pred is not None:
            z_dot = z_dot + pred
        taken = t >= cfg.adapt_from - 1e-9
        return self.bounded(z, torch.where(taken, self.dt * z_dot, 0.0), taken)

    def bounded(self, z, step, taken) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z + step projected onto |z_j| <= z_bound, ``taken``, and whether the box acted on a taken step."""
        bound = self.cfg.z_bound
        z_new = z + step
        boxed = (z_new.abs() > bound).any(-1, keepdim=True) & taken
        return z_new.clamp(-bound, bound), taken, boxed

    def forward(
        self,
        t,
        x,
        x_d,
        u,
        u_ff,
        omega,
        is_init,
        z_hat,
        pred,
        e,
        du_dz,
        j_hold,
        gain,
        excitation,
        acc,
        lam,
        resid,
        updates,
        hits,
    ) -> TrackingUpdateOutput:
        window, dt = self.window, self.dt
        init = as_numpy(is_init)
        if init.any():
            keep = (~is_init).to(torch.float64)
            gain = torch.where(is_init.unsqueeze(-1), tracking_gain(self.cfg, j_hold), gain)
            excitation, acc, pred = excitation * keep.unsqueeze(-1), acc * keep.unsqueeze(-1), pred * keep
            updates, hits = updates * keep, hits * keep
            if init.all():
                window.replay.empty()
            else:
                window.replay.invalidate(is_init.squeeze(-1))
        excitation = excitation + dt * (du_dz.mT @ du_dz)
        z_hat, taken, boxed = self.step(t, z_hat, e, du_dz, gain, pred if self.composite else None)
        updates, hits = updates + taken.to(updates.dtype), hits + boxed.to(hits.dtype)
        if self.composite:
            acc, _ = window.accumulate(t, x, x_d, u, u_ff, omega, acc, torch.zeros_like(lam))
        ends = window.block_ends(t)
        if ends.any():
            end = torch.from_numpy(ends)
            pred, acc, lam, resid = self.close_block(end, t, omega, z_hat, pred, gain, excitation, acc, lam, resid)
        return TrackingUpdateOutput(z_hat, pred, gain, excitation, acc, lam, resid, updates, hits)

    def close_block(self, end, t, omega, z_hat, pred, gain, excitation, acc, lam, resid):
        """At the last step t (B, 1) of a block (the plants ``end``): lambda_min of the excitation per unit time, and
        with tracking_composite the block recorded in the replay and the prediction term's rate for the next block (the
        module docstring). Returns (pred, acc, lam, resid) after it. The fused loop (metarl.loop.fused.tracking_loop)
        calls it with the kernel's state."""
        cfg, window = self.cfg, self.window
        lam = torch.where(end, min_eigenvalue(excitation) / (t + self.dt), lam)
        if not self.composite:
            return pred, acc, lam, resid
        _, acc, _ = window.record_block(end, t, omega, acc, torch.zeros_like(lam), torch.zeros_like(z_hat))
        win = window.replay.window()
        due = end & (win["count"] >= (cfg.min_blocks or cfg.window)) & (t + self.dt >= cfg.adapt_from - 1e-9)
        if due.any():
            g, _, r = window.realized_fit(win, z_hat, omega)
            length = win["G"][:, 0, 0] * 4  # int_W (1/2)^2 dt = |W| / 4
            rate = cfg.prediction_weight * (gain @ (g / length.unsqueeze(-1)).unsqueeze(-1)).squeeze(-1)
            pred = torch.where(due, rate, pred)
            P_norm = win["P_u"].flatten(1).norm(dim=-1, keepdim=True).clamp(min=1e-12)
            resid = torch.where(due, r.flatten(1).norm(dim=-1, keepdim=True) / P_norm, resid)
        return pred, acc, lam, resid


CARRIED = {
    "z_hat": Z_HAT,
    "pred": keys.ADAPT_PREDICTION_RATE,
    "gain": keys.ADAPT_GAIN,
    "excitation": keys.ADAPT_EXCITATION,
    "acc": ACC,
    "lam": keys.ADAPT_LAMBDA_MIN,
    "resid": keys.ADAPT_RESIDUAL,
    "updates": keys.ADAPT_UPDATES,
    "hits": keys.ADAPT_BOUND_HITS,
}
"""TrackingUpdateOutput's carried state by its input's name, in its order"""


def make_tracking_modules(
    cfg: LatentAdaptationConfig, cgan, z_init: torch.Tensor, dt: float, omega: float
) -> tuple[TensorModule, list[TensorModule]]:
    """(the module giving the applied z before the CGAN policy, the tracking update after RISE)."""
    if not (math.isfinite(dt) and dt > 0 and math.isfinite(omega) and omega > 0):
        raise ValueError(f"dt and the reference's omega must be finite and > 0, got {dt}, {omega}")
    source = TensorModule(
        LatentSource(z_init),
        in_keys={"is_init": keys.IS_INIT, "z_hat": Z_HAT, "dither": DITHER},
        out_keys={"z": keys.LATENT_Z, "z_hat": Z_HAT, "dither": DITHER},
    )
    update = TensorModule(
        TrackingLatentUpdate(cfg, cgan, z_init, dt, omega),
        in_keys={
            "t": keys.TIME,
            "x": keys.POS,
            "x_d": keys.REF_POS,
            "u": keys.ACTION,
            "u_ff": keys.FF_U,
            "omega": keys.REF_OMEGA,
            "is_init": keys.IS_INIT,
            "e": keys.REG_E,
            "du_dz": keys.FF_DU_DZ,
            "j_hold": ("next", *HOLD_J),
            **{name: key for name, key in CARRIED.items() if name != "z_hat"},
            "z_hat": Z_HAT,
        },
        out_keys={f"next_{name}": ("next", *key) for name, key in CARRIED.items()},
    )
    return source, [update]


def tracking_state(cgan, batch: int) -> dict:
    """Carried state of the tracking laws, key -> (spec, initial value)."""
    n, K, lz, f64 = cgan.n_dof, 2 * cgan.n_u + 1, cgan.cfg.latent_dim, torch.float64
    shapes = {
        Z_HAT: (lz,),
        DITHER: (lz,),
        keys.ADAPT_PREDICTION_RATE: (lz,),
        keys.ADAPT_GAIN: (lz, lz),
        keys.ADAPT_EXCITATION: (lz, lz),
        ACC: (3 * n, K),
        keys.ADAPT_LAMBDA_MIN: (1,),
        keys.ADAPT_RESIDUAL: (1,),
        keys.ADAPT_UPDATES: (1,),
        keys.ADAPT_BOUND_HITS: (1,),
    }
    return {k: (Unbounded((batch, *s), dtype=f64), 0.0) for k, s in shapes.items()}
