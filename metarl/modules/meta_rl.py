"""The direct approach: the novel Meta-RL adaptation of the latent z (eq3.19-eq3.23, eq4.10-eq4.14).

Per step, for each plant of the batch (every quantity below is per-plant state or output):

1. ``LatentFromAdaptor`` (eq4.14): z_j(t) = z_j(0) + w_j^T(t) e(t) - w_j^T(0) e(0)
   - int_0^t v^T Lambda_j |e|^2 dtau, with w(0) = 0 (so the w(0) term vanishes). This is the
   integral of z_j-dot = w_j^T e-dot (eq4.82) by parts, without the unmeasured e-dot.
   ``z_law="gradient"`` instead uses z_j = z_j(0) + w_j^T (e(t) - e(0)), the chain rule of
   eq3.22-eq3.23 with dz/dw = int e-dot = e - e(0) taken at the current w (see the class).
2. the CGAN policy (eq16) gives u_ss-hat and du_ss-hat/dz = Phi^T dGen/dz.
3. RISE gives the applied u.
4. ``CriticUpdate``: r = exp(-J), J = Q|x-tilde|_1 + R|u|_1 (eq3.19, eq3.192); a = tanh(Gamma [X; u])
   (eq4.81); the continuous TD error delta = r + (a_dot - gamma a)^T v (eq3.20), a_dot by a
   backward difference over the control period; the concurrent-learning law (eq4.10)
   v-dot = eta_v [g delta + sum_i g_i (r_i + (a_dot_i - gamma a_i)^T v)] over the p recorded
   points of a FIFO replay (``ConcurrentLearningBuffer``), recorded every ``record_every``
   steps (lambda_min every ``monitor_every``-th point), with g = a(t - dt), the discrete-time form of dV-hat/dv = a (see
   :class:`metarl.losses.td.ContinuousTDLoss`); lambda_min(Pi) of eq4.11 is carried and logged.
   The recorded regressors enter with the current v (the stability analysis's
   Pi = sum a_i a_i^T needs that; eq4.10 writes v(t_i)).
5. ``AdaptorUpdate`` (eq4.12, eq4.13): v^T Lambda_j = eta_w (dV-hat/du)(du/dz_j) with
   dV-hat/du = (v * (1 - a^2))^T Gamma_u; w_j-dot = v^T Lambda_j e; and the integral of eq4.14
   grows by v^T Lambda_j |e|^2 dt.

The generator stays fixed. All integrals are forward Euler over the control period.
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
from metarl.data.replay import REPLAY_GRADIENTS, ConcurrentLearningBuffer
from metarl.losses.td import td_error
from metarl.modules.critic import Critic
from metarl.modules.tensor_module import TensorModule, as_numpy

Z_LAWS = ("eq4.14", "gradient")
E0 = ("adapt", "e0")  # e(0), carried for the gradient law


class LatentConstants(NamedTuple):
    """What a compiled step takes from :class:`LatentFromAdaptor`."""

    z_init: np.ndarray
    """(B, l_z) z(0), C-contiguous"""
    eq414: bool
    """the law is eq4.14 (else eq4.13)"""
    bound: float
    """the projection's box (inf: none)"""


class CriticConstants(NamedTuple):
    """What a compiled step takes from :class:`CriticUpdate`."""

    gamma_T: np.ndarray
    """(n_in, l_c) the critic's feature matrix, transposed and C-contiguous"""
    q: np.ndarray
    r: np.ndarray
    gamma: float
    eta_v: float
    replay_size: int
    record_every: int
    monitor_every: int
    residual: bool
    """the replay's gradient is the residual one (else the paper's)"""
    features: int
    """l_c"""


class AdaptorConstants(NamedTuple):
    """What a compiled step takes from :class:`AdaptorUpdate`."""

    columns: np.ndarray
    """the critic features' action columns"""
    eta_w: float


class LatentOutput(NamedTuple):
    """What :class:`LatentFromAdaptor` returns each step."""

    z: torch.Tensor
    """(B, l_z) z(t), the CGAN policy's latent"""
    integral: torch.Tensor
    """(B, l_z) eq4.14's integral, re-anchored where z was projected onto its box"""
    next_e0: torch.Tensor
    """(B, n) e(0) (set at a plant's first step), carried"""


