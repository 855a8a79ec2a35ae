"""The indirect approach's identifier: an extended Kalman filter on the analytic plant model.

The EKF (after Boutayeb, Rafaralahy & Darouach 1997, the EKF used as an observer and parameter
estimator of a deterministic nonlinear discrete-time system) estimates the joint state and the
uncertain parameters together from the measured joint positions. Its state is

    s = [q, q_dot, theta / theta_nominal]            (2n + P, P = the plant's uncertain parameters)

(with ``disturbance="random_walk"`` augmented by a per-joint input disturbance d-hat,
s = [q, q_dot, theta / theta_nominal, d-hat], a random walk: the standard disturbance-observer
augmentation of a Kalman filter, so that a disturbance such as eq5.2 is not mistaken for a
parameter error) and its model the plant's own discretisation (semi-implicit Euler, the env's integrator):
q_dot' = q_dot + dt f(q, q_dot, u, theta), q' = q + dt q_dot', theta' = theta (a random walk
with small process noise, so a payload step can be followed). The Jacobian F = ds'/ds is
taken by forward differences in one batched model evaluation (torch.func.jacfwd was ~100x
slower per step here); the Coulomb term's sgn is held at the current estimate (zero derivative). The measurement is y =
q with noise std ``meas_std``.

What we take from Boutayeb et al. 1997: their convergence analysis of the EKF as an observer of a
deterministic system asks for a covariance that does not collapse; we keep P from collapsing
by process noise on every state and a fading-memory factor (P- = F P F^T / lambda + Q). The
seed gives no matrices; ours are the dataclass defaults below. Parameter estimates are clamped
to [theta_min, theta_max] x nominal (masses and lengths stay positive).
"""

from __future__ import annotations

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

EKF_DISTURBANCES = ("none", "random_walk", "oscillator")


