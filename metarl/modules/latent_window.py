"""The direct approach that adapts: a windowed, model-free adaptation of the latent z.

The paper's direct law (eq4.10-eq4.14, :mod:`metarl.modules.meta_rl`, the ``direct_paper``
controller) does not steer z here (docs/adaptation.md). This module keeps the paper's structure (the
generator fixed, z adapted online from the closed loop's signals, a concurrent-learning replay
whose excitation matrix is monitored) with laws that use what tells how wrong z is. The signals:
u the applied control, u_ss-hat = Phi(t)^T Gen(z | C_xd, omega) the feedforward (eq16), u_fb =
u - u_ss-hat what the feedback (RISE) adds, x the measured positions. The replay
(:class:`metarl.data.block_replay.BlockReplay`) holds their projections on the TFS kernel over
the last p blocks; over that window W, for a TFS coefficient matrix C,

    E_W(C; s) = int_W |s(t) - C Phi(t)|^2 dt = const - 2 <P_s, C> + <C G, C>,   P_s = int_W s Phi^T, G = int_W Phi
    Phi^T.

A block is T / ``blocks_per_period`` of the reference's period T and the window ``window_periods`` periods,
so the laws scale with the reference, not with the Table 2 arm's numbers (on the paper's 1 s reference at
1 ms: blocks of 100 control periods, a 20-block window); their steps are Gauss-Newton steps, invariant to the
torque's scale (H and g both scale with it, the damping is relative to H). Every block, with t >= ``start``
and a full window, each plant takes a damped Gauss-Newton step of size ``rate`` on its own z:

    z <- proj_box( z + trust( rate (H + mu I)^-1 g ) ),   H = sum J^T G J (the excitation matrix),  g = sum J^T r

where trust() cuts a step longer than ``trust`` to that length (a trust region; the cut steps and those the box
projection acted on are counted in ``adapt/bound_hits`` beside ``adapt/updates``, and a run reports the plants
whose z keeps hitting its bounds).

- ``fel``, feedback-error learning in the latent (Kawato et al. 1987; Nakanishi & Schaal 2004):
  r = P_fb = int_W u_fb Phi^T and J = dGen/dz at the reference's label, so g = int_W Y^T u_fb dt
  and H = int_W Y^T Y dt with Y = Phi^T dGen/dz: the normalised FEL law z-dot ~ (int Y^T Y)^-1 int Y^T u_fb
  averaged over the window (the concurrent-learning replay of the last blocks). Its fixed point is
  int Y^T u_fb = 0.
- ``realized``, FEL with the label of the realized trajectory (ours): u = ID_theta(x) holds along
  whatever trajectory x the plant follows, so over the window the applied u is the steady-state
  control of the *realized* x, whose TFS coefficients C_x = P_x G^-1 the generator takes as its
  label: r = P_u - Gen(z | C_x) G, J = dGen/dz at C_x. This is an output-error identification of z
  through the generator (the generator is the model; no plant equation or parameter is used) and,
  unlike FEL, its target does not depend on how the loop shapes u_fb: in a low-gain loop x != x_d
  and u != u_ss(x_d) (the closed-loop identification bias, Boeren & Oomen 2013), which FEL
  mistakes for a latent error. With x = x_d it is FEL: Gen(z | C_xd) G = P_ff.
- ``advantage``, a compatible-advantage critic with a dither (Silver et al. 2014; Peters &
  Schaal 2008; Tallec et al. 2019): each block applies z + eps, eps ~ N(0, sigma^2 I) held for the
  block; the block's cost c = int (q |x-tilde|_1 + r |u_fb|_1) dt weighs the feedback's effort
  instead of the total u (with RISE in the loop the total u tends to the plant's inverse dynamics
  whatever z is; u_fb is what a wrong z costs). The n-block discounted return R_i of the blocks
  after block i, less a value baseline (its mean over the replay), is regressed on the compatible
  features psi_i = eps_i / sigma (ridge least squares over the replay) and z descends along the
  natural gradient: the fitted w. ``rate`` scales that step, ``damping`` is the ridge.

- ``composite``, the realized residual in a recursive estimator with a short memory (the adaptive-control
  anchors' answer to speed: Slotine & Li's composite adaptation, Automatica 25(4) 1989, with a least-squares
  gain; Neural-Fly's Kalman-Bucy update, O'Connell et al., Science Robotics 2022; recursive least squares with
  exponential forgetting, Ljung & Soederstroem 1983): the information matrix Lambda (the inverse covariance of
  z-hat) is carried per plant and, every block,

      Lambda <- lambda Lambda + H_o,   z <- z + trust( (Lambda + mu I)^-1 g_o ),   lambda = exp(-1 / (memory_periods x
      blocks_per_period))

  an extended Kalman step in information form, with the window's realized residual as the observation (its
  H and g divided by the blocks it spans, each sample counted once over the updates it enters;
  ``observation=block``: the block's own residual). The first update starts from Lambda's steady state
  H_o / (1 - lambda), not from a flat prior's full step on the initial transient. P = Lambda^-1 is bounded
  relative to the information held (mu = ``damping`` x Lambda's mean diagonal) and by the trust region.

z(0) is ``z_init``: zero (the centre of the latent's prior) or nominal (z_nom, the best z of the family's
nominal plant on the run's reference, computed offline: the EKF's prior is the nominal plant too).

The excitation matrix H (per unit time of the window) and its lambda_min are carried and
logged, beside the relative residual |r|/|P_u| of the fit. The generator stays fixed. z is
projected onto the box |z_j| <= ``z_bound`` (the region the generator was trained on); the law
has no integrator beyond z itself, so the projection needs no separate anti-windup.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.data.block_replay import BlockReplay
from metarl.data.replay import min_eigenvalue
from metarl.data.steady_state import pad_harmonics
from metarl.fourier import tfs_kernel
from metarl.modules.meta_generator_config import GENERATORS, MetaGeneratorConfig
from metarl.modules.tensor_module import TensorModule, as_numpy

LATENT_LAWS = ("realized", "fel", "advantage", "composite", "tracking", "tracking_composite")
TRACKING_LAWS = (
    "tracking",
    "tracking_composite",
)  # the tracking error through the generator's Jacobian (metarl.modules.latent_tracking)
GAIN_SCALINGS = ("box", "jacobian")
LATENT_PRIORS = (
    "zero",
    "nominal",
)  # z(0): the centre of the latent's prior, or the nominal plant's latent z_nom on the run's reference


@dataclass
class LatentAdaptationConfig:
    """The latent adaptation of the direct controller (law, window, step, projection)."""

    law: str = "tracking_composite"
    """realized (FEL on the realized trajectory's label), fel (feedback-error learning), advantage (dithered compatible
    critic), composite (recursive least squares on the realized residual, carried covariance), tracking (the tracking
    error through the generator's Jacobian, every step: metarl.modules.latent_tracking) or tracking_composite (tracking
    plus the realized residual's prediction error; the default: on the seed-1 and seed-2 populations it beats realized
    and indirect in eta on every benchmark scenario, docs/adaptation.md)"""
    z_init: str = "zero"
    """the prior z(0): zero (the centre of the latent's prior) or nominal (z_nom, the best z of the family's nominal
    plant on the run's reference, as the EKF's theta(0))"""
    blocks_per_period: int = 10
    """blocks per period T of the reference: a block (the replay's unit and the update interval) is T /
    blocks_per_period, rounded to control periods"""
    window_periods: float = 2.0
    """reference periods the replay holds: the fit's window (window_periods x blocks_per_period blocks, rounded)"""
    rate: float = 0.05
    """fraction of the damped Gauss-Newton (or natural-gradient) step taken per block"""
    damping: float = 1e-3
    """Levenberg-Marquardt damping mu of (H + mu I), relative to H's mean diagonal (the advantage law's ridge)"""
    start: float | None = None
    """no update before this time (s); None: the law's own, 2 s for the windowed laws (the initial transient is not a
    steady state) and 0 for the tracking laws (a direct law adapts from the first step, as slotine_li; tuned on seed 1:
    docs/adaptation.md)"""
    min_blocks: int = 0
    """blocks the replay must hold before a step (0 = a full window; fewer: steps start before the window fills)"""
    line_search: int = 0
    """realized: try the steps rate 2^-j, j < line_search, and take the one (or none) with the smallest fit error over
    the window (0 = the plain step of size rate)"""
    z_bound: float = 3.0
    """project z onto |z_j| <= z_bound (the generator's trained region)"""
    trust: float = 0.25
    """trust region: no update moves z by more than this (Euclidean) per block; a step cut by it or by the box is
    counted (adapt/bound_hits)"""
    memory_periods: float = 0.5
    """composite: the time constant of the information's exponential forgetting, in reference periods: lambda = exp(-1
    / (memory_periods x blocks_per_period)) per block"""
    observation: str = "window"
    """composite: the residual observed at each block: window (the realized residual over the replay's window, weighted
    1 / blocks held: its overlap with the next) or block (the block's own)"""
    reset_ratio: float = math.inf
    """composite, covariance resetting: when the relative residual over the last reference period exceeds reset_ratio x
    its average over the memory, the information is scaled by reset_scale (inf: never)"""
    reset_scale: float = 0.1
    """composite: the information's scale at a reset (the covariance grows by its inverse)"""
    tracking_gain: float = 2.0
    """tracking laws: gamma of z_dot = -Gamma Y_z^T e; Gamma = gamma z_bound^2 I (gain_scaling=box) or gamma M^-1
    (jacobian); tuned once on the seed-1 population (payload_link1 and held_out_references, 50 plants each, from t = 0:
    median eta 0.95 / 0.96 / 0.95 and 0.85 / 0.86 / 0.86 at gamma 1 / 2 / 3, IAR 1.08-1.16 / 1.18-1.20 / 1.25-1.27 x
    the oracle's): 2, the largest within IAR <= 1.2 x the oracle's; docs/adaptation.md"""
    gain_scaling: str = "box"
    """tracking laws: box (Gamma = gamma h^2 I, h = z_bound: slotine_li's box-scaled coordinates; gamma in 1 / (N m rad
    s^-1 s)) or jacobian (Gamma = gamma M^-1, M = the period's mean of Y_z^T Y_z at z(0) on the run's reference; gamma
    in N m / (rad/s) / s: the rate at which the feedforward integrates e)"""
    leakage: float = 0.0
    """tracking laws: sigma-modification (Ioannou & Sun 1996): z_dot gets -sigma (z - z(0)), sigma in 1/s (0: off)"""
    dead_zone: float = 0.0
    """tracking laws: no adaptation on the part of |e| (rad/s, the filtered error's norm) below dead_zone: e scaled by
    max(0, 1 - dead_zone / |e|) (0: off)"""
    prediction_weight: float = 0.0005
    """tracking_composite: kappa, the weight of the realized residual's prediction error against the tracking error (as
    slotine_li_composite's; (rad/s) / (N m)); tuned on the seed-1 population: 0.01 oscillates (IAR 3-8x the oracle's),
    0.001 settles z on two scenarios at IAR 1.40x, 0.0005 keeps IAR <= 1.17x on six well-posed scenarios
    (docs/adaptation.md)"""
    generator: str = "cgan"
    """the generator: cgan (the CGAN's) or meta (the CGAN's fine-tuned through the tracking law's closed loop, trained
    and cached beside it: metarl.training.meta_generator; the manipulator only)"""
    meta: MetaGeneratorConfig = field(default_factory=MetaGeneratorConfig)
    """generator=meta: its training (the tracking law's gain, scaling, leakage, dead zone and start are this
    config's)"""
    dither: float = 0.2
    """advantage: std sigma of the block-held latent dither"""
    cost_q: float = 1.0
    """advantage: weight of |x-tilde|_1 (rad) in the block cost"""
    cost_r: float = 0.02
    """advantage: weight of |u_fb|_1 (N m) in the block cost"""
    horizon: int = 5
    """advantage: blocks in the discounted return credited to a block's dither"""
    gamma: float = 1.0
    """advantage: discount rate (1/s) of that return"""
    seed: int = 0
    """advantage: seed of the dither"""

    def __post_init__(self):
        if self.law not in LATENT_LAWS:
            raise ValueError(f"law must be one of {LATENT_LAWS}, got {self.law!r}")
        if not (self.reset_ratio > 1) or not (0 < self.reset_scale <= 1):
            raise ValueError(
                f"direct needs reset_ratio > 1 (inf: off) and 0 < reset_scale <= 1, got {self.reset_ratio}, "
                f"{self.reset_scale}"
            )
        if self.generator not in GENERATORS:
            raise ValueError(f"generator must be one of {GENERATORS}, got {self.generator!r}")
        if self.gain_scaling not in GAIN_SCALINGS:
            raise ValueError(f"gain_scaling must be one of {GAIN_SCALINGS}, got {self.gain_scaling!r}")
        for name in ("tracking_gain", "leakage", "dead_zone", "prediction_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.observation not in ("window", "block"):
            raise ValueError(f"observation must be window or block, got {self.observation!r}")
        if self.z_init not in LATENT_PRIORS:
            raise ValueError(f"z_init must be one of {LATENT_PRIORS}, got {self.z_init!r}")
        if self.blocks_per_period < 1 or self.horizon < 1:
            raise ValueError(
                f"blocks_per_period and horizon must be >= 1, got {self.blocks_per_period}, {self.horizon}"
            )
        if not (math.isfinite(self.window_periods) and self.window_periods > 0) or self.window < 1:
            raise ValueError(f"window_periods must be finite and hold at least one block, got {self.window_periods}")
        if not 0 <= self.min_blocks <= self.window or self.line_search < 0:
            raise ValueError(
                f"direct needs 0 <= min_blocks <= the window's {self.window} blocks and line_search >= 0, got "
                f"{self.min_blocks}, {self.line_search}"
            )
        if self.law != "realized" and self.line_search:
            raise ValueError(f"line_search needs law=realized (got law={self.law!r})")
        if self.law == "advantage" and self.horizon >= self.window:
            raise ValueError(
                f"horizon ({self.horizon}) must be below the window's {self.window} blocks (direct.window_periods)"
            )
        for name in ("rate", "damping", "z_bound", "dither", "cost_q", "cost_r", "gamma", "trust", "memory_periods"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.start is not None and not (math.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"start must be None or finite and >= 0, got {self.start}")

    @property
    def adapt_from(self) -> float:
        """The time (s) from which z is updated: ``start``, or the law's own (2 s windowed, 0 tracking)."""
        if self.start is not None:
            return float(self.start)
        return 0.0 if self.law in TRACKING_LAWS else 2.0

    @property
    def window(self) -> int:
        """Blocks the replay holds."""
        return round(self.window_periods * self.blocks_per_period)

    def block_steps(self, period: float, dt: float) -> int:
        """Control periods per block for a reference of period ``period`` (s) at control period ``dt``."""
        return max(1, round(period / (self.blocks_per_period * dt)))


Z_HAT = ("adapt", "z_hat")  # the adapted latent (without the dither)
DITHER = ("adapt", "dither")  # the advantage law's block-held dither eps
ACC = ("adapt", "acc")  # the block so far: int [x; u; u_ss-hat] Phi^T dt, (B, 3 n, K)
ACC_COST = ("adapt", "acc_cost")  # the advantage law's block cost so far


class LatentSourceOutput(NamedTuple):
    """What :class:`LatentSource` returns each step."""

    z: torch.Tensor
    """(B, l_z) the applied latent z-hat + eps"""
    z_hat: torch.Tensor
    """(B, l_z) z-hat (set to z(0) at a plant's first step)"""
    dither: torch.Tensor
    """(B, l_z) the dither eps (0 at a plant's first step)"""


class LatentUpdateOutput(NamedTuple):
    """What :class:`WindowedLatentUpdate` returns each step: the carried state (as its ``close_block``)."""

    next_z_hat: torch.Tensor
    """(B, l_z) z-hat, stepped at a block's end"""
    next_dither: torch.Tensor
    """(B, l_z) the advantage law's dither, drawn at a block's end"""
    next_acc: torch.Tensor
    """(B, 3 n, K) the block's projections so far, int [x; u; u_ss-hat] Phi^T dt"""
    next_acc_cost: torch.Tensor
    """(B, 1) the advantage law's block cost so far"""
    next_lam: torch.Tensor
    """(B, 1) lambda_min of the excitation per unit time, at the last update"""
    next_resid: torch.Tensor
    """(B, 1) the relative residual at the last update"""
    next_info: torch.Tensor
    """(B, l_z, l_z) the composite law's information matrix"""
    next_updates: torch.Tensor
    """(B, 1) the updates of z so far"""
    next_hits: torch.Tensor
    """(B, 1) the updates the trust region or the box cut"""


class LatentSource(nn.Module):
    """The latent the CGAN policy applies: z-hat (set to ``z_init`` at a plant's first step) plus the dither."""

    def __init__(self, z_init: torch.Tensor):
        super().__init__()
        self.z_init = z_init.to(torch.float64)

    def forward(self, is_init, z_hat, dither) -> LatentSourceOutput:
        z_hat = torch.where(is_init, self.z_init, z_hat)
        dither = torch.where(is_init, 0.0, dither)
        return LatentSourceOutput(z_hat + dither, z_hat, dither)


class WindowedLatentUpdate(nn.Module):
    """Accumulates the block's projections every step; at a block's end records it in the replay (with
    its Gram matrix int Phi Phi^T dt, a function of the block's times alone, formed there) and steps z
    (see the module docstring)."""

    def __init__(self, cfg: LatentAdaptationConfig, cgan, dt: float, omega: float):
        super().__init__()
        if not (math.isfinite(dt) and dt > 0 and math.isfinite(omega) and omega > 0):
            raise ValueError(f"dt and the reference's omega must be finite and > 0, got {dt}, {omega}")
        self.cfg, self.cgan, self.dt = cfg, cgan.eval(), dt
        self.block = cfg.block_steps(
            2 * math.pi / omega, dt
        )  # scaled with the reference's period, not the Table 2 arm's numbers
        self.n, self.n_u, self.n_x, self.lz = cgan.n_dof, cgan.n_u, cgan.n_x, cgan.cfg.latent_dim
        self.block_offsets = (
            torch.arange(1 - self.block, 1, dtype=torch.float64) * dt
        )  # the block's times before its last one
        self.replay = BlockReplay(cfg.window)
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.forget = math.exp(
            -1.0 / (cfg.memory_periods * cfg.blocks_per_period)
        )  # the composite law's forgetting factor per block

    def forward(
        self,
        t,
        x,
        x_d,
        u,
        u_ff,
        x_coeffs,
        omega,
        is_init,
        z_hat,
        dither,
        acc,
        acc_cost,
        lam,
        resid,
        info,
        updates,
        hits,
    ) -> LatentUpdateOutput:
        init = as_numpy(is_init)
        if init.any():
            if init.all():
                self.replay.empty()
            else:
                self.replay.invalidate(is_init.squeeze(-1))
            keep = (~is_init).to(torch.float64)
            acc, acc_cost = acc * keep.unsqueeze(-1), acc_cost * keep
            info, updates, hits = info * keep.unsqueeze(-1), updates * keep, hits * keep
        acc, acc_cost = self.accumulate(t, x, x_d, u, u_ff, omega, acc, acc_cost)
        ends = self.block_ends(t)
        if not ends.any():
            return LatentUpdateOutput(z_hat, dither, acc, acc_cost, lam, resid, info, updates, hits)
        carried = LatentUpdateOutput(z_hat, dither, acc, acc_cost, lam, resid, info, updates, hits)
        return self.close_block(torch.from_numpy(ends), t, x_coeffs, omega, carried)

    def accumulate(self, t, x, x_d, u, u_ff, omega, acc, acc_cost) -> tuple[torch.Tensor, torch.Tensor]:
        """The block's projections int [x; u; u_ss-hat] Phi^T dt and (advantage) its cost, advanced by the step at t
        (B, 1)."""
        cfg, dt = self.cfg, self.dt
        phi_dt = tfs_kernel(t.squeeze(-1), omega.squeeze(-1), self.n_u).unsqueeze(-2) * dt  # (B, 1, K)
        acc = acc + torch.cat([x, u, u_ff], -1).unsqueeze(-1) * phi_dt
        if cfg.law == "advantage":
            acc_cost = acc_cost + dt * (
                cfg.cost_q * (x - x_d).abs().sum(-1, keepdim=True) + cfg.cost_r * (u - u_ff).abs().sum(-1, keepdim=True)
            )
        return acc, acc_cost

    def block_ends(self, t) -> np.ndarray:
        """(B, 1) whether the step at t (B, 1) is the last of a block."""
        step = np.rint(as_numpy(t) / self.dt) + 1  # control periods done after this one
        return (step % self.block) == 0

    def record_block(self, end, t, omega, acc, acc_cost, dither) -> tuple[dict, torch.Tensor, torch.Tensor]:
        """The block ending at t (B, 1) for the plants ``end`` (B, 1), its projections ``acc`` and cost, recorded in the
        replay (with its Gram matrix int Phi Phi^T dt, a function of the block's times alone); returns (the block, acc
        and acc_cost emptied for the plants whose block ended)."""
        dt = self.dt
        phi = tfs_kernel(t + self.block_offsets, omega, self.n_u)  # (B, block, K): the kernel over the block's times
        P_x, P_u, P_ff = acc.split(self.n, dim=-2)
        block = {
            "P_x": P_x,
            "P_u": P_u,
            "P_ff": P_ff,
            "G": phi.mT @ phi * dt,
            "t": t + dt - self.block * dt,
            "valid": end,
        }
        if self.cfg.law == "advantage":
            block.update(eps=dither, cost=acc_cost)
        self.replay.record(block)
        fresh = ~end
        return block, torch.where(fresh.unsqueeze(-1), acc, 0.0), torch.where(fresh, acc_cost, 0.0)

    def close_block(self, end, t, x_coeffs, omega, carried: LatentUpdateOutput) -> LatentUpdateOutput:
        """At the last step t (B, 1) of a block (the plants ``end`` (B, 1) whose block ends): the block, its projections
        ``carried.next_acc`` and cost, recorded in the replay and the due plants' z stepped (see the module docstring);
        returns the ``carried`` state after it, as :meth:`forward` does. The fused loops (metarl.loop.fused.latent_loop,
        .spine) call it with the block's sums."""
        cfg, dt = self.cfg, self.dt
        z_hat, dither, acc, acc_cost = carried.next_z_hat, carried.next_dither, carried.next_acc, carried.next_acc_cost
        lam, resid, info, updates, hits = (
            carried.next_lam,
            carried.next_resid,
            carried.next_info,
            carried.next_updates,
            carried.next_hits,
        )
        block, acc, acc_cost = self.record_block(end, t, omega, acc, acc_cost, dither)
        win = self.replay.window()
        due = end & (win["count"] >= (cfg.min_blocks or cfg.window)) & (t + dt >= cfg.adapt_from - 1e-9)
        if due.any():
            if cfg.law == "composite":
                step, info_new, lam_new, resid_new = self._composite_step(
                    win, block, z_hat, info, resid, updates == 0, omega
                )
                info = torch.where(due.unsqueeze(-1), info_new, info)
            else:
                dz, lam_new, resid_new = self.step_of(win, z_hat, x_coeffs, omega)
                step = self._line_search(win, z_hat, dz, omega) - z_hat if cfg.line_search else cfg.rate * dz
            z_new, hit = self.bounded(z_hat, step)
            z_hat = torch.where(due, z_new, z_hat)
            lam, resid = torch.where(due, lam_new, lam), torch.where(due, resid_new, resid)
            updates, hits = updates + due.to(updates.dtype), hits + (due & hit).to(hits.dtype)
        if cfg.law == "advantage":
            eps = cfg.dither * torch.randn(dither.shape, generator=self.rng, dtype=torch.float64)
            dither = torch.where(end, eps, dither)
        return LatentUpdateOutput(z_hat, dither, acc, acc_cost, lam, resid, info, updates, hits)

    def bounded(self, z, step) -> tuple[torch.Tensor, torch.Tensor]:
        """z + step with the step cut to the trust region |step| <= trust and z projected onto the box |z_j| <= z_bound;
        and whether either bound acted (B, 1)."""
        cfg = self.cfg
        norm = step.norm(dim=-1, keepdim=True)
        cut = norm > cfg.trust
        step = torch.where(cut, step * (cfg.trust / norm.clamp(min=1e-300)), step)
        z_new = z + step
        boxed = (z_new.abs() > cfg.z_bound).any(-1, keepdim=True)
        return z_new.clamp(-cfg.z_bound, cfg.z_bound), cut | boxed

    def _composite_step(self, win, block, z, info, resid, first, omega):
        """One recursive least-squares step with exponential forgetting on the realized residual (an extended Kalman
        step in information form; Ljung & Soederstroem 1983; the covariance recursion of Slotine & Li's composite
        adaptation, Automatica 25(4) 1989, and of Neural-Fly's Kalman-Bucy law, O'Connell et al. 2022, here on the
        latent through the fixed generator):

            Lambda <- lambda Lambda + H_o,           H_o = sum_n J_n^T G_o J_n
            z      <- z + (Lambda + mu I)^-1 g_o,    g_o = sum_n J_n^T (P_u,o - Gen(z | C_x) G_o)

        with the label C_x of the realized trajectory over the window (as law=realized), J = dGen/dz there, the
        observed projections (P_u,o, G_o) those of the window over the blocks it holds (observation=window) or the
        block's own, lambda the forgetting per block and mu = damping x Lambda's mean diagonal (the covariance
        bounded relative to the information held). Covariance resetting (Goodwin & Sin 1984; Ioannou & Sun 1996,
        ch. 4.3.8): when the relative residual over the last reference period exceeds reset_ratio x its average over the
        memory (a change of the plant), Lambda is scaled by reset_scale first. Returns (step, Lambda, lambda_min(Lambda)
        per unit time of memory, the last period's relative residual averaged over the memory)."""
        cfg = self.cfg
        share = win["count"].clamp(min=1).unsqueeze(-1)
        G_o, P_o = (block["G"], block["P_u"]) if cfg.observation == "block" else (win["G"] / share, win["P_u"] / share)
        label = self._realized_label(win)
        with torch.no_grad():
            C, J = self.cgan.generate_with_jacobian(z, label, omega.squeeze(-1))
        r = P_o - C @ G_o
        H = torch.einsum("bnkz,bkl,bnly->bzy", J, G_o, J)
        g = torch.einsum("bnkz,bnk->bz", J, r)
        recent = (
            self._last_period()
        )  # the residual over the last reference period: invariant to the block's phase in it
        r_block = (recent["P_u"] - C @ recent["G"]).flatten(1).norm(dim=-1, keepdim=True) / recent["P_u"].flatten(
            1
        ).norm(dim=-1, keepdim=True).clamp(min=1e-12)
        average = torch.where(first, r_block, resid)
        reset = (r_block > cfg.reset_ratio * average) & ~first
        info = torch.where(reset.unsqueeze(-1), cfg.reset_scale * info, info)
        # the first update starts from the information's steady state under this excitation, H / (1 - lambda): a step of
        # (1 - lambda) x the Gauss-Newton step, not the flat prior's full step on the window of the initial transient
        info = torch.where(first.unsqueeze(-1), H / (1 - self.forget), self.forget * info + H)
        mean_diag = info.diagonal(dim1=-2, dim2=-1).mean(-1)
        eye = torch.eye(self.lz, dtype=info.dtype)
        step = torch.linalg.solve(info + cfg.damping * mean_diag[:, None, None] * eye, g.unsqueeze(-1)).squeeze(-1)
        lam = min_eigenvalue(info) * (1 - self.forget) / (self.block * self.dt)
        return step, info, lam, torch.where(reset, average, self.forget * average + (1 - self.forget) * r_block)

    def _last_period(self) -> dict:
        """The sums of P_u and G over the newest blocks_per_period valid blocks of the replay (one reference period),
        (B, ...)."""
        pts = self.replay.entries()
        order = torch.argsort(pts["t"][..., 0], 0, descending=True)[
            : self.cfg.blocks_per_period
        ]  # (m, B): the newest slots per plant
        out = {}
        for key in ("P_u", "G"):
            v = torch.take_along_dim(pts[key], order.view(*order.shape, 1, 1), 0)
            valid = torch.take_along_dim(pts["valid"], order.unsqueeze(-1), 0).to(v.dtype)
            out[key] = (v * valid.unsqueeze(-1)).sum(0)
        return out

    def realized_fit(self, win, z, omega) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The realized residual's fit over the window ``win`` at z (B, l_z): (g = sum_n J_n^T r_n (B, l_z), H = sum_n
        J_n^T G J_n (B, l_z, l_z), r = P_u - Gen(z | C_x) G (B, n, K)), with the label C_x of the realized trajectory
        and J = dGen/dz there: g is minus the gradient of E_W / 2 in z, H its Gauss-Newton Hessian."""
        G, P_u = win["G"], win["P_u"]
        with torch.no_grad():
            C, J = self.cgan.generate_with_jacobian(z, self._realized_label(win), omega.squeeze(-1))
        r = P_u - C @ G
        H = torch.einsum("bnkz,bnky->bzy", J, torch.einsum("bkl,bnlz->bnkz", G, J))
        return torch.einsum("bnkz,bnk->bz", J, r), H, r

    def _realized_label(self, win) -> torch.Tensor:
        """The generator's label of the realized trajectory over the window: the least-squares TFS coefficients C_x of
        x, to n_x harmonics."""
        C_x = torch.linalg.solve(win["G"], win["P_x"].mT).mT  # (B, n, K)
        return torch.cat([C_x[..., : self.n_x + 1], C_x[..., self.n_u + 1 : self.n_u + 1 + self.n_x]], -1)

    def _line_search(self, win, z, dz, omega) -> torch.Tensor:
        """The z among z + rate 2^-j dz (j < line_search, projected) and z itself with the smallest fit error
        E_W(C) = -2 <P_u, C> + <C G, C> (the window's int |u - C Phi|^2 dt up to a constant), C = Gen(z | C_x)."""
        cfg = self.cfg
        steps = cfg.rate * 0.5 ** torch.arange(cfg.line_search, dtype=torch.float64)
        cands = torch.cat(
            [
                z.unsqueeze(1),
                (z.unsqueeze(1) + steps[None, :, None] * dz.unsqueeze(1)).clamp(-cfg.z_bound, cfg.z_bound),
            ],
            1,
        )  # (B, m, l_z)
        m = cands.shape[1]
        label = self._realized_label(win)
        with torch.no_grad():
            C = self.cgan.generate(
                cands.flatten(0, 1), label.repeat_interleave(m, 0), omega.squeeze(-1).repeat_interleave(m, 0)
            ).unflatten(0, (-1, m))
        G, P_u = win["G"].unsqueeze(1), win["P_u"].unsqueeze(1)  # (B, 1, ...)
        err = -2 * (P_u * C).sum((-1, -2)) + ((C @ G) * C).sum((-1, -2))  # (B, m)
        best = err.argmin(1)
        return cands[torch.arange(cands.shape[0]), best]

    def step_of(self, win, z, x_coeffs, omega) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(the step direction (B, l_z), lambda_min of the excitation per unit time (B, 1), the relative residual (B,
        1))."""
        if self.cfg.law == "advantage":
            return self._advantage_step(z)
        G, P_u = win["G"], win["P_u"]  # (B, K, K), (B, n, K)
        length = G[:, 0, 0] * 4  # int_W (1/2)^2 dt = |W| / 4
        om = omega.squeeze(-1)
        if self.cfg.law == "fel":
            label = pad_harmonics(x_coeffs, self.n_x) if x_coeffs.shape[-1] != 2 * self.n_x + 1 else x_coeffs
            with torch.no_grad():
                _, J = self.cgan.generate_with_jacobian(z, label, om)  # J (B, n, K, l_z)
            r = win["P_u"] - win["P_ff"]  # P_fb
            H = torch.einsum(
                "bnkz,bnky->bzy", J, torch.einsum("bkl,bnlz->bnkz", G, J)
            )  # sum_n J_n^T G J_n = int_W Y^T Y dt
            g = torch.einsum("bnkz,bnk->bz", J, r)
        else:  # realized: the label of the realized trajectory over the window
            g, H, r = self.realized_fit(win, z, omega)
        H_mean = H.diagonal(dim1=-2, dim2=-1).mean(-1)
        eye = torch.eye(self.lz, dtype=H.dtype)
        dz = torch.linalg.solve(H + self.cfg.damping * H_mean[:, None, None] * eye, g.unsqueeze(-1)).squeeze(-1)
        lam = min_eigenvalue(H) / length.unsqueeze(-1)
        P_norm = P_u.flatten(1).norm(dim=-1, keepdim=True).clamp(min=1e-12)
        return dz, lam, r.flatten(1).norm(dim=-1, keepdim=True) / P_norm

    def _advantage_step(self, z) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        pts = self.replay.entries()  # (p, B, ...)
        order = torch.argsort(pts["t"][..., 0], 0)  # FIFO slots in time order per plant
        eps = torch.take_along_dim(pts["eps"], order.unsqueeze(-1), 0)  # (p, B, l_z)
        cost = torch.take_along_dim(pts["cost"], order.unsqueeze(-1), 0)[..., 0]  # (p, B)
        valid = torch.take_along_dim(pts["valid"], order.unsqueeze(-1), 0)[..., 0]
        p, h = eps.shape[0], cfg.horizon
        disc = torch.exp(-cfg.gamma * self.block * self.dt * torch.arange(h, dtype=torch.float64))
        ret = torch.stack([(cost[i : i + h] * disc[:, None]).sum(0) for i in range(p - h + 1)])  # (p - h + 1, B)
        ok = torch.stack([valid[i : i + h].all(0) for i in range(p - h + 1)]).to(torch.float64)
        psi = eps[: p - h + 1] / cfg.dither  # compatible features of the Gaussian dither
        n_ok = ok.sum(0).clamp(min=1)
        baseline = (ret * ok).sum(0) / n_ok  # the value baseline: the mean return over the replay
        adv = (ret - baseline) * ok
        A = torch.einsum("pbi,pbj->bij", psi * ok.unsqueeze(-1), psi)  # (B, l_z, l_z)
        b = torch.einsum("pbi,pb->bi", psi, adv)
        eye = torch.eye(self.lz, dtype=A.dtype)
        w = torch.linalg.solve(A + cfg.damping * n_ok[:, None, None] * eye, b.unsqueeze(-1)).squeeze(
            -1
        )  # d return / d(eps / sigma)
        lam = min_eigenvalue(A) / n_ok.unsqueeze(-1)
        return -w, lam, (adv.abs().sum(0) / n_ok / baseline.abs().clamp(min=1e-12)).unsqueeze(-1)


def make_latent_modules(
    cfg: LatentAdaptationConfig, cgan, z_init: torch.Tensor, dt: float, omega: float
) -> tuple[TensorModule, list[TensorModule]]:
    """(the module giving the applied z before the CGAN policy, the update module after RISE); ``omega`` the reference's
    frequency (its period sets the block and the window)."""
    source = TensorModule(
        LatentSource(z_init),
        in_keys={"is_init": keys.IS_INIT, "z_hat": Z_HAT, "dither": DITHER},
        out_keys={"z": keys.LATENT_Z, "z_hat": Z_HAT, "dither": DITHER},
    )
    carried = {
        "z_hat": Z_HAT,
        "dither": DITHER,
        "acc": ACC,
        "acc_cost": ACC_COST,
        "lam": keys.ADAPT_LAMBDA_MIN,
        "resid": keys.ADAPT_RESIDUAL,
        "info": keys.ADAPT_INFO,
        "updates": keys.ADAPT_UPDATES,
        "hits": keys.ADAPT_BOUND_HITS,
    }
    update = TensorModule(
        WindowedLatentUpdate(cfg, cgan, dt, omega),
        in_keys={
            "t": keys.TIME,
            "x": keys.POS,
            "x_d": keys.REF_POS,
            "u": keys.ACTION,
            "u_ff": keys.FF_U,
            "x_coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "is_init": keys.IS_INIT,
            **carried,
        },
        out_keys={f"next_{name}": ("next", *key) for name, key in carried.items()},
    )
    return source, [update]


def latent_state(cgan, batch: int) -> dict:
    """Carried state of the windowed latent adaptation, key -> (spec, initial value)."""
    n, K, lz, f64 = cgan.n_dof, 2 * cgan.n_u + 1, cgan.cfg.latent_dim, torch.float64
    shapes = {
        Z_HAT: (lz,),
        DITHER: (lz,),
        ACC: (3 * n, K),
        ACC_COST: (1,),
        keys.ADAPT_LAMBDA_MIN: (1,),
        keys.ADAPT_RESIDUAL: (1,),
        keys.ADAPT_INFO: (lz, lz),
        keys.ADAPT_UPDATES: (1,),
        keys.ADAPT_BOUND_HITS: (1,),
    }
    return {k: (Unbounded((batch, *s), dtype=f64), 0.0) for k, s in shapes.items()}
