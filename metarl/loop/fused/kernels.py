"""The direct approach's closed loop compiled (numba): one pass per plant.

:func:`direct_paper_steps` runs control steps k0 .. k1 - 1 of a batch of plants (each plant's own compiled
dynamics, ``EulerLagrangePlant.compiled_accel``) under the direct Meta-RL controller or RISE alone: the same per-step equations, in the same order, as the module chain
``error -> LatentFromAdaptor -> AdaptiveCGANPolicy -> RISE -> CriticUpdate -> AdaptorUpdate`` on
the torch backend (metarl/loop/controllers.py, metarl/envs/backends.py), with the per-plant helpers
of :mod:`metarl.loop.fused.law_kernels`. Plants are independent, so each runs its k1 - k0 steps
in turn (``prange``: the batch is split over the cores) with its state in cache. The held
generator output Gen(z_k), dGen/dz(z_k) is refreshed either inside the kernel, with the compiled
generator (:mod:`metarl.loop.fused.generator_kernel`; for a few plants, where the torch generator's
dispatch would cost more than the steps), or by the driver between calls (:mod:`metarl.loop.fused.loop`).
The arguments are named records: :class:`PlantTables`, :class:`ControlGains`, :class:`DirectPaperState`.
The control law of one plant and step is :func:`direct_paper_control`; :func:`control_step` applies it to
a batch whose plant is stepped elsewhere (the spine in MuJoCo, :mod:`metarl.loop.fused.spine`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.envs.compiled_step import _sign, plant_step
from metarl.loop.fused.generator_kernel import generator_plant, generator_scratch
from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.law_kernels import FAST, adaptor_plant, critic_features_plant, critic_td_plant, held_plant, latent_plant, tfs_phi



class PlantTables(NamedTuple):
    """What the kernels take from the env: its time steps, tables and bounds (TrackingEnv.kernel_tables)."""

    dt: float
    """the control period"""
    h: float
    """the integration step (dt / substeps)"""
    substeps: int
    """integration steps per control period"""
    ref: np.ndarray
    """(T + 1, 3, n) x_d and its first two derivatives per step, shared by the plants ((0, 3, n): one reference per plant)"""
    coeffs: np.ndarray
    """(B, n, K) each plant's reference coefficients (one reference per plant; (0, n, 1) when shared)"""
    phi: np.ndarray
    """(T + 1, 3, K) the TFS kernel and its first two derivatives per step (one reference per plant; (0, 3, 1) when shared)"""
    dist: np.ndarray
    """((T + 1) substeps, n) the disturbance per integration step ((0, n): none)"""
    load_step: int
    """the payload's step (-1: none)"""
    pre: np.ndarray
    """(B, P) the plants' kernel_params before the payload"""
    post: np.ndarray
    """(B, P) after it"""
    friction: np.ndarray
    """(law code of FRICTION_CODES, eps, Stribeck ratio, Stribeck velocity)"""
    max_pos: float
    """|q| bound of the divergence check"""
    max_vel: float
    """|q_dot| bound"""


class SharedReference(NamedTuple):
    """The reference part of :class:`PlantTables` alone, for a loop whose plant is stepped elsewhere (the spine): one table for every plant."""

    ref: np.ndarray
    """(T + 1, 3, n) x_d and its first two derivatives per step"""
    coeffs: np.ndarray
    """(0, n, 1): no per-plant coefficients"""
    phi: np.ndarray
    """(0, 3, 1)"""