class CriticOutput(NamedTuple):
    """What :class:`CriticUpdate` returns each step."""

    value: torch.Tensor
    """(B, 1) V-hat = v^T a"""
    reward: torch.Tensor
    """(B, 1) r = exp(-J) (eq3.19)"""
    delta: torch.Tensor
    """(B, 1) the continuous TD error (eq3.20)"""
    features: torch.Tensor
    """(B, l_c) a = tanh(Gamma [X; u]) (eq4.81)"""
    next_v: torch.Tensor
    """(B, l_c) v after the concurrent-learning step (eq4.10)"""
    next_features_prev: torch.Tensor
    """(B, l_c) a, the next step's a(t - dt)"""
    next_b: torch.Tensor
    """(B, l_c) the replay's sum b, carried"""
    next_M: torch.Tensor
    """(B, l_c, l_c) the replay's sum M, carried"""
    next_lam: torch.Tensor
    """(B, 1) lambda_min(Pi) (eq4.11), carried"""
    next_count: torch.Tensor
    """(B, 1) the replay's recorded points, carried"""


class AdaptorOutput(NamedTuple):
    """What :class:`AdaptorUpdate` returns each step."""

    v_lambda: torch.Tensor
    """(B, l_z) v^T Lambda_j (eq4.13)"""
    next_w: torch.Tensor
    """(B, l_z, n) the adaptor weights after their step (eq4.12)"""
    next_integral: torch.Tensor
    """(B, l_z) eq4.14's integral after its step"""


