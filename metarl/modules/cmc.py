"""Computed muscle control (Thelen et al. 2003): required joint torques -> muscle activations.

The static optimisation of CMC, for each plant of a batch, with muscle forces linear in the
activations a (MuJoCo's muscles: f_i = gain_i(L, V) a_i + bias_i(L, V)) and the torques they
produce on the controlled DoF tau(a) = A a + b (A: moment arms times gains, b: the passive
forces' torques):

    minimise  sum_i a_i^2 + w |A a + b - tau_req|^2   subject to  0 <= a <= 1.

The torque match is a penalty of weight w (``torque_weight``) rather than an equality: when the
required torque is out of the muscles' reach (a flexor saturating at the end of a reach, as in
the paper's P2POSC run) the solution saturates instead of failing. With d DoF (3 for the spine)
and m muscles (162) the problem is solved in its d-dimensional dual: with lambda the
multiplier of r = A a + b - tau_req,

    a(lambda) = clip(-A^T lambda / 2, 0, 1),
    g(lambda) = |a|^2 + lambda^T (A a + b - tau_req) - |lambda|^2 / (4 w),   (concave)
    grad g = A a + b - tau_req - lambda / (2 w),

maximised by a semi-smooth Newton method (generalised Hessian -(A_F A_F^T / 2 + I / (2 w)), F
the muscles inside their bounds) with a batched backtracking line search (tried only where the full step does not ascend). The dual
is strongly concave, so the iteration converges from any start; in a closed loop the previous
step's lambda (per-plant carried state) is an excellent warm start. a(lambda*) is the exact
primal optimum (tested against OSQP on the same problems).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torchrl.data import Unbounded

from metarl import keys
from metarl.modules.td import TensorModule

STEPS = np.array([0.5, 0.25, 0.125, 0.0625, 1 / 32, 1 / 256])  # line-search fallbacks when the full Newton step does not ascend


@dataclass
class CMCConfig:
    """The static optimisation of computed muscle control."""

    torque_weight: float = 1e4
    """w of the torque-match penalty ((N m)^-2); large = near-exact torques when reachable"""
    max_iterations: int = 30
    """Newton iterations at most"""
    tolerance: float = 1e-6
    """stop when |grad g| (N m: the torque residual minus lambda / 2w) is below this for every plant"""

    def __post_init__(self):
        if not (math.isfinite(self.torque_weight) and self.torque_weight > 0):
            raise ValueError(f"cmc.torque_weight must be finite and > 0, got {self.torque_weight}")
        if self.max_iterations < 1 or not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"cmc needs max_iterations >= 1 and a finite tolerance > 0, got {self}")


def _dual(A, c, lam, w):
    """g(lambda), a(lambda), z = -A^T lambda / 2 and A a for A (B, d, m), c = b - tau_req (B, d),
    lambda (..., B, d)."""
    z = -0.5 * (lam[..., None, :] @ A)[..., 0, :]
    a = np.clip(z, 0.0, 1.0)
    Aa = (A @ a[..., None])[..., 0]
    g = (a * a).sum(-1) + (lam * (Aa + c)).sum(-1) - (lam * lam).sum(-1) / (4 * w)
    return g, a, z, Aa


def static_optimisation(A: torch.Tensor, b: torch.Tensor, tau: torch.Tensor, cfg: CMCConfig, lam0: torch.Tensor | None = None):
    """Activations (B, m) for the required torques ``tau`` (B, d), with the torque model
    tau(a) = A a + b, A (B, d, m), b (B, d).

    Returns (a, lambda (B, d) — the warm start of the next call —, the achieved torque A a + b,
    Newton iterations used), as float64 tensors. Raises ValueError on wrong shapes or
    non-finite input. Runs in numpy: for these small dense problems its per-call overhead is a
    fraction of torch's (the solve is the CMC step of every control period)."""
    if A.ndim != 3 or tuple(b.shape) != tuple(A.shape[:2]) or tuple(tau.shape) != tuple(A.shape[:2]):
        raise ValueError(f"need A (B, d, m), b and tau (B, d); got {tuple(A.shape)}, {tuple(b.shape)}, {tuple(tau.shape)}")
    A, b, tau = (np.asarray(x, dtype=np.float64) for x in (A, b, tau))
    if not (np.isfinite(A).all() and np.isfinite(b).all() and np.isfinite(tau).all()):
        raise ValueError("static optimisation: A, b and the required torques must be finite")
    w = cfg.torque_weight
    B, d, _ = A.shape
    c = b - tau
    lam = np.zeros((B, d)) if lam0 is None else np.array(lam0, dtype=np.float64)
    ridge = np.eye(d) / (2 * w)
    g, a, z, Aa = _dual(A, c, lam, w)
    done = np.zeros(B, dtype=bool)  # a plant stops at its own convergence: batched == each plant alone
    it = 0
    for it in range(1, cfg.max_iterations + 1):
        grad = Aa + c - lam / (2 * w)
        done |= np.abs(grad).max(-1) < cfg.tolerance
        if done.all():
            it -= 1
            break
        free = ((z >= 0) & (z < 1)).astype(np.float64)  # z = 0 counts as free: a start at lambda = 0 moves
        H = 0.5 * (A * free[:, None, :]) @ A.transpose(0, 2, 1) + ridge  # -(generalised Hessian of g)
        direction = np.linalg.solve(H, grad[..., None])[..., 0]  # the Newton ascent direction
        g_new, a_new, z_new, Aa_new = _dual(A, c, lam + direction, w)
        up = g_new > g
        if not up.all():  # backtrack where the full step does not ascend
            trial = lam + STEPS[:, None, None] * direction
            g_trial, _, _, _ = _dual(A, c, trial, w)
            best = g_trial.argmax(0)
            g_best = g_trial[best, np.arange(B)]
            fallback = ~up & (g_best > g)
            done |= ~(up | fallback)  # at the optimum to rounding
            lam = np.where(up[:, None] & ~done[:, None], lam + direction, np.where(fallback[:, None] & ~done[:, None], trial[best, np.arange(B)], lam))
            g, a, z, Aa = _dual(A, c, lam, w)
        elif done.any():
            lam = np.where(done[:, None], lam, lam + direction)
            g, a, z, Aa = _dual(A, c, lam, w)
        else:
            lam, g, a, z, Aa = lam + direction, g_new, a_new, z_new, Aa_new
        if done.all():
            break
    t = torch.from_numpy
    return t(a), t(lam), t(Aa + b), it


