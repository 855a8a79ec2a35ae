"""The direct approach's laws per plant (numba), for the fused closed loop
(:mod:`metarl.loop.fused.feedforward_kernel`): the compiled counterparts of
:class:`~metarl.modules.meta_rl.LatentFromAdaptor`, :class:`~metarl.modules.meta_rl.CriticUpdate`,
:class:`~metarl.modules.meta_rl.AdaptorUpdate` and the held output of
:class:`~metarl.modules.cgan_policy.AdaptiveCGANPolicy`: one pass per plant in float64, the equations' order of
operations (the fused loop is tested equal to the module chain).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

# Only "nsz" of numba's fastmath flags: IEEE NaN and infinity semantics kept (the divergence checks rely on them), and
# no
# freedom to reorder a sum. With "contract" a fused multiply-add was formed where LLVM inlined one kernel's helper into
# another, so the numbers depended on the order numba compiled the kernels in (8 plants x 3 s of rise after indirect and
# direct: 167,137 of 360,000 logged values differed at 1e-13); with "reassoc" the code numba compiles in a process and
# the code it loads from its cache differed (direct_paper's J_p at 1e-11 between a first and a second run: the sweep
# tests compare them exactly). Loops that must vectorise are written so that their sums need no reordering (the
# generator kernel runs over a layer's outputs, metarl.loop.fused.generator_kernel).
FAST = {"nsz"}


@njit(cache=True, fastmath=FAST)
def fast_tanh(x):
    """tanh(x) = sign(x) (1 - e) / (1 + e), e = exp(-2|x|): a third faster than libm's tanh here;
    equal to it within 4e-16 absolute (tested); for |x| < 1e-8 its relative error grows, its absolute error does not."""
    e = math.exp(-2.0 * abs(x))
    t = (1.0 - e) / (1.0 + e)
    return t if x >= 0 else -t


# --- one plant: the fused closed loop's (metarl/loop/fused) ------------------------------------------------------


class LatentOut(NamedTuple):
    """Where :func:`latent_plant` writes: the state's own arrays (in place) or scratch."""

    z: np.ndarray
    """(l_z,) z"""
    integral: np.ndarray
    """(l_z,) eq4.14's integral, re-anchored"""
    e0: np.ndarray
    """(n,) e(0)"""


@njit(cache=True, fastmath=FAST, inline="always")
def critic_features_plant(seen, ref, u, gamma_t, q, r, X, a):
    """One plant at its state ``seen`` (q, q_dot), its reference ``ref`` (x_d, x_d_dot) and control ``u``: X = [x-tilde,
    x-tilde_dot, x_d, x_d_dot, u], a = tanh(Gamma X) (eq4.81, ``gamma_t`` = Gamma^T, (5 n, l_c)) written into ``a``;
    returns the reward exp(-J), J = Q|x-tilde|_1 + R|u|_1 (eq3.19, eq3.192; ``q``, ``r`` the weights)."""
    x, x_dot, x_d, x_d_dot = seen.q, seen.qd, ref.xd, ref.xd_dot
    n, lc = x.shape[0], a.shape[0]
    J = 0.0
    for k in range(n):
        X[k] = x[k] - x_d[k]
        X[n + k] = x_dot[k] - x_d_dot[k]
        X[2 * n + k] = x_d[k]
        X[3 * n + k] = x_d_dot[k]
        X[4 * n + k] = u[k]
        J += q[k] * abs(X[k]) + r[k] * abs(u[k])
    for i in range(lc):
        a[i] = 0.0
    for c in range(5 * n):
        xc = X[c]
        for i in range(lc):
            a[i] += gamma_t[c, i] * xc
    for i in range(lc):
        a[i] = fast_tanh(a[i])
    return math.exp(-J)


@njit(cache=True, fastmath=FAST, inline="always")
def critic_td_plant(a, init, reward, dt, gamma, eta_v, st, next_v):
    """One plant: the continuous TD error delta = r + (a_dot - gamma a)^T v (eq3.20, a_dot by a backward
    difference), V-hat = v^T a, and next_v = v + dt eta_v (a(t - dt) delta + b + M v) (eq4.10); v, a(t - dt), b, M
    from the plant's state ``st`` (views). Returns (value, delta)."""
    a_prev, v, b, M = st.a_prev, st.v, st.b, st.M
    lc = a.shape[0]
    td, val = reward, 0.0
    for i in range(lc):
        ap = a[i] if init else a_prev[i]
        td += v[i] * ((a[i] - ap) / dt - gamma * a[i])
        val += v[i] * a[i]
    for i in range(lc):
        mv = b[i]
        for j in range(lc):
            mv += M[i, j] * v[j]
        ap = a[i] if init else a_prev[i]
        next_v[i] = v[i] + dt * eta_v * (ap * td + mv)
    return val, td