@dataclass
class DirectPaperConfig:
    """Critic, reward and adaptor of the direct (Meta-RL) approach."""

    critic_hidden: int = 32
    """l_c, hidden units of the critic (the paper does not give it)"""
    critic_seed: int = 0
    """seed of the fixed Glorot draw of Gamma"""
    input_scale: list[float] = field(default_factory=lambda: [0.1, 1.0, 1.0, 6.0, 50.0])
    """scales dividing x-tilde (rad), x-tilde_dot (rad/s), x_d (rad), x_d_dot (rad/s), u (N m) before Gamma"""
    q: list[float] = field(default_factory=lambda: [5.0])
    """Q of J = Q|x-tilde|_1 + R|u|_1 (eq3.192), one value per joint or one for all"""
    r: list[float] = field(default_factory=lambda: [0.01])
    """R of J, one value per joint or one for all"""
    gamma: float = 1.0
    """attenuation rate gamma of the value function (1/s, eq3.199)"""
    eta_v: float = 1.0
    """critic learning rate eta_v (eq4.10)"""
    eta_w: float = 1.0
    """adaptor learning rate eta_w (eq4.13)"""
    replay_size: int = 50
    """p, recorded points of the concurrent-learning replay (0 = online TD only)"""
    record_every: int = 20
    """control steps between recorded points"""
    monitor_every: int = 10
    """recorded points between evaluations of lambda_min(Pi) (the eq4.11 monitor, held in between)"""
    replay_gradient: str = "residual"
    """semi: the recorded points enter as in eq4.10; residual: as the normalised gradient of
    delta_i^2 (Kamalapurkar et al. 2016), stable for any feature rate (see data/replay.py)"""
    z_law: str = "eq4.14"
    """eq4.14 (the paper's implementable law) or gradient (z = z0 + w^T (e - e(0)))"""
    z_bound: float | None = None
    """project z onto |z_j| <= z_bound (with anti-windup of eq4.14's integral); None = unbounded (the paper)"""
    probe_std: float = 0.0
    """std (N m) of a Gaussian probing noise added to the applied u each control period (0 = none, the paper)"""
    probe_seed: int = 0
    """seed of the probing noise"""

    def __post_init__(self):
        if self.replay_gradient not in REPLAY_GRADIENTS:
            raise ValueError(f"replay_gradient must be one of {REPLAY_GRADIENTS}, got {self.replay_gradient!r}")
        if self.z_law not in Z_LAWS:
            raise ValueError(f"z_law must be one of {Z_LAWS}, got {self.z_law!r}")
        for name in ("gamma", "eta_v", "eta_w"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.critic_hidden < 1 or self.replay_size < 0 or self.record_every < 1 or self.monitor_every < 1:
            raise ValueError(
                f"critic_hidden >= 1, replay_size >= 0, record_every >= 1, monitor_every >= 1 needed, got {self}"
            )
        for name in ("q", "r", "input_scale"):
            vals = getattr(self, name)
            if not vals or not all(math.isfinite(x) and x > 0 for x in vals):
                raise ValueError(f"{name} must be finite positive values, got {vals}")
        if self.z_bound is not None and not (math.isfinite(self.z_bound) and self.z_bound > 0):
            raise ValueError(f"z_bound must be finite and > 0 (or None), got {self.z_bound}")
        if not (math.isfinite(self.probe_std) and self.probe_std >= 0):
            raise ValueError(f"probe_std must be finite and >= 0, got {self.probe_std}")
        if len(self.input_scale) != 5:
            raise ValueError(
                f"input_scale needs 5 scales (x-tilde, x-tilde_dot, x_d, x_d_dot, u), got {self.input_scale}"
            )

    def weights(self, name: str, n_dof: int) -> torch.Tensor:
        vals = getattr(self, name)
        if len(vals) not in (1, n_dof):
            raise ValueError(f"gains.direct_paper.{name} needs 1 or {n_dof} values, got {vals}")
        return torch.tensor(vals * (n_dof if len(vals) == 1 else 1), dtype=torch.float64)

    def check_joints(self, n_dof: int) -> None:
        """Raise ValueError unless q and r have 1 entry or one per joint of an ``n_dof``-joint plant."""
        for name in ("q", "r"):
            if len(getattr(self, name)) not in (1, n_dof):
                raise ValueError(
                    f"gains.direct_paper.{name} needs 1 or {n_dof} entries (one per joint), got {getattr(self, name)}"
                )


class LatentFromAdaptor(nn.Module):
    """z(t) from the adaptor state (eq4.14, or the gradient law), before the CGAN policy.

    With ``z_bound``, z is projected onto the box |z_j| <= z_bound (the generator is only
    meaningful near the latents it was trained on; parameter projection keeps the estimate
    bounded, Ioannou & Sun 1996, ch. 4.10). Under eq4.14 the integral is re-anchored when z is
    clipped (back-calculation: the excess goes into the integral, so the law continues from the
    bound instead of winding up beyond it); the gradient law is clipped only. Returns z, the
    (re-anchored) integral and e(0).
    """

    def __init__(self, z_init: torch.Tensor, law: str, z_bound: float | None = None):
        super().__init__()
        self.z_init, self.law, self.z_bound = z_init.to(torch.float64), law, z_bound

    def kernel_constants(self) -> LatentConstants:
        return LatentConstants(
            np.ascontiguousarray(as_numpy(self.z_init)),
            self.law == "eq4.14",
            math.inf if self.z_bound is None else float(self.z_bound),
        )

    def forward(self, e, is_init, w, integral, e0) -> LatentOutput:
        e0 = torch.where(is_init, e, e0)
        if self.law == "eq4.14":
            z = self.z_init + (w * e.unsqueeze(-2)).sum(-1) - integral  # w(0) = 0: no w(0)^T e(0) term
        else:
            z = self.z_init + (w * (e - e0).unsqueeze(-2)).sum(-1)
        if self.z_bound is not None:
            clipped = z.clamp(-self.z_bound, self.z_bound)
            if self.law == "eq4.14":
                integral = integral + (z - clipped)
            z = clipped
        return LatentOutput(z, integral, e0)


class CriticUpdate(nn.Module):
    """Reward, critic features, continuous TD error and the concurrent-learning step of v (eq4.10)."""

    def __init__(self, cfg: DirectPaperConfig, n_dof: int, dt: float):
        super().__init__()
        self.cfg, self.dt = cfg, dt
        scale = torch.tensor([cfg.input_scale[i] for i in range(5) for _ in range(n_dof)], dtype=torch.float64)
        self.critic = Critic(n_dof, cfg.critic_hidden, scale, cfg.critic_seed)
        self.register_buffer("q", cfg.weights("q", n_dof))
        self.register_buffer("r", cfg.weights("r", n_dof))
        self.replay = ConcurrentLearningBuffer(cfg.replay_size, cfg.gamma, cfg.replay_gradient)
        self.lc = cfg.critic_hidden

    def kernel_constants(self) -> CriticConstants:
        c = self.cfg
        return CriticConstants(
            np.ascontiguousarray(as_numpy(self.critic.gamma_matrix).T),
            as_numpy(self.q).copy(),
            as_numpy(self.r).copy(),
            float(c.gamma),
            float(c.eta_v),
            self.replay.size,
            c.record_every,
            c.monitor_every,
            c.replay_gradient == "residual",
            self.lc,
        )

    def forward(self, t, x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M, lam, count) -> CriticOutput:
        value, reward, delta, a, next_v = self._step(x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M)
        b, M, lam, count = self._record(t, a, reward, is_init, a_prev, b, M, lam, count)
        return CriticOutput(value, reward, delta, a, next_v, a, b, M, lam, count)

    def _step(self, x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M):
        """Features, reward, TD error, V-hat and the step of v: (value, reward, delta, a, next_v)."""
        cfg = self.cfg
        a = self.critic.features(x, x_dot, x_d, x_d_dot, u)  # eq4.81
        a_used = torch.where(is_init, a, a_prev)
        J = ((x - x_d).abs() * self.q).sum(-1, keepdim=True) + (u.abs() * self.r).sum(-1, keepdim=True)  # eq3.192
        reward = torch.exp(-J)  # eq3.19
        delta = td_error(reward, v, a, (a - a_used) / self.dt, cfg.gamma)  # eq3.20
        value = (v * a).sum(-1, keepdim=True)
        replay_term = b + (v.unsqueeze(-2) @ M.mT).squeeze(-2)  # M v (row form: faster than bmm at large B)
        next_v = v + self.dt * cfg.eta_v * (a_used * delta + replay_term)  # eq4.10, credited to a(t - dt)
        return value, reward, delta, a, next_v

    def _record(self, t, a, reward, is_init, a_prev, b, M, lam, count):
        """The concurrent-learning replay's bookkeeping: emptied or invalidated at a reset, a point
        recorded every ``record_every`` periods, and its sums (b, M, lambda_min, count) refreshed."""
        cfg, dt = self.cfg, self.dt
        if self.replay.buffer is None:
            return b, M, lam, count
        init = as_numpy(is_init)  # the bookkeeping's tests on (B, 1) masks in numpy: ~1 us each, not ~4
        if init.any():
            if init.all():
                self.replay.empty()
            else:
                self.replay.invalidate(is_init.squeeze(-1))
        step = np.rint(as_numpy(t) / dt)  # round half to even, as torch.round
        rec = (step % cfg.record_every) == 0
        if rec.any():
            a_prev = torch.where(is_init, a, a_prev)
            self.replay.record(a, (a - a_prev) / dt, reward, t, torch.from_numpy(rec), a_grad=a_prev)
            monitor = bool(((step % (cfg.record_every * cfg.monitor_every)) == 0).any())
            b, M, lam, count = self.replay.sums(a.shape[0], self.lc, lam=None if monitor else lam)
        return b, M, lam, count


class AdaptorUpdate(nn.Module):
    """v^T Lambda_j (eq4.13), the adaptor weights' law (eq4.12) and the integral of eq4.14."""

    def __init__(self, critic: Critic, cfg: DirectPaperConfig, dt: float):
        super().__init__()
        self.critic, self.eta_w, self.dt = critic, cfg.eta_w, dt

    def kernel_constants(self) -> AdaptorConstants:
        return AdaptorConstants(as_numpy(self.critic.action_columns).copy(), float(self.eta_w))

    def forward(self, a, v, du_dz, e, w, integral) -> AdaptorOutput:
        dV_du = (v * (1 - a * a)) @ self.critic.action_columns  # (B, n)
        v_lambda = self.eta_w * (dV_du.unsqueeze(-1) * du_dz).sum(-2)  # (B, l_z) = eta_w dV/du du/dz_j (eq4.13)
        next_w = w + self.dt * v_lambda.unsqueeze(-1) * e.unsqueeze(-2)  # w_j-dot = v^T Lambda_j e (eq4.12)
        next_integral = integral + self.dt * v_lambda * (e * e).sum(-1, keepdim=True)  # eq4.14's integrand
        return AdaptorOutput(v_lambda, next_w, next_integral)


class ProbingNoise(nn.Module):
    """u + xi, xi ~ N(0, std^2 I) drawn each control period from a seeded generator: the exploration that
    makes the critic's action dependence identifiable (Silver et al. 2014), for the analysis of the paper's law."""

    def __init__(self, std: float, seed: int):
        super().__init__()
        self.std, self.rng = std, torch.Generator().manual_seed(seed)

    def forward(self, u):
        return u + self.std * torch.randn(u.shape, generator=self.rng, dtype=u.dtype)


def make_direct_paper_modules(
    cfg: DirectPaperConfig, z_init: torch.Tensor, n_dof: int, dt: float
) -> tuple[TensorModule, list[TensorModule]]:
    """(the module computing z before the CGAN policy, the modules after RISE; with ``probe_std`` the
    probing noise comes first after RISE, so that the critic and the plant see the same u)."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    cfg.check_joints(n_dof)
    latent = TensorModule(
        LatentFromAdaptor(z_init, cfg.z_law, cfg.z_bound),
        in_keys={
            "e": keys.REG_E,
            "is_init": keys.IS_INIT,
            "w": keys.ADAPT_W,
            "integral": keys.ADAPT_INTEGRAL,
            "e0": E0,
        },
        out_keys={"z": keys.LATENT_Z, "integral": keys.ADAPT_INTEGRAL, "next_e0": ("next", *E0)},
    )
    critic = CriticUpdate(cfg, n_dof, dt)
    critic_module = TensorModule(
        critic,
        in_keys={
            "t": keys.TIME,
            "x": keys.POS,
            "x_dot": keys.VEL,
            "x_d": keys.REF_POS,
            "x_d_dot": keys.REF_VEL,
            "u": keys.ACTION,
            "is_init": keys.IS_INIT,
            "v": keys.CRITIC_V,
            "a_prev": keys.CRITIC_FEATURES_PREV,
            "b": keys.REPLAY_B,
            "M": keys.REPLAY_M,
            "lam": keys.REPLAY_LAMBDA_MIN,
            "count": keys.REPLAY_COUNT,
        },
        out_keys={
            "value": keys.CRITIC_VALUE,
            "reward": keys.CRITIC_REWARD,
            "delta": keys.CRITIC_TD,
            "features": keys.CRITIC_FEATURES,
            "next_v": ("next", *keys.CRITIC_V),
            "next_features_prev": ("next", *keys.CRITIC_FEATURES_PREV),
            "next_b": ("next", *keys.REPLAY_B),
            "next_M": ("next", *keys.REPLAY_M),
            "next_lam": ("next", *keys.REPLAY_LAMBDA_MIN),
            "next_count": ("next", *keys.REPLAY_COUNT),
        },
    )
    adaptor = TensorModule(
        AdaptorUpdate(critic.critic, cfg, dt),
        in_keys={
            "a": keys.CRITIC_FEATURES,
            "v": keys.CRITIC_V,
            "du_dz": keys.FF_DU_DZ,
            "e": keys.REG_E,
            "w": keys.ADAPT_W,
            "integral": keys.ADAPT_INTEGRAL,
        },
        out_keys={
            "v_lambda": keys.ADAPT_GRAD,
            "next_w": ("next", *keys.ADAPT_W),
            "next_integral": ("next", *keys.ADAPT_INTEGRAL),
        },
    )
    probe = []
    if cfg.probe_std > 0:
        probe = [
            TensorModule(
                ProbingNoise(cfg.probe_std, cfg.probe_seed), in_keys={"u": keys.ACTION}, out_keys={"u": keys.ACTION}
            )
        ]
    return latent, [*probe, critic_module, adaptor]


def direct_paper_state(cfg: DirectPaperConfig, n_dof: int, latent_dim: int, batch: int) -> dict:
    """Carried state of the direct approach, key -> (spec, initial value): everything starts at 0."""
    f64, lc = torch.float64, cfg.critic_hidden
    shapes = {
        keys.CRITIC_V: (lc,),
        keys.CRITIC_FEATURES_PREV: (lc,),
        keys.REPLAY_B: (lc,),
        keys.REPLAY_M: (lc, lc),
        keys.REPLAY_LAMBDA_MIN: (1,),
        keys.REPLAY_COUNT: (1,),
        keys.ADAPT_W: (latent_dim, n_dof),
        keys.ADAPT_INTEGRAL: (latent_dim,),
        E0: (n_dof,),
    }
    return {k: (Unbounded((batch, *s), dtype=f64), 0.0) for k, s in shapes.items()}
