"""Adaptive control on the arm's regressor (Slotine & Li 1987, IJRR; composite: Slotine & Li 1989, Automatica), beside
RISE.

The dynamics are linear in the base parameters pi (the plant's ``base_params``): M(q) a + C(q, q_dot) v + G(q) +
tau_f(v) = Y(q, q_dot, v, a) pi. With RISE's filtered error e = lambda1 (q_dot - x_d_dot) + lambda0 (q - x_d) (eq18),
the reference velocity and acceleration are
    v = x_d_dot - (lambda0 / lambda1) (q - x_d),   a = x_d_ddot - (lambda0 / lambda1) (q_dot - x_d_dot),
so that q_dot - v = e / lambda1, and the feedforward is Y(q, q_dot, v, a) pi-hat, added to RISE's control. The estimate
lives in coordinates scaled to the family's box [pi_lo, pi_hi] (the image of the uncertain parameters' box, taken at its
corners: each base parameter is monotone in each physical one for the arms here):
    pi-hat = pi_nominal + h * delta,  h = (pi_hi - pi_lo) / 2 (1 where the box is flat),  delta(0) = 0 (the nominal),
so that one gain gamma serves every parameter. The gradient law (Slotine & Li 1987), explicit Euler over the period,
projected onto the box:
    delta_dot = -gamma H^T Y^T e,  H = diag(h).
The composite law adds the prediction error of the low-passed torque (Slotine & Li 1989) with the filter f = lambda_f /
(s + lambda_f): u = d/dt (Y_p pi) + Y_r pi (the plant's momentum and remainder regressors, M_dot = C + C^T), so f[u] = W
pi with W = lambda_f (Y_p - f[Y_p]) + f[Y_r], and no joint acceleration is measured:
    delta_dot = -gamma H^T (Y^T e + kappa W^T (W pi-hat - f[u])).
The filters take the control applied over the last period; they start at f[Y_p] = Y_p(q(0), q_dot(0)), f[Y_r] = 0, f[u]
= 0.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.envs.plant import EulerLagrangePlant
from metarl.modules.rise import make_control_memory
from metarl.modules.tensor_module import TensorModule

REGRESSOR_AT = ("state", "desired")
MAX_CORNERS = 1 << 16  # the box's corners taken (2 ** uncertain parameters)


@dataclass
class SlotineLiConfig:
    """The Slotine-Li adaptive feedforward (slotine_li, slotine_li_composite) beside RISE (Table 3's gains)."""

    gamma: float = 3.0
    """adaptation gain on the box-scaled base parameters delta (1 / (N m rad s^-1 s)); tuned once on the seed-1
    population (payload_link1 and held_out_references, 50 plants each: median eta 0.92 / 0.98 / 1.00 / 1.00 / 1.00 at
    gamma 0.1 / 0.3 / 1 / 3 / 10; 3, the smallest within 0.005 of the best; docs/classical.md)"""
    prediction_weight: float = 0.001
    """kappa: weight of the composite law's torque prediction error against the tracking error (1 / (N m) per rad/s);
    tuned at gamma = 3 on the same plants (median eta 0.98-1.00 / 0.98-0.99 / 0.87-0.88 at kappa 0.001 / 0.01 / 0.1)"""
    filter_bandwidth: float = 10.0
    """lambda_f (rad/s) of the composite law's low-pass on the torque and the regressors"""
    box_pct: float = 50.0
    """the estimate's box: every uncertain parameter of the env within +-box_pct % of its nominal (the family's +-50
    %)"""
    regressor_at: str = "state"
    """Y at the measured state Y(x, x_dot, x_r_dot, x_r_ddot) (Slotine & Li), or "desired": Y(x_d, x_d_dot, x_d_dot,
    x_d_ddot) along the reference (the desired-compensation law, Sadegh & Horowitz 1990; with gamma = 0 it is
    nominal_id)"""

    def __post_init__(self):
        for name in ("gamma", "prediction_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(self.filter_bandwidth) and self.filter_bandwidth > 0):
            raise ValueError(f"filter_bandwidth must be finite and > 0, got {self.filter_bandwidth}")
        if self.regressor_at not in REGRESSOR_AT:
            raise ValueError(f"regressor_at must be one of {REGRESSOR_AT}, got {self.regressor_at!r}")
        if not (math.isfinite(self.box_pct) and 0 <= self.box_pct < 100):
            raise ValueError(f"box_pct must be in [0, 100), got {self.box_pct}")


def base_parameter_box(
    plant: EulerLagrangePlant, nominal: torch.Tensor, uncertain, pct: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(pi_lo, pi_hi), (K,) each: the componentwise bounds of the base parameters over the corners of the box of the
    ``uncertain`` parameters within +-pct % of ``nominal`` (P,)."""
    cols = [plant.param_names.index(name) for name in uncertain]
    if 2 ** len(cols) > MAX_CORNERS:
        raise ValueError(
            f"the Slotine-Li box takes the corners of {len(cols)} uncertain parameters: at most "
            f"{MAX_CORNERS.bit_length() - 1}"
        )
    corners = nominal.to(torch.float64).expand(2 ** len(cols), -1).clone()
    for row, signs in enumerate(itertools.product((-1.0, 1.0), repeat=len(cols))):
        for c, sign in zip(cols, signs):
            corners[row, c] = nominal[c] * (1 + sign * pct / 100.0)
    pi = plant.base_params(corners)
    return pi.min(0).values, pi.max(0).values


class SlotineLiOutput(NamedTuple):
    """What :class:`SlotineLiFeedforward` returns each step (the gradient law)."""

    u_ff: torch.Tensor
    """(B, n) the feedforward Y pi-hat"""
    theta: torch.Tensor
    """(B, K) pi-hat, the estimated base parameters"""
    next_delta: torch.Tensor
    """(B, K) the scaled estimate delta after its projected step"""


class CompositeSlotineLiOutput(NamedTuple):
    """What :class:`SlotineLiFeedforward` returns each step with ``composite`` (the prediction error's filters too)."""

    u_ff: torch.Tensor
    """(B, n) the feedforward Y pi-hat"""
    theta: torch.Tensor
    """(B, K) pi-hat, the estimated base parameters"""
    next_delta: torch.Tensor
    """(B, K) the scaled estimate delta after its projected step"""
    next_yp_f: torch.Tensor
    """(B, n, K) f[Y_p], the low-passed momentum regressor"""
    next_yr_f: torch.Tensor
    """(B, n, K) f[Y_r], the low-passed remainder regressor"""
    next_u_f: torch.Tensor
    """(B, n) f[u], the low-passed applied torque"""


class SlotineLiFeedforward(nn.Module):
    """Y(q, q_dot, v, a) pi-hat and the estimate's step (the module docstring); ``composite``: with the prediction
    error."""

    def __init__(
        self,
        plant: EulerLagrangePlant,
        nominal: torch.Tensor,
        lo: torch.Tensor,
        hi: torch.Tensor,
        lambda0,
        lambda1,
        cfg: SlotineLiConfig,
        dt: float,
        composite: bool = False,
    ):
        super().__init__()
        self.plant, self.cfg, self.dt, self.composite = plant, cfg, float(dt), composite
        self.pi_nominal = plant.base_params(nominal.reshape(1, -1).to(torch.float64))[0]
        width = (hi - lo) / 2
        self.scale = torch.where(width > 0, width, torch.ones_like(width))
        self.delta_lo, self.delta_hi = (lo - self.pi_nominal) / self.scale, (hi - self.pi_nominal) / self.scale
        self.ratio = torch.tensor(lambda0, dtype=torch.float64) / torch.tensor(lambda1, dtype=torch.float64)

    def theta(self, delta: torch.Tensor) -> torch.Tensor:
        """pi-hat (B, K) of the scaled estimate ``delta``."""
        return self.pi_nominal + self.scale * delta

    def forward(
        self, x, x_dot, x_d, x_d_dot, x_d_ddot, e, delta, is_init=None, yp_f=None, yr_f=None, u_f=None, u_prev=None
    ) -> SlotineLiOutput | CompositeSlotineLiOutput:
        """One step; the composite law also reads is_init, its filters f[Y_p], f[Y_r], f[u] and the last period's u."""
        v = x_d_dot - self.ratio * (x - x_d)
        a = x_d_ddot - self.ratio * (x_dot - x_d_dot)
        Y = (
            self.plant.regressor(x, x_dot, v, a)
            if self.cfg.regressor_at == "state"
            else self.plant.regressor(x_d, x_d_dot, x_d_dot, x_d_ddot)
        )
        theta = self.theta(delta)
        u_ff = (Y @ theta.unsqueeze(-1)).squeeze(-1)
        grad = (Y.transpose(-1, -2) @ e.unsqueeze(-1)).squeeze(-1)
        if self.composite:
            Yp, Yr = self.plant.momentum_regressor(x, x_dot), self.plant.remainder_regressor(x, x_dot)
            init = is_init.reshape(-1, 1, 1)
            yp_f = torch.where(init, Yp, yp_f)
            yr_f, u_f = torch.where(init, 0.0, yr_f), torch.where(init.reshape(-1, 1), 0.0, u_f)
            k = self.cfg.filter_bandwidth * self.dt  # f <- f + lambda_f dt (input - f), explicit Euler
            yp_f, yr_f, u_f = yp_f + k * (Yp - yp_f), yr_f + k * (Yr - yr_f), u_f + k * (u_prev - u_f)
            W = self.cfg.filter_bandwidth * (Yp - yp_f) + yr_f
            eps = (W @ theta.unsqueeze(-1)).squeeze(-1) - u_f
            grad = grad + self.cfg.prediction_weight * (W.transpose(-1, -2) @ eps.unsqueeze(-1)).squeeze(-1)
        step = delta - self.dt * self.cfg.gamma * self.scale * grad
        next_delta = torch.minimum(torch.maximum(step, self.delta_lo), self.delta_hi)
        if self.composite:
            return CompositeSlotineLiOutput(u_ff, theta, next_delta, yp_f, yr_f, u_f)
        return SlotineLiOutput(u_ff, theta, next_delta)


def make_slotine_li_modules(
    plant: EulerLagrangePlant,
    nominal: torch.Tensor,
    uncertain,
    lambda0,
    lambda1,
    cfg: SlotineLiConfig,
    dt: float,
    composite: bool,
) -> tuple[list, list]:
    """(the modules before RISE, the modules after it) of slotine_li (``composite``: slotine_li_composite)."""
    if not plant.has_regressor:
        raise ValueError(
            f"slotine_li needs the plant's regressor; plant {plant.name!r} provides none (docs/adding_a_plant.md)"
        )
    lo, hi = base_parameter_box(plant, nominal, uncertain, cfg.box_pct)
    module = SlotineLiFeedforward(plant, nominal, lo, hi, lambda0, lambda1, cfg, dt, composite)
    ins = {
        "x": keys.POS,
        "x_dot": keys.VEL,
        "x_d": keys.REF_POS,
        "x_d_dot": keys.REF_VEL,
        "x_d_ddot": keys.REF_ACC,
        "e": keys.REG_E,
        "delta": keys.SLI_DELTA,
    }
    outs = {"u_ff": keys.FF_U, "theta": keys.SLI_THETA, "next_delta": ("next", *keys.SLI_DELTA)}
    if not composite:
        return [TensorModule(module, in_keys=ins, out_keys=outs)], []
    ins.update(is_init=keys.IS_INIT, yp_f=keys.SLI_YP_F, yr_f=keys.SLI_YR_F, u_f=keys.SLI_U_F, u_prev=keys.SLI_U_PREV)
    outs.update(
        next_yp_f=("next", *keys.SLI_YP_F), next_yr_f=("next", *keys.SLI_YR_F), next_u_f=("next", *keys.SLI_U_F)
    )
    memory = make_control_memory(keys.SLI_U_PREV)
    return [TensorModule(module, in_keys=ins, out_keys=outs)], [memory]


def slotine_li_state(plant: EulerLagrangePlant, batch: int, composite: bool) -> dict:
    """Carried state, key -> (spec, initial value): delta = 0 (the nominal), the composite law's filters."""
    n, K = plant.n_dof, plant.base_params(plant.nominal_params(1)).shape[-1]
    f64 = torch.float64
    state = {keys.SLI_DELTA: (Unbounded((batch, K), dtype=f64), 0.0)}
    if composite:
        state.update(
            {
                keys.SLI_YP_F: (Unbounded((batch, n, K), dtype=f64), 0.0),
                keys.SLI_YR_F: (Unbounded((batch, n, K), dtype=f64), 0.0),
                keys.SLI_U_F: (Unbounded((batch, n), dtype=f64), 0.0),
                keys.SLI_U_PREV: (Unbounded((batch, n), dtype=f64), 0.0),
            }
        )
    return state
