"""RISE: robust integral of the sign of the error (eq17, Xian et al. 2004), the regulator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.modules.tensor_module import TensorModule


class RISEConstants(NamedTuple):
    """What a compiled step takes from :class:`RISE` (the forward-Euler gains of eq17, folded)."""

    kp: float
    """k + 1"""
    ki: float
    """dt alpha (k + 1)"""
    kb: float
    """dt beta"""
    zero_initial_control: bool


class RISEOutput(NamedTuple):
    """What :class:`RISE` returns each step (a fixed beta)."""

    u_reg: torch.Tensor
    """(B, n) the regulator's control of eq17, -(k+1) e - nu"""
    action: torch.Tensor
    """(B, n) the applied u = u_ss-hat + u_reg - u(0)"""
    next_integral: torch.Tensor
    """(B, n) nu at the next step"""
    next_u0: torch.Tensor
    """(B, n) u(0) (set at a plant's first step), carried"""


class AdaptiveRISEOutput(NamedTuple):
    """What :class:`RISE` returns each step with the adaptive beta-hat (``beta_rate`` > 0)."""

    u_reg: torch.Tensor
    """(B, n) the regulator's control of eq17, -(k+1) e - nu"""
    action: torch.Tensor
    """(B, n) the applied u = u_ss-hat + u_reg - u(0)"""
    next_integral: torch.Tensor
    """(B, n) nu at the next step"""
    next_u0: torch.Tensor
    """(B, n) u(0) (set at a plant's first step), carried"""
    next_beta: torch.Tensor
    """(B, 1) beta-hat at the next step"""


@dataclass
class RISEConfig:
    """Gains of the RISE regulator (Table 3) and how its output is applied."""

    alpha: float = 5.0
    """alpha of eq17 (> 0)"""
    k: float = 20.0
    """k of eq17 (> 0); the proportional gain is k + 1"""
    beta: float = 0.0
    """beta of eq17 (>= 0): gain of the integral of sgn(e); the proposed controllers use 0; the
    initial beta-hat when beta_rate > 0"""
    beta_rate: float = 0.0
    """gamma_beta of the adaptive law beta_hat_dot = gamma_beta |e|_1 (the baseline); 0 = fixed beta"""
    lambda0: list[float] = field(default_factory=lambda: [4.0, 2.0])
    """diagonal of lambda_0 in eq18 (Table 3: diag(4, 2))"""
    lambda1: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """diagonal of lambda_1 in eq18 (the velocity weight; identity)"""
    zero_initial_control: bool = True
    """apply u_new = u - u(0) so that the control starts at zero (the paper, Manipulator Robot)"""

    def __post_init__(self):
        for name in ("alpha", "k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0 (a RISE gain), got {v}")
        for name in ("beta", "beta_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0 (a RISE gain), got {v}")
        if len(self.lambda0) != len(self.lambda1) or not self.lambda0:
            raise ValueError(
                f"rise.lambda0 and rise.lambda1 need one entry per joint each, got {list(self.lambda0)}, "
                f"{list(self.lambda1)}"
            )
        if not all(math.isfinite(v) and v > 0 for v in (*self.lambda0, *self.lambda1)):
            raise ValueError(
                f"lambda0 and lambda1 must be finite and > 0 (Hurwitz), got {list(self.lambda0)}, {list(self.lambda1)}"
            )

    def check_joints(self, n_dof: int, where: str = "rise") -> None:
        """Raise ValueError unless lambda0 and lambda1 have one entry per joint of an ``n_dof``-joint plant."""
        if len(self.lambda0) != n_dof:
            raise ValueError(
                f"{where}.lambda0 and {where}.lambda1 need {n_dof} entries (the plant's joints), got "
                f"{list(self.lambda0)}, {list(self.lambda1)}"
            )


