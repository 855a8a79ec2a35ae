"""Trajectory planning in TFS space (the supplement's eq:cost_TP ... eq:cons_sym_TP).

The desired joint trajectory q_d(t) = C_q Phi_omega^{n_x}(t) is found as its coefficients C_q
(n, 2 n_x + 1), in our layout [a_0, a_1 .. a_{n_x}, b_1 .. b_{n_x}] with the kernel
[1/2, cos k w t, sin k w t] (eq3.13):

    minimise    trace(C Delta C^T),  Delta = diag(0, 1, 4, .., n_x^2, 1, 4, .., n_x^2)   (eq:cost_TP)
    subject to  |C Phi(tau) - q_obs|^2 >= d_obs   for every sampled tau              (eq:cons_obs_TP)
                q_min <= C Phi(tau) <= q_max      for every sampled tau              (eq:cons_RoM_TP)
                C Phi(T / 2) = q_f                                                   (eq:cons_final_TP)
                C Phi(0) = q_0                                                       (eq:cons_start_TP)
                b_k = 0 (the sine coefficients)                                      (eq:cons_sym_TP)

The cost is the mean squared velocity over a period (up to the factor omega^2 / 2). Without an
obstacle the problem is a convex QP (cvxpy, Clarabel); the obstacle constraints are
convex-greater-than-constant, handled by convex-concave programming (dccp, Shen et al. 2016)
from the obstacle-free optimum. P2POSC is this periodic plan (reach q_f at T/2, back at T);
P2PREG (hold q_f from T/2 on) is the same plan's first half.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from metarl.fourier import tfs_kernel


@dataclass
class TrajectoryPlanConfig:
    """The TFS trajectory planner."""

    n_harmonics: int = 3
    """n_x, harmonics of the planned trajectory"""
    period: float = 5.0
    """T (s): q_f is reached at T / 2 (the paper's P2POSC and P2PREG: 5 s)"""
    samples: int = 64
    """instants tau per period at which the obstacle and range-of-motion constraints hold"""
    q_min: list[float] | None = None
    """lower bounds of the range of motion (rad), one per DoF; None = none"""
    q_max: list[float] | None = None
    """upper bounds of the range of motion (rad); None = none"""
    obstacle: list[float] | None = None
    """q_obs, the obstacle's position in joint space (rad); None = no obstacle"""
    obstacle_distance: float = 0.0
    """d_obs, the least squared distance |q - q_obs|^2 (rad^2) to keep"""
    symmetric: bool = True
    """zero the sine coefficients (eq:cons_sym_TP): the way back retraces the way out"""
    dccp_iterations: int = 50
    """iterations of the convex-concave procedure at most (with an obstacle)"""

    def __post_init__(self):
        if self.n_harmonics < 1 or self.samples < 4 * self.n_harmonics:
            raise ValueError(
                f"need n_harmonics >= 1 and samples >= 4 n_harmonics, got {self.n_harmonics}, {self.samples}"
            )
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be finite and > 0, got {self.period}")
        if not (math.isfinite(self.obstacle_distance) and self.obstacle_distance >= 0):
            raise ValueError(f"obstacle_distance must be finite and >= 0, got {self.obstacle_distance}")
        if self.dccp_iterations < 1:
            raise ValueError(f"dccp_iterations must be >= 1, got {self.dccp_iterations}")


def kernel(t: np.ndarray, omega: float, n: int) -> np.ndarray:
    """metarl.fourier.tfs_kernel as a numpy array (len(t), 2 n + 1), for the solvers."""
    return tfs_kernel(torch.as_tensor(np.asarray(t, dtype=np.float64)), omega, n).numpy()


def plan_tfs(q0, qf, cfg: TrajectoryPlanConfig) -> tuple[np.ndarray, dict]:
    """C_q (n, 2 n_x + 1) of the planned trajectory from q0 (at t = 0, T, ...) to qf (at T / 2),
    and a report {status, cost, min obstacle distance^2 on a 4x finer grid}. Raises ValueError on
    inconsistent input and RuntimeError when the solver finds no feasible plan."""
    import cvxpy as cp

    q0, qf = np.asarray(q0, dtype=float), np.asarray(qf, dtype=float)
    n, nx = q0.shape[0], cfg.n_harmonics
    if q0.ndim != 1 or qf.shape != q0.shape or not (np.isfinite(q0).all() and np.isfinite(qf).all()):
        raise ValueError(f"q0 and qf must be finite vectors of the same length, got {q0}, {qf}")
    bounds = {}
    for name in ("q_min", "q_max", "obstacle"):
        v = getattr(cfg, name)
        if v is not None:
            v = np.asarray(v, dtype=float)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise ValueError(f"{name} needs {n} finite values, got {getattr(cfg, name)}")
        bounds[name] = v
    for q, label in ((q0, "q0"), (qf, "qf")):
        if (bounds["q_min"] is not None and (q < bounds["q_min"]).any()) or (
            bounds["q_max"] is not None and (q > bounds["q_max"]).any()
        ):
            raise ValueError(f"{label} = {q} is outside the range of motion")
        if bounds["obstacle"] is not None and ((q - bounds["obstacle"]) ** 2).sum() < cfg.obstacle_distance:
            raise ValueError(f"{label} = {q} is inside the obstacle's distance")
    omega = 2 * math.pi / cfg.period
    tau = np.arange(cfg.samples) * cfg.period / cfg.samples
    Phi = kernel(tau, omega, nx)  # (S, 2 nx + 1)
    weights = np.concatenate([[0.0], np.arange(1, nx + 1) ** 2, np.arange(1, nx + 1) ** 2])  # Delta
    C = cp.Variable((n, 2 * nx + 1))
    cost = cp.sum(cp.multiply(np.broadcast_to(weights, (n, 2 * nx + 1)), cp.square(C)))  # trace(C Delta C^T)
    ends = kernel(np.array([0.0, cfg.period / 2]), omega, nx)
    cons = [C @ ends[0] == q0, C @ ends[1] == qf]  # eq:cons_start_TP, eq:cons_final_TP
    if cfg.symmetric:
        cons.append(C[:, nx + 1 :] == 0)  # eq:cons_sym_TP
    path = C @ Phi.T  # (n, S)
    if bounds["q_min"] is not None:
        cons.append(path >= bounds["q_min"][:, None])  # eq:cons_RoM_TP
    if bounds["q_max"] is not None:
        cons.append(path <= bounds["q_max"][:, None])
    base = cp.Problem(cp.Minimize(cost), cons)
    base.solve(solver=cp.CLARABEL)
    if base.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"no plan within the range of motion: {base.status}")
    report = {"status": base.status}
    if bounds["obstacle"] is not None and cfg.obstacle_distance > 0:
        import dccp  # noqa: F401  (registers method="dccp")

        q_obs = bounds["obstacle"][:, None]
        obstacle = [
            cp.sum(cp.square(path[:, s] - q_obs[:, 0])) >= cfg.obstacle_distance for s in range(cfg.samples)
        ]  # eq:cons_obs_TP
        problem = cp.Problem(cp.Minimize(cost), cons + obstacle)
        problem.solve(
            method="dccp", solver=cp.CLARABEL, max_iter=cfg.dccp_iterations, seed=0
        )  # k_ccp = 1: starts from the obstacle-free plan
        if C.value is None:
            raise RuntimeError("the convex-concave procedure found no plan around the obstacle")
        report.update(status=problem.status, dccp_max_iter=cfg.dccp_iterations)
    Cq = np.asarray(C.value)
    q = Cq @ kernel(np.linspace(0, cfg.period, 4 * cfg.samples, endpoint=False), omega, nx).T
    report["cost"] = float((weights * Cq**2).sum())
    if bounds["obstacle"] is not None:
        report["min_obstacle_distance2"] = float(((q - bounds["obstacle"][:, None]) ** 2).sum(0).min())
    return Cq, report


def analytic_symmetric_plan(q0, qf, n_harmonics: int) -> np.ndarray:
    """The obstacle- and bound-free optimum with zero sine terms, in closed form: a_0 = q0 + qf,
    odd a_k = (q0 - qf) / (2 k^2 S), S = sum over odd k <= n_x of 1 / k^2, even a_k = 0 (the
    minimum of sum k^2 a_k^2 subject to sum over odd k of a_k = (q0 - qf) / 2)."""
    q0, qf = np.asarray(q0, dtype=float), np.asarray(qf, dtype=float)
    k = np.arange(1, n_harmonics + 1)
    odd = k % 2 == 1
    S = (1.0 / k[odd] ** 2).sum()
    a = np.zeros((q0.shape[0], n_harmonics))
    a[:, odd] = np.outer((q0 - qf) / 2, 1.0 / (k[odd] ** 2 * S))
    return np.concatenate([(q0 + qf)[:, None], a, np.zeros_like(a)], 1)