@njit(cache=True, fastmath=FAST, inline="always")
def adaptor_plant(a, du_dz, e, dt, action_columns, eta_w, st, work):
    """One plant: v^T Lambda_j = eta_w (dV-hat/du)(du/dz_j) with dV-hat/du = (v * (1 - a^2))^T Gamma_u
    (eq4.13; ``action_columns`` = Gamma_u), w_j + dt v^T Lambda_j e (eq4.12) and the integral of eq4.14
    + dt v^T Lambda_j |e|^2, in place on the plant's state ``st`` (views: v read, w and the integral updated
    element-wise). ``work.dV`` (n,) is scratch, ``work.v_lambda`` (l_z,) gets v^T Lambda."""
    v, w, integral, next_w, next_int = st.v, st.w, st.integral, st.w, st.integral
    dV, v_lambda = work.dV, work.v_lambda
    n, lz = du_dz.shape
    lc = v.shape[0]
    ee = 0.0
    for k in range(n):
        ee += e[k] * e[k]
        s = 0.0
        for i in range(lc):
            s += v[i] * (1.0 - a[i] * a[i]) * action_columns[i, k]
        dV[k] = s
    for j in range(lz):
        s = 0.0
        for k in range(n):
            s += dV[k] * du_dz[k, j]
        vl = eta_w * s
        v_lambda[j] = vl
        for k in range(n):
            next_w[j, k] = w[j, k] + dt * vl * e[k]
        next_int[j] = integral[j] + dt * vl * ee


@njit(cache=True, fastmath=FAST)
def tfs_phi(t, omega, n_u, phi):
    """Phi(t) = [1/2, cos(h omega t), sin(h omega t)] for h = 1..n_u (eq16's TFS kernel) into ``phi``."""
    phi[0] = 0.5
    for h in range(1, n_u + 1):
        phase = h * omega * t
        phi[h] = math.cos(phase)
        phi[n_u + h] = math.sin(phase)


@njit(cache=True, fastmath=FAST)
def held_plant(phi, c_hold, j_hold, z, z_hold, C, u, du):
    """One plant between generator refreshes: C = Gen(z_k) + dGen/dz(z_k) (z - z_k), u = C Phi (eq16)
    and du/dz = Phi^T dGen/dz(z_k), written into C (n, n_c), u (n,), du (n, l_z)."""
    n, nc, lz = j_hold.shape
    for k in range(n):
        uk = 0.0
        for c in range(nc):
            s = c_hold[k, c]
            for l in range(lz):
                s += j_hold[k, c, l] * (z[l] - z_hold[l])
            C[k, c] = s
            uk += s * phi[c]
        u[k] = uk
        for l in range(lz):
            s = 0.0
            for c in range(nc):
                s += j_hold[k, c, l] * phi[c]
            du[k, l] = s


@njit(cache=True, fastmath=FAST, inline="always")
def latent_plant(z_init, e, init, eq414, bound, st, out):
    """One plant: z from the adaptor state (w, the integral and e(0) of the plant's state ``st``, views), eq4.14
    (z_j = z_j(0) + w_j^T e - integral_j) or the gradient law (z_j(0) + w_j^T (e - e(0))) as ``eq414`` says,
    projected onto |z_j| <= ``bound`` (inf: none) with the integral re-anchored under eq4.14, into ``out`` (a
    :class:`LatentOut`: the state's own arrays or scratch)."""
    w, integral, e0, z, integral_out, e0_out = st.w, st.integral, st.e0, out.z, out.integral, out.e0
    lz, n = w.shape
    for k in range(n):
        e0_out[k] = e[k] if init else e0[k]
    for j in range(lz):
        s = z_init[j]
        for k in range(n):
            s += w[j, k] * (e[k] if eq414 else e[k] - e0_out[k])
        if eq414:
            s -= integral[j]
        c = min(max(s, -bound), bound)
        integral_out[j] = integral[j] + (s - c) if (eq414 and c != s) else integral[j]  # re-anchored only when clipped
        z[j] = c