class RISE(nn.Module):
    """The RISE law of eq17 in discrete time, with the feedforward added and the u(0) bias removed.

    .. math::
        u_reg(t) = -(k+1) e(t) - \\nu(t),\\qquad \\nu(t) = \\int_0^t [\\alpha (k+1) e + \\beta\\, sgn(e)] d\\tau
        (eq17)

        u = \\hat u_{ss} + u_{reg} - u(0)                                   (u_new of the paper)

    ``nu`` is integrated by forward Euler over the control period ``dt``. With ``beta_rate``
    > 0 beta is the adaptive beta-hat of the baseline, beta_hat_dot = beta_rate |e|_1 (it grows
    with the tracking error; after Yang et al. 2015, see :mod:`metarl.modules.rise_nn`).
    The seed writes u(0) = k e(0) - C_uss(0) Phi(0); we subtract the actual first control
    u(0) = u_ss-hat(0) - (k+1) e(0), which is what "bring the initial control input to zero" needs.
    With ``beta_rate`` > 0 the module's forward is :meth:`forward_adaptive` (it reads and returns beta-hat).
    """

    def __init__(self, cfg: RISEConfig, dt: float):
        super().__init__()
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        self.cfg = cfg
        self.dt = dt
        self.kp = cfg.k + 1.0
        self.adaptive = cfg.beta_rate > 0
        # forward-Euler gains of the integrand of eq17, folded once
        self.ki = dt * cfg.alpha * self.kp
        self.kb = dt * cfg.beta
        if self.adaptive:  # beta-hat is read and stepped: this RISE's arguments and outputs are forward_adaptive's
            self.forward = self.forward_adaptive

    def kernel_constants(self) -> RISEConstants:
        return RISEConstants(self.kp, self.ki, float(self.kb), self.cfg.zero_initial_control)

    def forward(self, e, is_init, integral, u0, u_ff=None) -> RISEOutput:
        """One step with a fixed beta (``u_ff``: the feedforward, None: RISE alone)."""
        u_reg, action, next_integral, u0 = self._law(e, is_init, integral, u0, u_ff)
        if self.kb:
            next_integral = next_integral + self.kb * torch.sign(e)
        return RISEOutput(u_reg, action, next_integral, u0)

    def forward_adaptive(self, e, is_init, integral, u0, beta, u_ff=None) -> AdaptiveRISEOutput:
        """One step with the adaptive beta-hat ``beta`` (B, 1): the forward of a RISE with ``beta_rate`` > 0."""
        u_reg, action, next_integral, u0 = self._law(e, is_init, integral, u0, u_ff)
        next_integral = next_integral + self.dt * beta * torch.sign(e)
        next_beta = beta + self.dt * self.cfg.beta_rate * e.abs().sum(-1, keepdim=True)
        return AdaptiveRISEOutput(u_reg, action, next_integral, u0, next_beta)

    def _law(self, e, is_init, integral, u0, u_ff):
        """u_reg, the applied u, nu's proportional step and u(0): what both forwards share."""
        u_reg = -self.kp * e - integral  # eq17
        u = u_reg if u_ff is None else u_ff + u_reg
        if self.cfg.zero_initial_control:
            u0 = torch.where(is_init, u, u0)
            action = u - u0
        else:
            action = u
        return u_reg, action, integral + self.ki * e, u0  # nu += dt [alpha (k+1) e + beta sgn(e)]


def make_rise_module(cfg: RISEConfig, dt: float, feedforward: bool) -> TensorModule:
    """RISE as a TensorDictModule; reads ("reg", "e") and, if ``feedforward``, ("ff", "u")."""
    in_keys = {"e": keys.REG_E, "is_init": keys.IS_INIT, "integral": keys.REG_INTEGRAL, "u0": keys.REG_U0}
    out_keys = {
        "u_reg": keys.REG_U,
        "action": keys.ACTION,
        "next_integral": ("next", *keys.REG_INTEGRAL),
        "next_u0": ("next", *keys.REG_U0),
    }
    if cfg.beta_rate > 0:
        in_keys["beta"] = keys.REG_BETA
        out_keys["next_beta"] = ("next", *keys.REG_BETA)
    if feedforward:
        in_keys["u_ff"] = keys.FF_U
    return TensorModule(RISE(cfg, dt), in_keys=in_keys, out_keys=out_keys)


def rise_state(cfg: RISEConfig, n_dof: int, batch: int) -> dict:
    """Carried state of RISE, key -> (spec, initial value): nu and u(0) start at 0, beta-hat at beta."""
    state = {
        keys.REG_INTEGRAL: (Unbounded((batch, n_dof), dtype=torch.float64), 0.0),
        keys.REG_U0: (Unbounded((batch, n_dof), dtype=torch.float64), 0.0),
    }
    if cfg.beta_rate > 0:
        state[keys.REG_BETA] = (Unbounded((batch, 1), dtype=torch.float64), float(cfg.beta))
    return state


class ControlMemory(nn.Module):
    """Keeps the applied control u (RISE's output) for the next step: the EKF's prediction, Slotine-Li's torque
    filter."""

    def forward(self, u):
        return u.clone()


def make_control_memory(key) -> TensorModule:
    """The module after RISE writing this step's u under ("next", *key)."""
    return TensorModule(ControlMemory(), in_keys={"u": keys.ACTION}, out_keys={"u": ("next", *key)})
