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

    a(lambda) = clip(-A^T lambda / 2, 0, 1), g(lambda) = |a|^2 + lambda^T (A a + b - tau_req) - |lambda|^2 / (4 w),
    (concave) grad g = A a + b - tau_req - lambda / (2 w),

maximised by a semi-smooth Newton method (generalised Hessian -(A_F A_F^T / 2 + I / (2 w)), F
the muscles inside their bounds) with a backtracking line search (tried only where the full step
does not ascend), each plant on its own until its gradient is below the tolerance. The dual
is strongly concave, so the iteration converges from any start; in a closed loop the previous
step's lambda (per-plant carried state) is an excellent warm start. a(lambda*) is the exact
primal optimum (tested against OSQP on the same problems).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from numba import njit
from torchrl.data import Unbounded

from metarl import keys
from metarl.envs.tracking_env import SimulationDiverged
from metarl.modules.tensor_module import TensorModule, as_numpy

STEPS = np.array(
    [0.5, 0.25, 0.125, 0.0625, 1 / 32, 1 / 256]
)  # line-search fallbacks when the full Newton step does not ascend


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
            raise ValueError(f"torque_weight must be finite and > 0, got {self.torque_weight}")
        if self.max_iterations < 1 or not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"cmc needs max_iterations >= 1 and a finite tolerance > 0, got {self}")


@njit(cache=True)
def _dual(A, c, lam, w, a, Aa):
    """g(lambda) for one plant, A (d, m), c = b - tau_req (d,); writes a(lambda) into ``a`` and A a into ``Aa``."""
    d, m = A.shape
    g = 0.0
    for j in range(m):
        zj = 0.0
        for i in range(d):
            zj -= 0.5 * lam[i] * A[i, j]
        a[j] = min(max(zj, 0.0), 1.0)
        g += a[j] * a[j]
    for i in range(d):
        s = 0.0
        for j in range(m):
            s += A[i, j] * a[j]
        Aa[i] = s
        g += lam[i] * (s + c[i]) - lam[i] * lam[i] / (4 * w)
    return g


@njit(cache=True)
def _solve_spd(H, r):
    """H x = r for a small symmetric positive definite H (Cholesky, in place on copies)."""
    d = H.shape[0]
    L = np.zeros((d, d))
    for i in range(d):
        for k in range(i + 1):
            s = H[i, k]
            for j in range(k):
                s -= L[i, j] * L[k, j]
            L[i, k] = math.sqrt(s) if i == k else s / L[k, k]
    y = np.empty(d)
    for i in range(d):
        s = r[i]
        for j in range(i):
            s -= L[i, j] * y[j]
        y[i] = s / L[i, i]
    x = np.empty(d)
    for i in range(d - 1, -1, -1):
        s = y[i]
        for j in range(i + 1, d):
            s -= L[j, i] * x[j]
        x[i] = s / L[i, i]
    return x


@njit(cache=True)
def _all_finite(x):
    for v in x.ravel():
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def solve_batch(A, b, tau, lam, w, tol, max_it, steps):
    """The dual semi-smooth Newton method for each plant on its own (so a batch gives exactly
    what each plant alone would): activations (B, m), lambda (B, d), the torque A a + b (B, d),
    most iterations; (None, ..., -1) if an input is not finite (checked before any work)."""
    B, d, m = A.shape
    if not (_all_finite(A) and _all_finite(b) and _all_finite(tau) and _all_finite(lam)):
        return np.empty((0, m)), lam, b, -1
    c = b - tau
    a_out, Aa_out, lam_out = np.empty((B, m)), np.empty((B, d)), lam.copy()
    most = 0
    a_new, Aa_new, a_try, Aa_try = np.empty(m), np.empty(d), np.empty(m), np.empty(d)
    H = np.empty((d, d))
    for p in range(B):
        Ap, cp, lp = A[p], c[p], lam_out[p]
        a, Aa = a_out[p], Aa_out[p]
        g = _dual(Ap, cp, lp, w, a, Aa)
        it = 0
        for it in range(1, max_it + 1):
            grad = Aa + cp - lp / (2 * w)
            if np.abs(grad).max() < tol:
                it -= 1
                break
            H[:] = 0.0  # -(generalised Hessian of g): A_F A_F^T / 2 + I / (2 w), F = muscles inside their bounds
            for j in range(m):
                zj = 0.0
                for q in range(d):
                    zj -= 0.5 * lp[q] * Ap[q, j]
                if zj >= 0.0 and zj < 1.0:  # z = 0 counts as free: a start at lambda = 0 moves
                    for i in range(d):
                        for k in range(i + 1):
                            H[i, k] += 0.5 * Ap[i, j] * Ap[k, j]
            for i in range(d):
                H[i, i] += 1.0 / (2 * w)
                for k in range(i):
                    H[k, i] = H[i, k]
            direction = _solve_spd(H, grad)  # the Newton ascent direction
            g_new = _dual(Ap, cp, lp + direction, w, a_new, Aa_new)
            if g_new > g:
                lp += direction
                g = g_new
                a[:], Aa[:] = a_new, Aa_new
                continue
            best, g_best = -1, g  # backtrack: the best of the shorter steps, if any ascends
            for k in range(steps.shape[0]):
                g_try = _dual(Ap, cp, lp + steps[k] * direction, w, a_try, Aa_try)
                if g_try > g_best:
                    best, g_best = k, g_try
            if best < 0:
                break  # at the optimum to rounding
            lp += steps[best] * direction
            g = _dual(Ap, cp, lp, w, a, Aa)
        most = max(most, it)
    return a_out, lam_out, Aa_out + b, most