class ControlGains(NamedTuple):
    """The controller's constants in :func:`direct_paper_control`'s terms (metarl.loop.fused.loop.ControllerConstants builds them)."""

    l0: np.ndarray
    """the filtered error's lambda0 (n,)"""
    l1: np.ndarray
    """its lambda1 (n,)"""
    z_init: np.ndarray
    """z(0) per plant (B, l_z)"""
    eq414: bool
    """the z law is eq4.14 (else the gradient law)"""
    bound: float
    """|z_j| bound (inf: none)"""
    omega: float
    """the reference's base frequency"""
    n_u: int
    """the control's harmonics (0: no feedforward)"""
    kp: float
    """RISE's k + 1"""
    ki: float
    """RISE's dt alpha (k + 1)"""
    kb: float
    """RISE's dt beta"""
    zero_u0: bool
    """RISE subtracts u(0)"""
    gamma_t: np.ndarray
    """the critic's Gamma^T"""
    q_w: np.ndarray
    """the reward's Q"""
    r_w: np.ndarray
    """the reward's R"""
    gamma: float
    """the critic's discount rate"""
    eta_v: float
    """the critic's learning rate"""
    p_size: int
    """replay points (0: none)"""
    rec_every: int
    """steps between recorded points"""
    mon_every: int
    """records between lambda_min(Pi) updates"""
    residual: bool
    """the replay's residual gradient (else eq4.10's)"""
    cols: np.ndarray
    """the adaptor's action columns Gamma_u"""
    eta_w: float
    """the adaptor's rate"""
    has_ff: bool
    """a feedforward from the held generator (False: RISE alone)"""
    adaptive: bool
    """the critic, replay and adaptor run"""
    nn_features: bool = False
    """the RISE-NN baseline's feedforward W^T phi(x_d), its weights in the state"""
    nn_v: np.ndarray = np.zeros((1, 1))
    """its fixed input weights V (1 + 3 n, H - 1)"""
    nn_scale: np.ndarray = np.zeros(1)
    """the desired state's scale (3 n,): 1, 1 / omega, 1 / omega^2"""
    nn_rate: float = 0.0
    """Gamma_w of the output-weight law"""
    nn_leak: float = 0.0
    """kappa of its e-modification"""
    nn_bound: float = 0.0
    """W_max of its projection (0: none)"""
    beta_rate: float = 0.0
    """gamma_beta of RISE's adaptive beta (0: beta fixed)"""
    beta_col: int = -1
    """the log's column of beta-hat (-1: not logged)"""
    table_ff: bool = False
    """the feedforward is the caller's table (the oracle's inverse dynamics)"""


class DirectPaperState(NamedTuple):
    """The carried state of the compiled direct controller (per plant, leading axis B)."""

    nu: np.ndarray
    """RISE's integral"""
    u0: np.ndarray
    """RISE's u(0)"""
    v: np.ndarray
    """the critic's weights"""
    a_prev: np.ndarray
    """the critic features at the previous step"""
    b: np.ndarray
    """the replay's sum of targets"""
    M: np.ndarray
    """the replay's excitation sum"""
    lam: np.ndarray
    """lambda_min of the replay's Pi"""
    count: np.ndarray
    """points the replay holds"""
    w: np.ndarray
    """the adaptor's weights"""
    integral: np.ndarray
    """eq4.14's integral"""
    e0: np.ndarray
    """e(0)"""
    c_hold: np.ndarray
    """Gen(z) held since the last refresh"""
    j_hold: np.ndarray
    """dGen/dz held since the last refresh"""
    z_hold: np.ndarray
    """z at the last refresh"""
    ra: np.ndarray
    """replay: features"""
    rg: np.ndarray
    """replay: gradients"""
    rad: np.ndarray
    """replay: feature derivatives"""
    rr: np.ndarray
    """replay: rewards"""
    W: np.ndarray
    """the RISE-NN baseline's output weights (H, n)"""
    beta: np.ndarray
    """RISE's adaptive beta-hat (1,)"""

# columns of one log row (metarl.loop.fused.loop.log_layout): t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e, z, value, reward, delta, lambda_min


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


@njit(cache=True, fastmath=FAST, inline="always")
def reference_at(plant, p, k, xd, xdd, xddd):
    """x_d, x_d_dot and x_d_ddot of plant p at step k into ``xd``, ``xdd``, ``xddd``: the shared table's row, or the
    plant's coefficients times the TFS kernel's (TrackingEnv._observation's einsum)."""
    n = xd.shape[0]
    if plant.ref.shape[0] > 0:
        for j in range(n):
            xd[j], xdd[j], xddd[j] = plant.ref[k, 0, j], plant.ref[k, 1, j], plant.ref[k, 2, j]
        return
    K = plant.phi.shape[2]
    for j in range(n):
        a, b, c2 = 0.0, 0.0, 0.0
        for c in range(K):
            a += plant.coeffs[p, j, c] * plant.phi[k, 0, c]
            b += plant.coeffs[p, j, c] * plant.phi[k, 1, c]
            c2 += plant.coeffs[p, j, c] * plant.phi[k, 2, c]
        xd[j], xdd[j], xddd[j] = a, b, c2


