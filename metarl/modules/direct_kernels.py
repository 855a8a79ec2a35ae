"""Compiled per-step kernels of the direct approach (numba), one loop over the plants each.

For a batch of B plants the per-step math of the direct approach is a few hundred flops per
plant spread over ~100 small tensor operations; issued one by one from Python, their overhead
(~2-5 us each) is most of a step at small B, and at large B their intermediates are the memory
traffic. These kernels compute the same quantities in one pass per plant (float64, the
equations' order of operations; tested against the torch formulas). The modules in
:mod:`metarl.modules.meta_rl` and :mod:`metarl.modules.cgan_policy` call them; the replay
buffer's bookkeeping and the generator stay in torch. For batches of ``KERNEL_BATCH`` plants and
more the modules use their vectorised torch form instead (measured: at B = 64 the kernels are faster; at B = 1024: the kernel's
scalar tanh and loops take 2.4 ms a critic step, torch 0.9 ms; at B = 1 the kernel saves the ~25
tensor operations' overhead); both forms are tested equal.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

KERNEL_BATCH = 128  # batches this large and larger use the modules' vectorised torch form


@njit(cache=True)
def critic_step(x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M, gamma_matrix, q, r, gamma, eta_v, dt):
    """Features a = tanh(Gamma [X; u]) (eq4.81), reward exp(-J) (eq3.19, eq3.192), the continuous TD
    error (eq3.20) with a_dot by a backward difference, V-hat = v^T a, and the concurrent-learning
    step v + dt eta_v (a(t - dt) delta + b + M v) (eq4.10). Returns (value, reward, delta, a, next_v)."""
    B, n = x.shape
    lc = v.shape[1]
    value, reward, delta = np.empty((B, 1)), np.empty((B, 1)), np.empty((B, 1))
    a_out, next_v = np.empty((B, lc)), np.empty((B, lc))
    X = np.empty(5 * n)
    for p in range(B):
        J = 0.0
        for k in range(n):
            X[k] = x[p, k] - x_d[p, k]
            X[n + k] = x_dot[p, k] - x_d_dot[p, k]
            X[2 * n + k] = x_d[p, k]
            X[3 * n + k] = x_d_dot[p, k]
            X[4 * n + k] = u[p, k]
            J += q[k] * abs(X[k]) + r[k] * abs(u[p, k])
        rew = math.exp(-J)
        td, val = rew, 0.0
        for i in range(lc):
            s = 0.0
            for c in range(5 * n):
                s += gamma_matrix[i, c] * X[c]
            ai = math.tanh(s)
            a_out[p, i] = ai
            ap = ai if is_init[p, 0] else a_prev[p, i]
            td += v[p, i] * ((ai - ap) / dt - gamma * ai)
            val += v[p, i] * ai
        for i in range(lc):
            mv = b[p, i]
            for j in range(lc):
                mv += M[p, i, j] * v[p, j]
            ap = a_out[p, i] if is_init[p, 0] else a_prev[p, i]
            next_v[p, i] = v[p, i] + dt * eta_v * (ap * td + mv)
        value[p, 0], reward[p, 0], delta[p, 0] = val, rew, td
    return value, reward, delta, a_out, next_v


@njit(cache=True)
def adaptor_step(a, v, du_dz, e, w, integral, action_columns, eta_w, dt):
    """v^T Lambda_j = eta_w (dV-hat/du)(du/dz_j) with dV-hat/du = (v * (1 - a^2))^T Gamma_u (eq4.13),
    w_j + dt v^T Lambda_j e (eq4.12) and the integral of eq4.14 + dt v^T Lambda_j |e|^2.
    Returns (v_lambda (B, l_z), next_w (B, l_z, n), next_integral (B, l_z))."""
    B, n, lz = du_dz.shape
    lc = v.shape[1]
    v_lambda, next_w, next_int = np.empty((B, lz)), np.empty((B, lz, n)), np.empty((B, lz))
    dV = np.empty(n)
    for p in range(B):
        ee = 0.0
        for k in range(n):
            ee += e[p, k] * e[p, k]
            s = 0.0
            for i in range(lc):
                s += v[p, i] * (1.0 - a[p, i] * a[p, i]) * action_columns[i, k]
            dV[k] = s
        for j in range(lz):
            s = 0.0
            for k in range(n):
                s += dV[k] * du_dz[p, k, j]
            vl = eta_w * s
            v_lambda[p, j] = vl
            for k in range(n):
                next_w[p, j, k] = w[p, j, k] + dt * vl * e[p, k]
            next_int[p, j] = integral[p, j] + dt * vl * ee
    return v_lambda, next_w, next_int


@njit(cache=True)
def held_generator_output(t, omega, c_hold, j_hold, z, z_hold, n_u):
    """Between refreshes: C = Gen(z_k) + dGen/dz(z_k) (z - z_k), u = C Phi(t) (eq16) and
    du/dz = Phi^T dGen/dz(z_k). Returns (C (B, n, 2 n_u + 1), u (B, n), du_dz (B, n, l_z))."""
    B, n, nc, lz = j_hold.shape
    C, u, du = np.empty((B, n, nc)), np.empty((B, n)), np.empty((B, n, lz))
    phi = np.empty(nc)
    for p in range(B):
        phi[0] = 0.5
        for h in range(1, n_u + 1):
            phase = h * omega[p, 0] * t[p, 0]
            phi[h] = math.cos(phase)
            phi[n_u + h] = math.sin(phase)
        for k in range(n):
            uk = 0.0
            for c in range(nc):
                s = c_hold[p, k, c]
                for l in range(lz):
                    s += j_hold[p, k, c, l] * (z[p, l] - z_hold[p, l])
                C[p, k, c] = s
                uk += s * phi[c]
            u[p, k] = uk
            for l in range(lz):
                s = 0.0
                for c in range(nc):
                    s += j_hold[p, k, c, l] * phi[c]
                du[p, k, l] = s
    return C, u, du


@njit(cache=True)
def latent_step(z_init, e, is_init, w, integral, e0, eq414, bound):
    """z from the adaptor state: eq4.14 (z_j = z_j(0) + w_j^T e - integral_j) or the gradient law
    (z_j(0) + w_j^T (e - e(0))), projected onto |z_j| <= bound (inf: none) with the integral
    re-anchored under eq4.14. Returns (z, integral, e(0))."""
    B, lz, n = w.shape
    z, integral_out, e0_out = np.empty((B, lz)), integral.copy(), np.empty((B, n))
    for p in range(B):
        for k in range(n):
            e0_out[p, k] = e[p, k] if is_init[p, 0] else e0[p, k]
        for j in range(lz):
            s = z_init[p, j]
            for k in range(n):
                s += w[p, j, k] * (e[p, k] if eq414 else e[p, k] - e0_out[p, k])
            if eq414:
                s -= integral[p, j]
            c = min(max(s, -bound), bound)
            if eq414:
                integral_out[p, j] += s - c
            z[p, j] = c
    return z, integral_out, e0_out