class NonFiniteProblem(ValueError):
    """The static optimisation was given non-finite numbers."""


def static_optimisation(
    A: torch.Tensor, b: torch.Tensor, tau: torch.Tensor, cfg: CMCConfig, lam0: torch.Tensor | None = None
):
    """Activations (B, m) for the required torques ``tau`` (B, d), with the torque model
    tau(a) = A a + b, A (B, d, m), b (B, d).

    Returns (a, lambda (B, d) — the warm start of the next call —, the achieved torque A a + b,
    Newton iterations used (the most of any plant)), as float64 tensors. Raises ValueError on
    wrong shapes or non-finite input. Compiled with numba (cached on disk after the first call):
    per plant a few Newton steps of O(d^2 m) loops, no per-operation overhead."""
    if A.ndim != 3 or tuple(b.shape) != tuple(A.shape[:2]) or tuple(tau.shape) != tuple(A.shape[:2]):
        raise ValueError(
            f"need A (B, d, m), b and tau (B, d); got {tuple(A.shape)}, {tuple(b.shape)}, {tuple(tau.shape)}"
        )
    A, b, tau = _f64(A), _f64(b), _f64(tau)
    lam = np.zeros(b.shape) if lam0 is None else _f64(lam0)  # copied inside the solver
    if lam.shape != b.shape:
        raise ValueError(f"lam0 must have the shape of tau {tuple(b.shape)}, got {tuple(lam.shape)}")
    a, lam, achieved, it = solve_batch(
        A, b, tau, lam, float(cfg.torque_weight), float(cfg.tolerance), int(cfg.max_iterations), STEPS
    )
    if it < 0:
        raise NonFiniteProblem("static optimisation: A, b, the required torques and the warm start must be finite")
    t = torch.from_numpy
    return t(a), t(lam), t(achieved), it


def _f64(x) -> np.ndarray:
    """A C-contiguous float64 numpy view of a tensor or array (a copy only if needed)."""
    return np.ascontiguousarray(as_numpy(x) if isinstance(x, torch.Tensor) else x, dtype=np.float64)


class CMCOutput(NamedTuple):
    """What :class:`ComputedMuscleControl` returns each step."""

    activation: torch.Tensor
    """(B, m) the muscles' activations a"""
    torque: torch.Tensor
    """(B, d) the torque A a + b they produce"""
    next_lam: torch.Tensor
    """(B, d) the dual variable, the next step's warm start"""


class ComputedMuscleControl(torch.nn.Module):
    """The CMC step in the loop: the controller's required torques u (B, d) -> activations (B, m),
    with the env's torque model (A, b) and the previous step's dual variable as warm start."""

    def __init__(self, cfg: CMCConfig):
        super().__init__()
        self.cfg = cfg

    def forward(self, t, u, A, b, is_init, lam) -> CMCOutput:
        lam = torch.where(is_init, torch.zeros_like(lam), lam)
        try:
            a, lam, achieved, _ = static_optimisation(A, b, u, self.cfg, lam0=lam)
        except NonFiniteProblem as err:  # a controller that blew up: stop as a diverged simulation, naming the time
            bad = (~torch.isfinite(u).all(-1)).nonzero().flatten()[:4].tolist()
            time = float(t.reshape(-1)[0])
            raise SimulationDiverged(
                f"the closed loop diverged at t = {time:.4f} s: computed muscle control got non-finite input "
                f"(required torques of plants {bad}: {u[bad].tolist()})",
                time,
                {"u": u[bad].tolist()},
            ) from err
        return CMCOutput(a, achieved, lam)


CMC_LAMBDA = ("muscle", "dual")  # the static optimisation's dual variable: the next step's warm start
CMC_TORQUE = ("muscle", "torque")  # the torque A a + b the activations produce (differs from u when saturated)


def make_cmc_module(
    cfg: CMCConfig, activation_key=("muscle", "activation"), a_key=("muscle", "A"), b_key=("muscle", "b")
) -> TensorModule:
    return TensorModule(
        ComputedMuscleControl(cfg),
        in_keys={"t": keys.TIME, "u": keys.ACTION, "A": a_key, "b": b_key, "is_init": keys.IS_INIT, "lam": CMC_LAMBDA},
        out_keys={"activation": activation_key, "torque": CMC_TORQUE, "next_lam": ("next", *CMC_LAMBDA)},
    )


def cmc_state(n_dof: int, batch: int) -> dict:
    """Carried state, key -> (spec, initial value): the dual variable, 0 (a cold start)."""
    return {CMC_LAMBDA: (Unbounded((batch, n_dof), dtype=torch.float64), 0.0)}