@njit(cache=True, fastmath=FAST)
def latent_plant_at(k, plant, q, qd, ctl, st, p, z, e, int_s, e0_s, xd, xdd, xddd):
    """z (l_z,) of plant p at step k from the carried state, without changing it (what the generator is
    refreshed at), into ``z``; ``e``, ``int_s``, ``e0_s``, ``xd``, ``xdd``, ``xddd`` are scratch."""
    n = q.shape[0]
    reference_at(plant, p, k, xd, xdd, xddd)
    for j in range(n):
        e[j] = ctl.l1[j] * (qd[j] - xdd[j]) + ctl.l0[j] * (q[j] - xd[j])
    latent_plant(ctl.z_init[p], e, k == 0, st.w[p], st.integral[p], st.e0[p], ctl.eq414, ctl.bound, z, int_s, e0_s)


@njit(cache=True)
def latent_at(k, plant, q, qd, ctl, st):
    """z (B, l_z) at step k of every plant (:func:`latent_plant_at`) at the (q, q_dot) its controller sees."""
    B, lz, n = st.w.shape
    z = np.empty((B, lz))
    e, e0_s, int_s, xd, xdd, xddd = np.empty(n), np.empty(n), np.empty(lz), np.empty(n), np.empty(n), np.empty(n)
    for p in range(B):
        latent_plant_at(k, plant, q[p], qd[p], ctl, st, p, z[p], e, int_s, e0_s, xd, xdd, xddd)
    return z


@njit(cache=True)
def refresh_scratch(gen, n, lz, n_out):
    """The scratch arrays of :func:`refresh_plant`."""
    return (np.empty(n), np.empty(lz), np.empty(lz), np.empty(n), np.empty(gen.dims[0], np.float32), np.empty(n_out), np.empty((n_out, lz)),
            generator_scratch(gen, lz), np.empty(n), np.empty(n), np.empty(n))


@njit(cache=True, fastmath=FAST)
def refresh_plant(k, plant, q, qd, ctl, st, p, gen, label, work):
    """AdaptiveCGANPolicy's refresh of plant p at step k in the kernel: z_k, then Gen(z_k) and dGen/dz(z_k) of
    the generator's input [z_k, label] (float32, as CGAN.generator_input) held in the state."""
    e, z, int_s, e0_s, h0, out, jac, gen_scratch, xd, xdd, xddd = work
    latent_plant_at(k, plant, q, qd, ctl, st, p, z, e, int_s, e0_s, xd, xdd, xddd)
    hold_generator_at(z, p, gen, label, st, h0, out, jac, gen_scratch)


