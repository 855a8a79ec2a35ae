"""The direct approach's closed loop compiled (numba): one pass per plant.

:func:`direct_steps` runs control steps k0 .. k1 - 1 of a batch of plants (each plant's own compiled
dynamics, ``EulerLagrangePlant.compiled_accel``) under the direct Meta-RL controller or RISE alone: the same per-step equations, in the same order, as the module chain
``error -> LatentFromAdaptor -> AdaptiveCGANPolicy -> RISE -> CriticUpdate -> AdaptorUpdate`` on
the torch backend (metarl/loop/controllers.py, metarl/envs/backends.py), with the per-plant helpers
of :mod:`metarl.loop.fused.law_kernels`. Plants are independent, so each runs its k1 - k0 steps
in turn (``prange``: the batch is split over the cores) with its state in cache. The generator
is not evaluated here: steps k0 .. k1 - 1 lie between two refreshes (the driver,
:mod:`metarl.loop.fused.loop`, refreshes the held Gen(z_k), dGen/dz(z_k) with the torch generator).
The control law of one plant and step is :func:`direct_control`; :func:`control_step` applies it to
a batch whose plant is stepped elsewhere (the spine in MuJoCo, :mod:`metarl.loop.fused.spine`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from metarl.loop.fused.law_kernels import FAST, adaptor_plant, critic_features_plant, critic_td_plant, held_plant, latent_plant, tfs_phi

FRICTION_CODES = {"coulomb_viscous": 0, "tanh": 1, "stribeck": 2}

# columns of one log row (metarl.loop.fused.loop.log_layout): t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e, z, value, reward, delta, lambda_min


@njit(cache=True)
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else x)  # torch.sign: 0 at 0, NaN at NaN


@njit(cache=True)
def _coulomb(qd, fs, law, eps, ratio, vs):
    """The dry part of tau_f of metarl.envs.friction."""
    if law == 0:
        return fs * _sign(qd)
    if law == 1:
        return fs * math.tanh(qd / eps)
    bump = 1.0 + (ratio - 1.0) * math.exp(-((qd / vs) ** 2))
    return fs * bump * _sign(qd)


@njit(cache=True)
def plant_step(q, qd, u, d, pp, h, law, eps, ratio, vs, accel, tau, qdd):
    """One semi-implicit Euler step of M(q) q_ddot + h + tau_f + d = u (TorchBackend.step), in place:
    tau = u - tau_f(q_dot) - d with fs, fv the first 2 n entries of ``pp`` (the plant's kernel_params row),
    then the plant's ``accel`` (its compiled_accel) for q_ddot. ``tau``, ``qdd`` are (n,) scratch."""
    n = q.shape[0]
    for j in range(n):
        tau[j] = u[j] - (_coulomb(qd[j], pp[j], law, eps, ratio, vs) + pp[n + j] * qd[j]) - d[j]
    accel(q, qd, tau, pp, qdd)
    for j in range(n):
        qd[j] = qd[j] + h * qdd[j]
        q[j] = q[j] + h * qd[j]


@njit(cache=True, fastmath=FAST)
def replay_point(a, g, a_dot, r, gamma, residual, sign, b, M, phi):
    """Add (sign = 1) or remove (-1) one recorded point's terms of b and M (eq4.10; the
    ConcurrentLearningBuffer.sums of metarl/data/replay.py). ``phi`` is (l_c,) scratch."""
    lc = b.shape[0]
    pp = 0.0
    for i in range(lc):
        phi[i] = a_dot[i] - gamma * a[i]
        pp += phi[i] * phi[i]
    if residual:  # -phi_i delta_i / (1 + phi_i^T phi_i): b = -sum w phi r, M = -sum w phi phi^T
        wgt = sign / (1.0 + pp)
        for i in range(lc):
            wp = wgt * phi[i]
            b[i] -= wp * r
            for j in range(lc):
                M[i, j] -= wp * phi[j]
    else:  # eq4.10: b = sum g r, M = sum g phi^T
        for i in range(lc):
            gs = sign * g[i]
            b[i] += gs * r
            for j in range(lc):
                M[i, j] += gs * phi[j]


@njit(cache=True, fastmath=FAST)
def sym_lambda_min(A0, d, e):
    """The smallest eigenvalue of the symmetric matrix A0 (n, n): Householder reduction to tridiagonal
    form, then Sturm-sequence bisection to eps |A|. Both steps are backward stable, so the result is
    within a few n eps |A| of the true eigenvalue, as LAPACK's eigvalsh (tested); for l_c = 32 it
    takes a third of LAPACK's time here. ``d``, ``e`` are (n,) scratch."""
    n = A0.shape[0]
    if n == 1:
        return A0[0, 0]
    A, v, w = A0.copy(), np.zeros(n), np.zeros(n)  # fresh arrays: the compiler sees they do not overlap
    for k in range(n - 2):
        m = n - k - 1
        sigma = 0.0
        for i in range(k + 2, n):
            sigma += A[i, k] * A[i, k]
        x0 = A[k + 1, k]
        if sigma == 0.0:  # the column is tridiagonal already
            e[k] = x0
            continue
        norm = math.sqrt(sigma + x0 * x0)
        alpha = -norm if x0 >= 0 else norm
        for i in range(k + 1, n):
            v[i] = A[i, k]
        v[k + 1] -= alpha
        beta = 2.0 / (sigma + v[k + 1] * v[k + 1])
        sub, vs, ws = A[k + 1 :, k + 1 :], v[k + 1 :], w[k + 1 :]
        K = 0.0
        for i in range(m):  # w = beta A v - K v, K = beta / 2 v^T (beta A v): then H A H = A - v w^T - w v^T
            acc, row = 0.0, sub[i]
            for jj in range(m):
                acc += row[jj] * vs[jj]
            ws[i] = beta * acc
            K += vs[i] * ws[i]
        K *= 0.5 * beta
        for i in range(m):
            ws[i] -= K * vs[i]
        for i in range(m):
            vi, wi, row = vs[i], ws[i], sub[i]
            for jj in range(m):
                row[jj] -= vi * ws[jj] + wi * vs[jj]
        e[k] = alpha
    for k in range(n):
        d[k] = A[k, k]
    e[n - 2] = A[n - 1, n - 2]
    lo, hi = math.inf, -math.inf  # Gershgorin bounds of the tridiagonal matrix
    for i in range(n):
        r = (abs(e[i - 1]) if i > 0 else 0.0) + (abs(e[i]) if i < n - 1 else 0.0)
        lo, hi = min(lo, d[i] - r), max(hi, d[i] + r)
    scale = max(abs(lo), abs(hi))
    tiny = 1e-300 + 1e-30 * scale
    for _ in range(200):  # bisection on the count of eigenvalues below mid (Sturm sequence), to eps |A|
        mid = 0.5 * (lo + hi)
        if hi - lo <= 2.2e-16 * scale or mid <= lo or mid >= hi:
            break
        below, q = 0, d[0] - mid
        for i in range(n):
            if i > 0:
                q = d[i] - mid - e[i - 1] * e[i - 1] / q
            if q == 0.0:
                q = -tiny
            if q < 0.0:
                below += 1
        if below >= 1:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


@njit(cache=True, fastmath=FAST)
def gram(ra, held, Pi):
    """Pi = sum_i a_i a_i^T over the first ``held`` points (eq4.11), into ``Pi``."""
    lc = Pi.shape[0]
    Pi[:, :] = 0.0
    for s in range(held):  # the lower triangle, then mirrored
        for i in range(lc):
            ai, row = ra[s, i], Pi[i]
            for j in range(i + 1):
                row[j] += ai * ra[s, j]
    for i in range(lc):
        for j in range(i):
            Pi[j, i] = Pi[i, j]


@njit(cache=True)
def latent_at(k, ref, q, qd, l0, l1, z_init, w, integral, e0, eq414, bound):
    """z (B, l_z) at step k from the carried state, without changing it (what the generator is
    refreshed at)."""
    B, lz, n = w.shape
    z = np.empty((B, lz))
    e, e0_s, int_s = np.empty(n), np.empty(n), np.empty(lz)
    for p in range(B):
        for j in range(n):
            e[j] = l1[j] * (qd[p, j] - ref[k, 1, j]) + l0[j] * (q[p, j] - ref[k, 0, j])
        latent_plant(z_init[p], e, k == 0, w[p], integral[p], e0[p], eq414, bound, z[p], int_s, e0_s)
    return z


@njit(cache=True, fastmath=FAST, inline="always")
def direct_control(k, dt, q, qd, xd, xdd, phi, gains, state, scratch, act, log, r):
    """One control step of one plant (the module chain's order): the filtered error (eq18), z (eq4.14),
    the held generator output (eq16), RISE (eq17) into ``act``; with ``adaptive``, the critic, TD and
    replay (eq4.81, eq3.19, eq3.20, eq4.10, eq4.11) and the adaptor (eq4.12, eq4.13); ``has_ff`` =
    False: no feedforward (RISE alone). The carried ``state`` is updated in place; row ``r`` of ``log``
    gets the log entry (the layout of metarl.loop.fused.loop.log_layout; indexed, not viewed: a view per
    step would count references on an array the threads share). Returns whether ``act`` is finite."""
    (l0, l1, z_init, eq414, bound, kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual,
     cols, eta_w, has_ff, adaptive) = gains
    nup, u0p, vp, app, bp, Mp, wp, intp, e0p, chp, jhp, zhp, rap, rgp, radp, rrp, lam, count = state
    e, z, ff, ureg, C, du, X, a, nv, dV, vl, Pi, phi_r, sd, se = scratch
    n, lz, lc = q.shape[0], z.shape[0], a.shape[0]
    init = k == 0
    for j in range(n):  # eq18
        e[j] = l1[j] * (qd[j] - xdd[j]) + l0[j] * (q[j] - xd[j])
    if has_ff:
        latent_plant(z_init, e, init, wp, intp, e0p, eq414, bound, z, intp, e0p)  # eq4.14
        held_plant(phi, chp, jhp, z, zhp, C, ff, du)  # eq16, first-order hold
    else:
        ff[:] = 0.0
    finite = True
    for j in range(n):  # eq17, u_new = u - u(0)
        ureg[j] = -kp * e[j] - nup[j]
        uj = ff[j] + ureg[j] if has_ff else ureg[j]
        if zero_u0:
            if init:
                u0p[j] = uj
            act[j] = uj - u0p[j]
        else:
            act[j] = uj
        finite = finite and math.isfinite(act[j])
        nup[j] = nup[j] + ki * e[j]
        if kb != 0.0:
            nup[j] = nup[j] + kb * _sign(e[j])
    log[r, 0] = k * dt
    for j in range(n):
        log[r, 1 + j], log[r, 1 + n + j], log[r, 1 + 2 * n + j], log[r, 1 + 3 * n + j] = q[j], qd[j], xd[j], xdd[j]
        log[r, 1 + 4 * n + j], log[r, 1 + 5 * n + j], log[r, 1 + 6 * n + j], log[r, 1 + 7 * n + j] = act[j], ff[j], ureg[j], e[j]
    if not adaptive:
        for j in range(lz + 4):
            log[r, 1 + 8 * n + j] = 0.0
        return finite
    reward = critic_features_plant(q, qd, xd, xdd, act, gamma_t, q_w, r_w, X, a)  # eq4.81, eq3.19
    value, delta = critic_td_plant(a, app, init, vp, bp, Mp, reward, gamma, eta_v, dt, nv)  # eq3.20, eq4.10
    for j in range(lz):
        log[r, 1 + 8 * n + j] = z[j]
    c = 1 + 8 * n + lz
    log[r, c], log[r, c + 1], log[r, c + 2], log[r, c + 3] = value, reward, delta, lam[0]
    if p_size > 0 and k % rec_every == 0:  # record a point into the FIFO's slot (k / rec_every) mod p
        n_rec = k // rec_every
        slot, held = n_rec % p_size, min(n_rec + 1, p_size)
        if n_rec >= p_size and slot != 0:  # the oldest point leaves: its terms out (b, M updated, not re-summed)
            replay_point(rap[slot], rgp[slot], radp[slot], rrp[slot], gamma, residual, -1.0, bp, Mp, phi_r)
        for i in range(lc):
            ap = a[i] if init else app[i]
            rap[slot, i], rgp[slot, i], radp[slot, i] = a[i], ap, (a[i] - ap) / dt
        rrp[slot] = reward
        if slot == 0:  # once per turn of the FIFO, b and M re-summed from the points (no drift of the updates)
            bp[:] = 0.0
            Mp[:, :] = 0.0
            for s in range(held):
                replay_point(rap[s], rgp[s], radp[s], rrp[s], gamma, residual, 1.0, bp, Mp, phi_r)
        else:
            replay_point(rap[slot], rgp[slot], radp[slot], rrp[slot], gamma, residual, 1.0, bp, Mp, phi_r)
        count[0] = held
        if k % (rec_every * mon_every) == 0:  # eq4.11
            gram(rap, held, Pi)
            lam[0] = sym_lambda_min(Pi, sd, se)
    adaptor_plant(a, vp, du, e, wp, intp, cols, eta_w, dt, dV, vl, wp, intp)  # eq4.12, eq4.13
    for i in range(lc):
        vp[i] = nv[i]
        app[i] = a[i]
    return finite


@njit(cache=True)
def control_scratch(n, lz, lc, nc):
    """The scratch arrays of :func:`direct_control`."""
    return (np.empty(n), np.empty(lz), np.empty(n), np.empty(n), np.empty((n, nc)), np.empty((n, lz)), np.empty(5 * n), np.empty(lc),
            np.empty(lc), np.empty(n), np.empty(lz), np.empty((lc, lc)), np.empty(lc), np.empty(lc), np.empty(lc))


@njit(cache=True, fastmath=FAST)
def plant_steps(p, k0, k1, log_start, dt, h, substeps, ref, dist, load_step, pre, post, friction, accel, phis,
                l0, l1, z_init, eq414, bound, kp, ki, kb, zero_u0,
                gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive, max_pos, max_vel,
                q, qd, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0, c_hold, j_hold, z_hold,
                ra, rg, rad, rr, log, status):
    """Steps k0 .. k1 - 1 of plant ``p`` (see :func:`direct_steps`; ``phis`` (k1 - k0, n_c) the TFS kernel at those steps)."""
    n = q.shape[1]
    lz, lc, nc = w.shape[1], v.shape[1], c_hold.shape[2]
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    qp, qdp, pre_p, post_p, logp = q[p], qd[p], pre[p], post[p], log[p]
    gains = (l0, l1, z_init[p], eq414, bound, kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual,
             cols, eta_w, has_ff, adaptive)
    state = (nu[p], u0[p], v[p], a_prev[p], b[p], M[p], w[p], integral[p], e0[p], c_hold[p], j_hold[p], z_hold[p], ra[p], rg[p], rad[p], rr[p],
             lam[p], count[p])
    scratch = control_scratch(n, lz, lc, nc)
    act, xd, xdd, d, phi = np.empty(n), np.empty(n), np.empty(n), np.zeros(n), np.empty(nc)
    tau, qdd = np.empty(n), np.empty(n)
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        for j in range(n):
            xd[j], xdd[j] = ref[k, 0, j], ref[k, 1, j]
        for c in range(nc):
            phi[c] = phis[k - k0, c]
        finite = direct_control(k, dt, qp, qdp, xd, xdd, phi, gains, state, scratch, act, logp, k - log_start)
        loaded = load_step >= 0 and k >= load_step
        for s in range(substeps):
            if dist.shape[0] > 0:
                for j in range(n):
                    d[j] = dist[k * substeps + s, j]
            plant_step(qp, qdp, act, d, post_p if loaded else pre_p, h, law, eps, ratio, vs, accel, tau, qdd)
        for j in range(n):  # TrackingEnv.advance's check (NaN fails too)
            if not (abs(qp[j]) <= max_pos and abs(qdp[j]) <= max_vel):
                status[p, 0], status[p, 1] = k, 2 if finite else 1


@njit(cache=True, fastmath=FAST)
def step_phis(k0, k1, dt, omega, n_u, nc):
    """The TFS kernel Phi(t_k) (k1 - k0, n_c) of steps k0 .. k1 - 1."""
    phis = np.empty((k1 - k0, nc))
    for i in range(k1 - k0):
        tfs_phi((k0 + i) * dt, omega, n_u, phis[i])
    return phis


@njit(cache=True, parallel=True)
def direct_steps(k0, k1, log_start, dt, h, substeps, ref, dist, load_step, pre, post, friction, accel,
                 l0, l1, z_init, eq414, bound, omega, n_u, kp, ki, kb, zero_u0,
                 gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive, max_pos, max_vel,
                 q, qd, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0, c_hold, j_hold, z_hold,
                 ra, rg, rad, rr, log, status):
    """Steps k0 .. k1 - 1 of every plant (its compiled dynamics ``accel``, :func:`plant_step`) under the
    direct controller (``has_ff``, ``adaptive``) or RISE alone (neither), in place on the carried
    state; row k - log_start of ``log`` (B, L, W) gets step k's entry. A plant whose state leaves the
    box (or turns non-finite) stops with ``status[p]`` = (its step, 1 if the action was not finite
    else 2); 0 in ``status[p, 1]`` = running. The plants are split over the cores (:func:`direct_steps_serial`: one core)."""
    phis = step_phis(k0, k1, dt, omega, n_u, c_hold.shape[2])
    for p in prange(q.shape[0]):
        plant_steps(p, k0, k1, log_start, dt, h, substeps, ref, dist, load_step, pre, post, friction, accel, phis, l0, l1, z_init, eq414, bound,
                    kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive,
                    max_pos, max_vel, q, qd, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0, c_hold, j_hold, z_hold, ra, rg, rad, rr, log, status)


@njit(cache=True)
def direct_steps_serial(k0, k1, log_start, dt, h, substeps, ref, dist, load_step, pre, post, friction, accel,
                        l0, l1, z_init, eq414, bound, omega, n_u, kp, ki, kb, zero_u0,
                        gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive, max_pos, max_vel,
                        q, qd, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0, c_hold, j_hold, z_hold,
                        ra, rg, rad, rr, log, status):
    """:func:`direct_steps` on one core, for one plant: a parallel region's launch with a cfunc argument costs more than the steps."""
    phis = step_phis(k0, k1, dt, omega, n_u, c_hold.shape[2])
    for p in range(q.shape[0]):
        plant_steps(p, k0, k1, log_start, dt, h, substeps, ref, dist, load_step, pre, post, friction, accel, phis, l0, l1, z_init, eq414, bound,
                    kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive,
                    max_pos, max_vel, q, qd, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0, c_hold, j_hold, z_hold, ra, rg, rad, rr, log, status)


@njit(cache=True)
def control_step(k, dt, obs, ref, omega, n_u, l0, l1, z_init, eq414, bound, kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size,
                 rec_every, mon_every, residual, cols, eta_w, has_ff, adaptive, nu, u0, v, a_prev, b, M, lam, count, w, integral, e0,
                 c_hold, j_hold, z_hold, ra, rg, rad, rr, act, log, r):
    """Control step k of every plant of a batch whose plant is stepped elsewhere (the spine, in MuJoCo):
    ``obs`` (B, >= 2 n) holds q and q_dot first; the controls go to ``act`` (B, n), the log entries to
    row r of ``log`` (B, L, W). Returns the first plant whose control is not finite (-1: none)."""
    B, n = act.shape
    lz, lc, nc = w.shape[1], v.shape[1], c_hold.shape[2]
    scratch = control_scratch(n, lz, lc, nc)
    phi = np.empty(nc)
    tfs_phi(k * dt, omega, n_u, phi)
    xd, xdd = ref[k, 0].copy(), ref[k, 1].copy()
    bad = -1
    for p in range(B):
        gains = (l0, l1, z_init[p], eq414, bound, kp, ki, kb, zero_u0, gamma_t, q_w, r_w, gamma, eta_v, p_size, rec_every, mon_every, residual,
                 cols, eta_w, has_ff, adaptive)
        state = (nu[p], u0[p], v[p], a_prev[p], b[p], M[p], w[p], integral[p], e0[p], c_hold[p], j_hold[p], z_hold[p], ra[p], rg[p], rad[p], rr[p],
                 lam[p], count[p])
        q, qd = obs[p, :n].copy(), obs[p, n : 2 * n].copy()
        if not direct_control(k, dt, q, qd, xd, xdd, phi, gains, state, scratch, act[p], log[p], r) and bad < 0:
            bad = p
    return bad
