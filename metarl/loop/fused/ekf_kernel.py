"""The EKF identifier's step per plant (numba), for the fused indirect loop (:mod:`metarl.loop.fused.indirect_kernel`):
:class:`metarl.modules.ekf.EKFIdentifier`'s prediction (the plant's step at the estimate through its
``compiled_accel``), F = ds'/ds from the plant's analytic Jacobian (``compiled_accel_jacobian`` and
``compiled_kernel_params_jacobian``) in one model evaluation, covariance propagation and correction by the measured
positions: the same equations, in the same order, as the torch module (the arithmetic differs in summation order only).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from metarl.envs.compiled_step import _coulomb


class JacobianScratch(NamedTuple):
    """The scratch arrays of :func:`ekf_jacobian` (:func:`jacobian_scratch` makes them; tau and qdd
    :func:`ekf_model_step`'s too)."""

    tau: np.ndarray
    """(n,) the model's torque"""
    qdd: np.ndarray
    """(n,) its acceleration"""
    jac: np.ndarray
    """(n (3 n + K),) d q_ddot / d [q, q_dot, tau, pp], row-major"""
    dpp: np.ndarray
    """(K T,) d pp / d theta, row-major"""
    G: np.ndarray
    """(n, K) d q_ddot / d pp with the friction's terms"""


class FilterScratch(NamedTuple):
    """The scratch arrays of :func:`_filter_plant` (:func:`filter_scratch` makes them)."""

    new_mean: np.ndarray
    """(S,) the corrected mean"""
    new_cov: np.ndarray
    """(S, S) its covariance"""
    s_pred: np.ndarray
    """(S,) the prediction"""
    P_pred: np.ndarray
    """(S, S) its covariance"""
    FP: np.ndarray
    """(S, S) F P"""
    nz: np.ndarray
    """(S, S) int64: F's nonzero columns per row"""
    nnz: np.ndarray
    """(S,) int64: their count"""
    L: np.ndarray
    """(n, n) the innovation's Cholesky factor"""
    Kt: np.ndarray
    """(n, S) the gain, transposed"""


@njit(cache=True)
def jacobian_scratch(n, K, T):
    """The scratch arrays of :func:`ekf_jacobian` for n joints, K kernel_params and T parameters."""
    return JacobianScratch(np.empty(n), np.empty(n), np.empty(n * (3 * n + K)), np.empty(K * T), np.empty((n, K)))


@njit(cache=True)
def filter_scratch(S, n):
    """The scratch arrays of :func:`_filter_plant` for S states and n measured positions."""
    return FilterScratch(
        np.empty(S),
        np.empty((S, S)),
        np.empty(S),
        np.empty((S, S)),
        np.empty((S, S)),
        np.empty((S, S), np.int64),
        np.empty(S, np.int64),
        np.empty((n, n)),
        np.empty((n, S)),
    )


@njit(cache=True, inline="always")
def ekf_model_step(s, u, pp, qd_sign, ekf, out, tau, qdd):
    """EKFIdentifier._step for one state ``s`` (S,) under the control u (n,) with plant constants ``pp``, the dry
    friction's sgn held at ``qd_sign``; s' into ``out``. ``ekf`` (an EKFConstants) gives the model (its ``accel``,
    friction law and step), the disturbance's form and the number of ratios; ``tau``, ``qdd`` are (n,) scratch."""
    n, P, osc, dt, accel = u.shape[0], ekf.idx.shape[0], ekf.osc, ekf.dt, ekf.accel
    friction = ekf.friction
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
def _propagate(F, cov, Q, fading, P_pred, FP, nz, nnz):
    """P- = F P F^T / lambda + Q over F's nonzero entries only (most rows of F hold one to three: a state
    that does not move another); ``nz``, ``nnz`` (S, S), (S,) int scratch for their columns. P- is symmetric:
    its upper triangle is computed and mirrored."""
    S = F.shape[0]
    for i in range(S):
        c = 0
        for l in range(S):
            if F[i, l] != 0.0:
                nz[i, c] = l
                c += 1
        nnz[i] = c
    for i in range(S):  # FP = F P
        for j in range(S):
            FP[i, j] = 0.0
        for c in range(nnz[i]):
            l = nz[i, c]
            f = F[i, l]
            for j in range(S):
                FP[i, j] += f * cov[l, j]
    for i in range(S):  # P- = FP F^T
        for j in range(i, S):
            acc = 0.0
            for c in range(nnz[j]):
                l = nz[j, c]
                acc += FP[i, l] * F[j, l]
            P_pred[i, j] = acc / fading + Q[i, j]
        for j in range(i):
            P_pred[i, j] = P_pred[j, i]


@njit(cache=True)
def _correct(y, s_pred, P_pred, n, meas_var, new_mean, new_cov, FP, L, Kt):
    """The correction by y = q (H = [I 0 0]) into new_mean, new_cov; False (nothing written) where the
    innovation matrix S = H P- H^T + R is not finite, past 1e100 or not positive definite (its Cholesky
    factor fails): the plant's model blew up (it left the box and is held)."""
    S = s_pred.shape[0]
    for i in range(n):
        for j in range(n):
            L[i, j] = P_pred[i, j]
        L[i, i] += meas_var
    for i in range(n):
        for j in range(n):
            if not abs(L[i, j]) < 1e100:  # NaN fails too
                return False
    for j in range(n):  # S = L L^T in place (lower triangle)
        d = L[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 1e-300:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            acc = L[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
    for i in range(n):  # Kt (n, S) = S^-1 H P- = K^T by the two triangular solves
        for c in range(S):
            Kt[i, c] = P_pred[i, c]
    for c in range(S):
        for i in range(n):
            acc = Kt[i, c]
            for k in range(i):
                acc -= L[i, k] * Kt[k, c]
            Kt[i, c] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = Kt[i, c]
            for k in range(i + 1, n):
                acc -= L[k, i] * Kt[k, c]
            Kt[i, c] = acc / L[i, i]
    for i in range(S):
        acc = s_pred[i]
        for j in range(n):
            acc += Kt[j, i] * (y[j] - s_pred[j])
        new_mean[i] = acc
    for i in range(S):
        for j in range(S):
            acc = 0.0
            for l in range(n):
                acc += Kt[l, i] * P_pred[l, j]
            FP[i, j] = P_pred[i, j] - acc
    for i in range(S):
        for j in range(S):
            new_cov[i, j] = 0.5 * (FP[i, j] + FP[j, i])
    return True


@njit(cache=True)
def _clamp_ratios(row, n, P, theta_min, theta_max):
    for i in range(2 * n, 2 * n + P):
        row[i] = min(max(row[i], theta_min), theta_max)


@njit(cache=True, inline="always")
def _filter_plant(predicted, m, cov, y, s_pred_model, F, ekf, work):
    """The rest of one plant's EKF step once its prediction ``s_pred_model`` and Jacobian ``F`` are made (``predicted``;
    otherwise the estimate ``m``, ``cov`` itself): the propagation, the correction by ``y`` (the estimate kept where it
    is not defined, :func:`_correct`) and the ratios' clamp (``ekf``'s constants), into ``work.new_mean``,
    ``work.new_cov`` (``work``: a :class:`FilterScratch`)."""
    n, P = y.shape[0], ekf.idx.shape[0]
    s_pred, P_pred, FP, new_mean, new_cov = work.s_pred, work.P_pred, work.FP, work.new_mean, work.new_cov
    if predicted:
        s_pred[:] = s_pred_model
        _propagate(F, cov, ekf.Q, ekf.fading, P_pred, FP, work.nz, work.nnz)
    else:
        s_pred[:] = m
        P_pred[:, :] = cov
    if not _correct(y, s_pred, P_pred, n, ekf.meas_var, new_mean, new_cov, FP, work.L, work.Kt):
        new_mean[:] = m
        new_cov[:, :] = cov
    _clamp_ratios(new_mean, n, P, ekf.theta_min, ekf.theta_max)


@njit(cache=True, inline="always")
def ekf_jacobian(m, u, pp, theta, nominal, ekf, F, work):
    """F = ds'/ds of :func:`ekf_model_step` at the state ``m`` under the control u analytically, from the plant's
    ``compiled_accel_jacobian`` (d q_ddot / d [q, q_dot, tau, pp]) and ``compiled_kernel_params_jacobian`` (d pp / d
    theta at the full parameter row ``theta``; ratio k scales the parameter ekf.idx[k] of ``nominal``), both in ``ekf``
    (an EKFConstants), the friction and disturbance terms by the chain rule (the Coulomb term's sgn held: zero
    derivative in q_dot). ``work`` is a :class:`JacobianScratch`."""
    n, idx, osc, dt = u.shape[0], ekf.idx, ekf.osc, ekf.dt
    P, friction, accel_jacobian, params_jacobian = idx.shape[0], ekf.friction, ekf.accel_jacobian, ekf.params_jacobian
    tau, qdd, jac, dpp, G = work.tau, work.qdd, work.jac, work.dpp, work.G
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    S = m.shape[0]
    n_d = S - 2 * n - P
    K = pp.shape[0]
    W = 3 * n + K
    q, qd = m[:n], m[n : 2 * n]
    for j in range(n):
        tau[j] = u[j] - _coulomb(qd[j], pp[j], law, eps, ratio, vs) - pp[n + j] * qd[j]
        if n_d:
            tau[j] = tau[j] - m[2 * n + P + j]
    accel_jacobian(q, qd, tau, pp, qdd, jac)
    params_jacobian(theta, dpp)
    T = theta.shape[0]
    for i in range(S):
        for k in range(S):
            F[i, k] = 0.0
    for i in range(
        n
    ):  # G = d q_ddot / d pp with tau's friction: d tau_j / d fs_j = -coulomb(sgn, 1), d tau_j / d fv_j = -q_dot_j
        for c in range(K):
            G[i, c] = jac[i * W + 3 * n + c]
        for j in range(n):
            G[i, j] -= jac[i * W + 2 * n + j] * _coulomb(qd[j], 1.0, law, eps, ratio, vs)
            G[i, n + j] -= jac[i * W + 2 * n + j] * qd[j]
    for i in range(n):  # rows of q_dot' = q_dot + dt q_ddot
        r = n + i
        for j in range(n):
            F[r, j] = dt * jac[i * W + j]
            F[r, n + j] = dt * (jac[i * W + n + j] - jac[i * W + 2 * n + j] * pp[n + j])
            if n_d:
                F[r, 2 * n + P + j] = -dt * jac[i * W + 2 * n + j]
        F[r, r] += 1.0
        for k in range(P):
            col = idx[k]
            acc = 0.0
            for c in range(K):
                acc += G[i, c] * dpp[c * T + col]
            F[r, 2 * n + k] = dt * acc * nominal[col]
    for i in range(n):  # rows of q' = q + dt q_dot'
        for k in range(S):
            F[i, k] = dt * F[n + i, k]
        F[i, i] += 1.0
    for i in range(2 * n, S):
        F[i, i] = 1.0
    if osc:  # d_dot' = d_dot - dt w^2 d, d' = d + dt d_dot'
        d0 = 2 * n + P
        wi = d0 + 2 * n
        w2 = m[wi]
        for j in range(n):
            dj, dd = d0 + j, d0 + n + j
            F[dd, dj], F[dd, dd], F[dd, wi] = -dt * w2, 1.0, -dt * m[dj]
            F[dj, dj], F[dj, dd], F[dj, wi] = 1.0 - dt * dt * w2, dt, -dt * dt * m[dj]