@njit(cache=True, fastmath=FAST)
def hold_generator_at(z, p, gen, label, st, h0, out, jac, gen_scratch):
    """Gen(z) and dGen/dz(z) of plant p's generator input [z, label] (float32, as CGAN.generator_input) held in ``st``
    (c_hold, j_hold, z_hold); ``h0``, ``out``, ``jac``, ``gen_scratch`` are scratch."""
    lz, nc = z.shape[0], st.c_hold.shape[2]
    for j in range(lz):
        h0[j] = np.float32(z[j])
        st.z_hold[p, j] = z[j]
    for c in range(label.shape[1]):
        h0[lz + c] = label[p, c]
    generator_plant(h0, lz, gen, out, jac, gen_scratch)
    for o in range(out.shape[0]):
        st.c_hold[p, o // nc, o % nc] = out[o]
        for j in range(lz):
            st.j_hold[p, o // nc, o % nc, j] = jac[o, j]


@njit(cache=True, fastmath=FAST, inline="always")
def rise_and_log(k, dt, q, qd, xd, xdd, e, ff, has_ff, kp, ki, kb, zero_u0, nup, u0p, act, ureg, log, r):
    """RISE (eq17, u_new = u - u(0)) on the filtered error ``e`` plus the feedforward ``ff`` (``has_ff``) into
    ``act``, its integral ``nup`` advanced; the log columns t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e of row
    ``r``. Returns whether ``act`` is finite."""
    n = q.shape[0]
    init = k == 0
    finite = True
    for j in range(n):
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
    return finite


@njit(cache=True, fastmath=FAST, inline="always")
def advance_plant(k, plant, qp, qdp, act, finite, pre_p, post_p, law, eps, ratio, vs, accel, d, tau, qdd, status, p):
    """Plant p over control period k under ``act`` (the payload's constants from its step on, the disturbance
    per integration step), then TrackingEnv.advance's check: a state out of the box (or NaN) stops the plant
    with ``status[p]`` = (k, 1 if ``act`` was not finite else 2)."""
    n = qp.shape[0]
    dist = plant.dist
    loaded = plant.load_step >= 0 and k >= plant.load_step
    for s in range(plant.substeps):
        if dist.shape[0] > 0:
            for j in range(n):
                d[j] = dist[k * plant.substeps + s, j]
        plant_step(qp, qdp, act, d, post_p if loaded else pre_p, plant.h, law, eps, ratio, vs, accel, tau, qdd)
    for j in range(n):
        if not (abs(qp[j]) <= plant.max_pos and abs(qdp[j]) <= plant.max_vel):
            status[p, 0], status[p, 1] = k, 2 if finite else 1


@njit(cache=True, fastmath=FAST, inline="always")
def direct_paper_control(k, dt, q, qd, xd, xdd, phi, gains, state, scratch, act, log, r, ext_ff, kb_now):
    """One control step of one plant (the module chain's order): the filtered error (eq18), z (eq4.14),
    the held generator output (eq16), RISE (eq17) into ``act``; with ``adaptive``, the critic, TD and
    replay (eq4.81, eq3.19, eq3.20, eq4.10, eq4.11) and the adaptor (eq4.12, eq4.13); ``has_ff`` =
    False: no feedforward from the generator: RISE alone, or (``ext_ff``) the caller's in scratch's u_ff (the
    baseline's, the oracle's). RISE's beta term is ``kb_now`` (dt beta, beta-hat when it adapts). The carried ``state`` is updated in place; row ``r`` of ``log``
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
    elif not ext_ff:
        ff[:] = 0.0
    finite = rise_and_log(k, dt, q, qd, xd, xdd, e, ff, has_ff or ext_ff, kp, ki, kb_now, zero_u0, nup, u0p, act, ureg, log, r)
    if not adaptive:  # RISE alone (z 0) or a fixed z (the cgan_* controllers)
        for j in range(lz):
            log[r, 1 + 8 * n + j] = z[j] if has_ff else 0.0
        for j in range(4):
            log[r, 1 + 8 * n + lz + j] = 0.0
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
    """The scratch arrays of :func:`direct_paper_control`."""
    return (np.empty(n), np.empty(lz), np.empty(n), np.empty(n), np.empty((n, nc)), np.empty((n, lz)), np.empty(5 * n), np.empty(lc),
            np.empty(lc), np.empty(n), np.empty(lz), np.empty((lc, lc)), np.empty(lc), np.empty(lc), np.empty(lc))


@njit(cache=True, inline="always")
def plant_gains(ctl, p):
    """The constants of :func:`direct_paper_control` for plant p (its z(0))."""
    return (ctl.l0, ctl.l1, ctl.z_init[p], ctl.eq414, ctl.bound, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, ctl.gamma_t, ctl.q_w, ctl.r_w, ctl.gamma,
            ctl.eta_v, ctl.p_size, ctl.rec_every, ctl.mon_every, ctl.residual, ctl.cols, ctl.eta_w, ctl.has_ff, ctl.adaptive)


@njit(cache=True, inline="always")
def plant_state(st, p):
    """The carried state of :func:`direct_paper_control` for plant p (views)."""
    return (st.nu[p], st.u0[p], st.v[p], st.a_prev[p], st.b[p], st.M[p], st.w[p], st.integral[p], st.e0[p], st.c_hold[p], st.j_hold[p],
            st.z_hold[p], st.ra[p], st.rg[p], st.rad[p], st.rr[p], st.lam[p], st.count[p])


@njit(cache=True, fastmath=FAST, inline="always")
def nn_output(ctl, xd, xdd, xddd, W, s_in, feats, u):
    """The baseline's u_nn = W^T phi(x_d) (NNFeedforward.forward): phi = [1, tanh(V^T [1, s])], s = the scaled desired
    state, into ``u``; the features stay in ``feats`` for the weights' update."""
    n = xd.shape[0]
    s_in[0] = 1.0
    for j in range(n):
        s_in[1 + j] = xd[j] * ctl.nn_scale[j]
        s_in[1 + n + j] = xdd[j] * ctl.nn_scale[n + j]
        s_in[1 + 2 * n + j] = xddd[j] * ctl.nn_scale[2 * n + j]
    V = ctl.nn_v
    feats[0] = 1.0
    for h in range(V.shape[1]):
        acc = 0.0
        for i in range(V.shape[0]):
            acc += s_in[i] * V[i, h]
        feats[1 + h] = math.tanh(acc)
    for j in range(n):
        acc = 0.0
        for h in range(feats.shape[0]):
            acc += feats[h] * W[h, j]
        u[j] = acc


@njit(cache=True, fastmath=FAST, inline="always")
def nn_update(ctl, feats, e, W, dt):
    """The output-weight law W -= dt Gamma_w (phi e^T + kappa |e| W), then the projection |W_j| <= W_max."""
    n, H = e.shape[0], feats.shape[0]
    ne = 0.0
    for j in range(n):
        ne += e[j] * e[j]
    ne = math.sqrt(ne)
    step = dt * ctl.nn_rate
    for h in range(H):
        for j in range(n):
            W[h, j] = W[h, j] - step * (feats[h] * e[j] + ctl.nn_leak * ne * W[h, j])
    if ctl.nn_bound > 0:
        for j in range(n):
            norm = 0.0
            for h in range(H):
                norm += W[h, j] * W[h, j]
            scale = ctl.nn_bound / max(math.sqrt(norm), ctl.nn_bound)
            for h in range(H):
                W[h, j] = W[h, j] * scale


@njit(cache=True, fastmath=FAST)
def plant_steps(p, k0, k1, log_start, plant, accel, ctl, gen, label, refresh_every, q, qd, st, io, ff_table, phis, log, status):
    """Steps k0 .. k1 - 1 of plant ``p`` (see :func:`direct_paper_steps`; ``phis`` (k1 - k0, n_c) the TFS kernel at those steps;
    ``ff_table`` (B, L, n) the feedforward of rows k - log_start under ``table_ff``)."""
    n = q.shape[1]
    lz, lc, nc = st.w.shape[1], st.v.shape[1], st.c_hold.shape[2]
    friction = plant.friction
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    qp, qdp, pre_p, post_p, logp = q[p], qd[p], plant.pre[p], plant.post[p], log[p]
    qs, qds = seen_state(io, p, qp, qdp)
    gains, state = plant_gains(ctl, p), plant_state(st, p)
    scratch = control_scratch(n, lz, lc, nc)
    work = refresh_scratch(gen, n, lz, n * nc)
    act, applied, xd, xdd, xddd, d, phi = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.zeros(n), np.empty(nc)
    tau, qdd = np.empty(n), np.empty(n)
    nn, ext = ctl.nn_features, ctl.nn_features or ctl.table_ff
    e_s, ff_s = scratch[0], scratch[2]  # the step's filtered error and feedforward (direct_paper_control's scratch)
    Wp, betap = st.W[p], st.beta[p]
    s_in, feats = np.empty(ctl.nn_v.shape[0]), np.empty(ctl.nn_v.shape[1] + 1)
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        if refresh_every > 0 and k % refresh_every == 0:
            refresh_plant(k, plant, qs, qds, ctl, st, p, gen, label, work)
        reference_at(plant, p, k, xd, xdd, xddd)
        for c in range(nc):
            phi[c] = phis[k - k0, c]
        r = k - log_start
        if nn:
            nn_output(ctl, xd, xdd, xddd, Wp, s_in, feats, ff_s)
        elif ctl.table_ff:
            for j in range(n):
                ff_s[j] = ff_table[p, r, j]
        kb_now = plant.dt * betap[0] if ctl.beta_rate > 0 else ctl.kb
        finite = direct_paper_control(k, plant.dt, qs, qds, xd, xdd, phi, gains, state, scratch, act, logp, r, ext, kb_now)
        if nn:
            nn_update(ctl, feats, e_s, Wp, plant.dt)
        if ctl.beta_rate > 0:  # beta_hat_dot = gamma_beta |e|_1, after RISE used beta_hat(t)
            if ctl.beta_col >= 0:
                logp[r, ctl.beta_col] = betap[0]
            acc = 0.0
            for j in range(n):
                acc += abs(e_s[j])
            betap[0] = betap[0] + plant.dt * ctl.beta_rate * acc
        if io.true_col >= 0:
            for j in range(n):
                logp[r, io.true_col + j] = qp[j]
        actuate(io, p, k, act, applied)
        advance_plant(k, plant, qp, qdp, applied, finite, pre_p, post_p, law, eps, ratio, vs, accel, d, tau, qdd, status, p)
        sense(io, p, k - k0, qp, qdp)


@njit(cache=True, fastmath=FAST)
def step_phis(k0, k1, dt, omega, n_u, nc):
    """The TFS kernel Phi(t_k) (k1 - k0, n_c) of steps k0 .. k1 - 1."""
    phis = np.empty((k1 - k0, nc))
    for i in range(k1 - k0):
        tfs_phi((k0 + i) * dt, omega, n_u, phis[i])
    return phis


@njit(cache=True, parallel=True)
def direct_paper_steps(k0, k1, log_start, plant, accel, ctl, gen, label, refresh_every, q, qd, st, io, ff_table, log, status):
    """Steps k0 .. k1 - 1 of every plant (its tables ``plant``, a :class:`PlantTables`, and compiled dynamics
    ``accel``, :func:`plant_step`) under the direct controller (``ctl``, a :class:`ControlGains`: ``has_ff``,
    ``adaptive``) or RISE alone (neither), in place on q, q_dot and the carried state ``st`` (a :class:`DirectPaperState`), the
    sensor and the actuator between them (``io``, a metarl.loop.fused.instruments.Instruments, its state in place too);
    row k - log_start of ``log`` (B, L, W) gets step k's entry. With ``refresh_every`` > 0 the held generator
    output is refreshed here at every multiple of it (the generator ``gen``, a PackedGenerator, on [z_k,
    ``label``]); with 0 it is the caller's (k0 .. k1 - 1 then lie between two refreshes). A plant whose
    state leaves the box (or turns non-finite) stops with ``status[p]`` = (its step, 1 if the action was not
    finite else 2); 0 in ``status[p, 1]`` = running. The plants are split over the cores
    (:func:`direct_paper_steps_serial`: one core)."""
    phis = step_phis(k0, k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in prange(q.shape[0]):
        plant_steps(p, k0, k1, log_start, plant, accel, ctl, gen, label, refresh_every, q, qd, st, io, ff_table, phis, log, status)


@njit(cache=True)
def direct_paper_steps_serial(k0, k1, log_start, plant, accel, ctl, gen, label, refresh_every, q, qd, st, io, ff_table, log, status):
    """:func:`direct_paper_steps` on one core, for one plant: a parallel region's launch with a cfunc argument costs more than the steps."""
    phis = step_phis(k0, k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in range(q.shape[0]):
        plant_steps(p, k0, k1, log_start, plant, accel, ctl, gen, label, refresh_every, q, qd, st, io, ff_table, phis, log, status)


@njit(cache=True)
def control_step(k, dt, obs, ref, ctl, st, act, log, r):
    """Control step k of every plant of a batch whose plant is stepped elsewhere (the spine, in MuJoCo):
    ``obs`` (B, >= 2 n) holds q and q_dot first; the controls go to ``act`` (B, n), the log entries to
    row r of ``log`` (B, L, W). Returns the first plant whose control is not finite (-1: none)."""
    B, n = act.shape
    lz, lc, nc = st.w.shape[1], st.v.shape[1], st.c_hold.shape[2]
    scratch = control_scratch(n, lz, lc, nc)
    phi = np.empty(nc)
    tfs_phi(k * dt, ctl.omega, ctl.n_u, phi)
    xd, xdd = ref[k, 0].copy(), ref[k, 1].copy()
    bad = -1
    for p in range(B):
        q, qd = obs[p, :n].copy(), obs[p, n : 2 * n].copy()
        if not direct_paper_control(k, dt, q, qd, xd, xdd, phi, plant_gains(ctl, p), plant_state(st, p), scratch, act[p], log[p], r, False, ctl.kb) and bad < 0:
            bad = p
    return bad