class ComputedMuscleControl(torch.nn.Module):
    """The CMC step in the loop: the controller's required torques u (B, d) -> activations (B, m),
    with the env's torque model (A, b) and the previous step's dual variable as warm start."""

    def __init__(self, cfg: CMCConfig):
        super().__init__()
        self.cfg = cfg

    def forward(self, u, A, b, is_init, lam):
        lam = torch.where(is_init, torch.zeros_like(lam), lam)
        a, lam, achieved, _ = static_optimisation(A, b, u, self.cfg, lam0=lam)
        return a, achieved, lam


CMC_LAMBDA = ("muscle", "dual")  # the static optimisation's dual variable: the next step's warm start
CMC_TORQUE = ("muscle", "torque")  # the torque A a + b the activations produce (differs from u when saturated)


def make_cmc_module(cfg: CMCConfig, activation_key=("muscle", "activation"), a_key=("muscle", "A"), b_key=("muscle", "b")) -> TensorModule:
    return TensorModule(ComputedMuscleControl(cfg), in_keys=[keys.ACTION, a_key, b_key, keys.IS_INIT, CMC_LAMBDA],
                        out_keys=[activation_key, CMC_TORQUE, ("next", *CMC_LAMBDA)])


def cmc_state(n_dof: int, batch: int) -> dict:
    """Carried state, key -> (spec, initial value): the dual variable, 0 (a cold start)."""
    return {CMC_LAMBDA: (Unbounded((batch, n_dof), dtype=torch.float64), 0.0)}
