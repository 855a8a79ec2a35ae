"""The EKF identifier's step compiled per plant (numba): :class:`metarl.modules.ekf.EKFIdentifier`'s
prediction (the plant's step at the estimate and at every forward-difference perturbation, through
the plant's ``compiled_accel``), covariance propagation and correction by the measured positions.

The same equations, in the same order, as the torch module; the plant constants of the perturbed
parameter estimates come from the plant's torch ``kernel_params`` (one batched call per step, so
any plant with a ``compiled_accel`` works). The arithmetic differs in summation order only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from metarl.envs.compiled_step import _coulomb


@njit(cache=True)
def ekf_model_step(s, u, pp, qd_sign, n, P, osc, dt, friction, accel, out, tau, qdd):
    """EKFIdentifier._step for one state ``s`` (S,) under the control u with plant constants ``pp``,
    the dry friction's sgn held at ``qd_sign``; s' into ``out``."""
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    S = s.shape[0]
    n_d = S - 2 * n - P
    q, qd = s[:n], s[n : 2 * n]
    for j in range(n):  # M q_ddot + h + tau_f + d = u; accel gives M^-1 (tau - h)
        tau[j] = u[j] - _coulomb(qd_sign[j], pp[j], law, eps, ratio, vs) - pp[n + j] * qd[j]
        if n_d:
            tau[j] = tau[j] - s[2 * n + P + j]
    accel(q, qd, tau, pp, qdd)
    for j in range(n):
        v = qd[j] + dt * qdd[j]
        out[n + j] = v
        out[j] = q[j] + dt * v
    for i in range(2 * n, S):
        out[i] = s[i]
    if osc:  # semi-implicit Euler of d_ddot = -w^2 d: d_dot' = d_dot - dt w^2 d, d' = d + dt d_dot'
        d0, w2 = 2 * n + P, s[2 * n + P + 2 * n]
        for j in range(n):
            d, d_dot = s[d0 + j], s[d0 + n + j] - dt * w2 * s[d0 + j]
            out[d0 + j] = d + dt * d_dot
            out[d0 + n + j] = d_dot


@njit(cache=True)
def ekf_steps(y, predict, mean, cov, u, h, pp, n, P, osc, dt, Q, meas_var, fading, theta_min, theta_max, friction, accel, new_mean, new_cov):
    """One EKF step of every plant (B plants): prediction by forward differences (steps h (B, S); ``pp``
    (B, 1 + P, K): the plant constants at the estimate, then at each perturbed parameter ratio), skipped
    where ``predict`` is False (a plant's first step), then the correction by y = q. Writes the new
    mean (ratios clamped to [theta_min, theta_max]) and the symmetrised covariance."""
    B, S = mean.shape
    out0, out, tau, qdd = np.empty(S), np.empty(S), np.empty(n), np.empty(n)
    s, F, FP = np.empty(S), np.empty((S, S)), np.empty((S, S))
    s_pred, P_pred = np.empty(S), np.empty((S, S))
    for p in range(B):
        m, qd_sign = mean[p], mean[p, n : 2 * n].copy()
        if predict[p]:
            ekf_model_step(m, u[p], pp[p, 0], qd_sign, n, P, osc, dt, friction, accel, out0, tau, qdd)
            for k in range(S):
                for i in range(S):
                    s[i] = m[i]
                s[k] = m[k] + h[p, k]
                row = 1 + k - 2 * n if 2 * n <= k < 2 * n + P else 0  # a ratio perturbed: its own plant constants
                ekf_model_step(s, u[p], pp[p, row], qd_sign, n, P, osc, dt, friction, accel, out, tau, qdd)
                for i in range(S):
                    F[i, k] = (out[i] - out0[i]) / h[p, k]
            for i in range(S):  # P- = F P F^T / lambda + Q (F's exact zeros skipped: a state that does not move another)
                s_pred[i] = out0[i]
                for j in range(S):
                    FP[i, j] = 0.0
                for l in range(S):
                    f = F[i, l]
                    if f != 0.0:
                        for j in range(S):
                            FP[i, j] += f * cov[p, l, j]
            for i in range(S):
                for j in range(S):
                    P_pred[i, j] = 0.0
                for l in range(S):
                    for j in range(S):
                        f = F[j, l]
                        if f != 0.0:
                            P_pred[i, j] += FP[i, l] * f
                for j in range(S):
                    P_pred[i, j] = P_pred[i, j] / fading + Q[i, j]
        else:
            s_pred[:] = m
            P_pred[:, :] = cov[p]
        Sm = P_pred[:n, :n].copy()  # the correction with H = [I 0 0]
        for j in range(n):
            Sm[j, j] += meas_var
        if not (np.isfinite(Sm).all() and np.abs(Sm).max() < 1e100):  # a plant whose model blew up (it left the box, held): its estimate stays
            new_mean[p, :] = mean[p]
            new_cov[p, :, :] = cov[p]
            for i in range(2 * n, 2 * n + P):
                new_mean[p, i] = min(max(new_mean[p, i], theta_min), theta_max)
            continue
        Kt = np.linalg.solve(Sm, P_pred[:n, :].copy())  # (n, S) = S^-1 H P = K^T
        for i in range(S):
            acc = s_pred[i]
            for j in range(n):
                acc += Kt[j, i] * (y[p, j] - s_pred[j])
            new_mean[p, i] = acc
        for i in range(S):
            for j in range(S):
                acc = 0.0
                for l in range(n):
                    acc += Kt[l, i] * P_pred[l, j]
                FP[i, j] = P_pred[i, j] - acc
        for i in range(S):
            for j in range(S):
                new_cov[p, i, j] = 0.5 * (FP[i, j] + FP[j, i])
        for i in range(2 * n, 2 * n + P):
            new_mean[p, i] = min(max(new_mean[p, i], theta_min), theta_max)