@dataclass
class EKFConfig:
    """Noise models and limits of the EKF identifier."""

    meas_std: float = 1e-3
    """std of the position measurement noise assumed (rad)"""
    pos_std: float = 1e-5
    """process noise std of q per step (rad)"""
    vel_std: float = 1e-2
    """process noise std of q_dot per step (rad/s)"""
    param_std: float = 3e-3
    """process noise std of theta / theta_nominal per step (random walk: follows parameter changes)"""
    param_init_std: float = 0.3
    """initial std of theta / theta_nominal (the prior: +-50 % uniform has std 0.29)"""
    fading: float = 1.0
    """fading-memory factor lambda in (0, 1]: P- = F P F^T / lambda + Q (1 = the plain EKF)"""
    theta_min: float = 0.2
    """lower clamp of theta / theta_nominal"""
    theta_max: float = 3.0
    """upper clamp of theta / theta_nominal"""
    disturbance: str = "oscillator"
    """none (the model has no disturbance: eq5.2 biases theta-hat), random_walk (a per-joint input disturbance state) or
    oscillator (per joint d, d_dot with d_ddot = -w^2 d, the frequency w^2 one shared state of unknown value)"""
    disturbance_std: float = 0.05
    """process noise std of the disturbance state per step (N m; random_walk needs ~5: d of eq5.2 moves by up to 0.8 N
    m per 1 ms)"""
    disturbance_init_std: float = 10.0
    """initial std of the disturbance state (N m)"""
    oscillator_omega: float = 8.0
    """oscillator: initial guess of the disturbance frequency (rad/s)"""
    oscillator_omega_std: float = 50.0
    """oscillator: initial std of the squared frequency w^2 (rad^2/s^2)"""

    def __post_init__(self):
        for name in ("meas_std", "pos_std", "vel_std", "param_std", "param_init_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if not 0 < self.fading <= 1:
            raise ValueError(f"fading must be in (0, 1], got {self.fading}")
        if not 0 < self.theta_min < 1 < self.theta_max:
            raise ValueError(f"ekf needs 0 < theta_min < 1 < theta_max, got {self.theta_min}, {self.theta_max}")
        if self.disturbance not in EKF_DISTURBANCES:
            raise ValueError(f"disturbance must be one of {EKF_DISTURBANCES}, got {self.disturbance!r}")
        for name in ("disturbance_std", "disturbance_init_std", "oscillator_omega", "oscillator_omega_std"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")

    def state_size(self, n_dof: int, n_params: int) -> int:
        """2 n + P, plus n with the disturbance state."""
        return 2 * n_dof + n_params + {"none": 0, "random_walk": n_dof, "oscillator": 2 * n_dof + 1}[self.disturbance]


class EKFOutput(NamedTuple):
    """What :class:`EKFIdentifier` returns each step."""

    theta: torch.Tensor
    """(B, P) theta-hat: the plant's parameters with the uncertain ones estimated"""
    next_mean: torch.Tensor
    """(B, S) the corrected estimate of the EKF's state, carried"""
    next_cov: torch.Tensor
    """(B, S, S) its covariance, carried"""


class EKFIdentifier(nn.Module):
    """One EKF step per control period for each plant: predict with the last control, correct with q."""

    def __init__(self, plant: EulerLagrangePlant, nominal: torch.Tensor, cfg: EKFConfig, dt: float):
        super().__init__()
        if nominal.ndim != 2 or nominal.shape[-1] != len(plant.param_names):
            raise ValueError(f"nominal must be (B, {len(plant.param_names)}), got {tuple(nominal.shape)}")
        self.plant, self.cfg, self.dt = plant, cfg, dt
        self.n = plant.n_dof
        self.idx = torch.tensor([plant.param_names.index(name) for name in plant.uncertain])
        self.P = len(plant.uncertain)
        self.nominal = nominal.to(torch.float64)
        n = self.n
        self.n_d = cfg.state_size(n, self.P) - 2 * n - self.P
        d_q, d_p0 = (
            [torch.full((self.n_d,), cfg.disturbance_std**2)],
            [torch.full((self.n_d,), cfg.disturbance_init_std**2)],
        )
        if cfg.disturbance == "oscillator":  # [d, d_dot, w^2]: d_dot scaled by the frequency guess, w^2 nearly constant
            w0 = cfg.oscillator_omega
            d_q = [
                torch.full((n,), cfg.disturbance_std**2),
                torch.full((n,), (w0 * cfg.disturbance_std) ** 2),
                torch.tensor([1e-6]),
            ]
            d_p0 = [
                torch.full((n,), cfg.disturbance_init_std**2),
                torch.full((n,), (w0 * cfg.disturbance_init_std) ** 2),
                torch.tensor([cfg.oscillator_omega_std**2]),
            ]
        q = torch.cat(
            [
                torch.full((n,), cfg.pos_std**2),
                torch.full((n,), cfg.vel_std**2),
                torch.full((self.P,), cfg.param_std**2),
                *d_q,
            ]
        )
        self.Q = torch.diag(q).to(torch.float64)
        self.P0 = torch.diag(
            torch.cat(
                [
                    torch.full((n,), cfg.meas_std**2),
                    torch.full((n,), 1e-2),
                    torch.full((self.P,), cfg.param_init_std**2),
                    *d_p0,
                ]
            )
        ).to(torch.float64)

    def params(self, ratio: torch.Tensor, nominal: torch.Tensor) -> torch.Tensor:
        """Full parameter tensor with the uncertain columns at ``ratio`` x nominal."""
        full = nominal.clone()
        full[..., self.idx] = nominal[..., self.idx] * ratio
        return full

    def _step(self, s, u, nominal, qd_sign=None):
        """s' for a batch of EKF states (N, S); the dry-friction term is evaluated at ``qd_sign``
        (N, n) when given (its sgn held there), else at q_dot."""
        n, P = self.n, self.P
        q, qd, ratio, dist = s[:, :n], s[:, n : 2 * n], s[:, 2 * n : 2 * n + P], s[:, 2 * n + P :]
        d = dist[:, :n]
        p = self.plant.prepare(self.params(ratio, nominal))
        coulomb = self.plant.coulomb_friction(qd if qd_sign is None else qd_sign, p)
        rhs = u - self.plant.bias_forces(q, qd, p) - coulomb - p["fv"] * qd
        if self.n_d:
            rhs = rhs - d  # M q_ddot + h + tau_f + d = u (the env's convention)
        qdd = torch.linalg.solve(self.plant.mass_matrix(q, p), rhs)
        qd_next = qd + self.dt * qdd
        if self.cfg.disturbance == "oscillator":  # semi-implicit Euler of d_ddot = -w^2 d
            d_dot = dist[:, n : 2 * n] - self.dt * dist[:, 2 * n :] * d
            dist = torch.cat([d + self.dt * d_dot, d_dot, dist[:, 2 * n :]], -1)
        return torch.cat([q + self.dt * qd_next, qd_next, ratio, dist], -1)

    def _predict(self, mean, u):
        """(s-, F = ds'/ds) by one batched evaluation at s and at s + h e_k for every k (forward
        differences, h relative to the state's scale; the sgn of the Coulomb term held at s)."""
        B, S = mean.shape
        n = self.n
        h = 1e-6 * (1.0 + mean.abs())  # (B, S)
        pert = mean.unsqueeze(1) + torch.diag_embed(h)  # (B, S, S): row k = s + h_k e_k
        allp = torch.cat([mean.unsqueeze(1), pert], 1).reshape(B * (S + 1), S)
        rep = lambda x: x.unsqueeze(1).expand(B, S + 1, x.shape[-1]).reshape(B * (S + 1), -1)  # noqa: E731
        out = self._step(allp, rep(u), rep(self.nominal), rep(mean[:, n : 2 * n])).reshape(B, S + 1, S)
        s_pred = out[:, 0]
        F = ((out[:, 1:] - s_pred.unsqueeze(1)) / h.unsqueeze(-1)).transpose(-1, -2)  # F[:, i, k] = d s'_i / d s_k
        return s_pred, F

    def start(self, y, is_init, mean, cov, u_prev):
        """The estimate this step starts from: a plant at its first step starts from the prior (no prediction).
        Returns (mean, cov, u_prev, predict), ``predict`` (B, 1) False where no prediction is made (None: all
        predict)."""
        cfg, n = self.cfg, self.n
        B = y.shape[0]
        predict = None
        if bool(is_init.any()):
            init_dist = torch.zeros(B, self.n_d, dtype=y.dtype)
            if cfg.disturbance == "oscillator":
                init_dist[:, -1] = cfg.oscillator_omega**2
            init_mean = torch.cat(
                [y, torch.zeros(B, n, dtype=y.dtype), torch.ones(B, self.P, dtype=y.dtype), init_dist], -1
            )
            mean = torch.where(is_init, init_mean, mean)
            cov = torch.where(is_init.unsqueeze(-1), self.P0.expand(B, -1, -1), cov)
            u_prev = torch.where(is_init, 0.0, u_prev)
            predict = ~is_init
        return mean, cov, u_prev, predict

    def forward(self, y, is_init, mean, cov, u_prev) -> EKFOutput:
        cfg, n = self.cfg, self.n
        mean, cov, u_prev, predict = self.start(y, is_init, mean, cov, u_prev)
        # predict with the control applied over the last period
        s_pred, F = self._predict(mean, u_prev)
        P_pred = F @ cov @ F.transpose(-1, -2) / cfg.fading + self.Q
        if predict is not None:  # plants at their first step: no prediction
            s_pred = torch.where(predict, s_pred, mean)
            P_pred = torch.where(predict.unsqueeze(-1), P_pred, cov)
        # correct with the measured positions (H = [I 0 0])
        S_mat = P_pred[:, :n, :n] + cfg.meas_std**2 * torch.eye(n, dtype=y.dtype)
        # a plant whose model blew up (it left the box, held) keeps its estimate: S not finite, past 1e100 or not
        # positive definite
        ok = (torch.isfinite(S_mat) & (S_mat.abs() < 1e100)).flatten(1).all(-1)
        if not bool(ok.all()):
            S_mat = torch.where(ok[:, None, None], S_mat, torch.eye(n, dtype=y.dtype))
        L, info = torch.linalg.cholesky_ex(S_mat)
        ok = ok & (info == 0)
        if not bool(ok.all()):
            L = torch.where(ok[:, None, None], L, torch.eye(n, dtype=y.dtype))
        K = torch.cholesky_solve(P_pred[:, :n, :], L).transpose(-1, -2)  # (B, S, n) = P H^T S^-1
        innov = y - s_pred[:, :n]
        new_mean = s_pred + (K @ innov.unsqueeze(-1)).squeeze(-1)
        new_cov = P_pred - K @ P_pred[:, :n, :]
        new_cov = 0.5 * (new_cov + new_cov.transpose(-1, -2))
        if not bool(ok.all()):
            new_mean, new_cov = torch.where(ok[:, None], new_mean, mean), torch.where(ok[:, None, None], new_cov, cov)
        ratio = new_mean[:, 2 * n : 2 * n + self.P].clamp(cfg.theta_min, cfg.theta_max)
        new_mean = torch.cat([new_mean[:, : 2 * n], ratio, new_mean[:, 2 * n + self.P :]], -1)
        theta = self.params(ratio, self.nominal)
        return EKFOutput(theta, new_mean, new_cov)


def make_ekf_modules(
    plant: EulerLagrangePlant, nominal: torch.Tensor, cfg: EKFConfig, dt: float
) -> tuple[TensorModule, TensorModule]:
    """(the EKF step before the policy, the module after RISE that remembers u for the next prediction)."""
    ekf = TensorModule(
        EKFIdentifier(plant, nominal, cfg, dt),
        in_keys={
            "y": keys.POS,
            "is_init": keys.IS_INIT,
            "mean": keys.EKF_MEAN,
            "cov": keys.EKF_COV,
            "u_prev": keys.EKF_U_PREV,
        },
        out_keys={"theta": keys.EKF_THETA, "next_mean": ("next", *keys.EKF_MEAN), "next_cov": ("next", *keys.EKF_COV)},
    )
    memory = make_control_memory(keys.EKF_U_PREV)  # the applied control for the EKF's next prediction
    return ekf, memory


def ekf_state(plant: EulerLagrangePlant, batch: int, cfg: EKFConfig | None = None) -> dict:
    n, P = plant.n_dof, len(plant.uncertain)
    S = (cfg or EKFConfig()).state_size(n, P)
    f64 = torch.float64
    return {
        keys.EKF_MEAN: (Unbounded((batch, S), dtype=f64), 0.0),
        keys.EKF_COV: (Unbounded((batch, S, S), dtype=f64), 0.0),
        keys.EKF_U_PREV: (Unbounded((batch, n), dtype=f64), 0.0),
    }
