"""RISE with a feedforward, compiled (numba): one pass per plant.

:func:`feedforward_steps` runs control steps k0 .. k1 - 1 of a batch of plants (each plant's own compiled dynamics,
``EulerLagrangePlant.compiled_accel``) under RISE with one of the feedforwards of a fixed form: none (RISE alone), the
CGAN's at a fixed z (cgan_z0, cgan_nominal, cgan_best, the windowed direct law's blocks), the RISE-NN baseline's, an
inverse-dynamics model (the oracle's, nominal_id's), or the paper's direct Meta-RL controller (direct_paper: the
adaptor's
z, the critic with continuous TD and replay). The same per-step equations, in the same order, as the module chain
``error -> LatentFromAdaptor -> AdaptiveCGANPolicy -> RISE -> CriticUpdate -> AdaptorUpdate`` on the torch backend
(metarl/loop/controllers.py, metarl/envs/backends.py), with the per-plant helpers of
:mod:`metarl.loop.fused.law_kernels`
and the shared step of :mod:`metarl.loop.fused.step_kernel`. Plants are independent, so each runs its k1 - k0 steps in
turn (``prange``: the batch is split over the cores) with its state in cache. The held generator output Gen(z_k),
dGen/dz(z_k) is refreshed either inside the kernel, with the compiled generator
(:mod:`metarl.loop.fused.generator_kernel`;
for a few plants, where the torch generator's dispatch would cost more than the steps), or by the driver between calls
(:mod:`metarl.loop.fused.loop`). The control law of one plant and step is :func:`feedforward_control`;
:func:`control_step` applies it to a batch whose plant is stepped elsewhere (the spine in MuJoCo,
:mod:`metarl.loop.fused.spine`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.envs.compiled_step import PlantState
from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.law_kernels import (
    FAST,
    LatentOut,
    adaptor_plant,
    critic_features_plant,
    critic_td_plant,
    held_plant,
    latent_plant,
    tfs_phi,
)
from metarl.loop.fused.step_kernel import (
    HoldScratch,
    LogOffsets,
    ReferencePoint,
    RiseAt,
    advance_plant,
    hold_generator_at,
    hold_scratch,
    log_offsets_of,
    log_tracking,
    plant_at,
    reference_at,
    reference_point,
    rise_at,
    rise_plant,
    step_phis,
)


class FeedforwardState(NamedTuple):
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


@njit(cache=True, inline="always")
def plant_state(st, p):
    """The carried state of plant p, a :class:`FeedforwardState` of views."""
    return FeedforwardState(
        st.nu[p],
        st.u0[p],
        st.v[p],
        st.a_prev[p],
        st.b[p],
        st.M[p],
        st.lam[p],
        st.count[p],
        st.w[p],
        st.integral[p],
        st.e0[p],
        st.c_hold[p],
        st.j_hold[p],
        st.z_hold[p],
        st.ra[p],
        st.rg[p],
        st.rad[p],
        st.rr[p],
        st.W[p],
        st.beta[p],
    )


class ControlScratch(NamedTuple):
    """The scratch arrays of :func:`feedforward_control` (:func:`control_scratch` makes them)."""

    z: np.ndarray
    """(l_z,) the step's z"""
    C: np.ndarray
    """(n, n_c) the held generator output"""
    du: np.ndarray
    """(n, l_z) du/dz"""
    X: np.ndarray
    """(5 n,) the critic's input"""
    a: np.ndarray
    """(l_c,) the critic's features"""
    next_v: np.ndarray
    """(l_c,) the critic's next weights"""
    dV: np.ndarray
    """(n,) dV-hat/du"""
    v_lambda: np.ndarray
    """(l_z,) v^T Lambda"""
    Pi: np.ndarray
    """(l_c, l_c) the replay's Pi"""
    phi_r: np.ndarray
    """(l_c,) a replayed point's phi"""
    sd: np.ndarray
    """(l_c,) lambda_min's diagonal"""
    se: np.ndarray
    """(l_c,) lambda_min's off-diagonal"""


class ControlAt(NamedTuple):
    """Plant p's part of :func:`feedforward_control`'s arguments over a kernel call (views made once: a view per step
    would count references on arrays the threads share)."""

    z_init: np.ndarray
    """(l_z,) its z(0)"""
    st: FeedforwardState
    """its carried state (views)"""
    work: ControlScratch
    """the scratch arrays"""
    rise: RiseAt
    """its RISE arrays"""
    log: np.ndarray
    """(L, W) its log rows"""
    cols: LogOffsets
    """the rows' columns"""


class LatentScratch(NamedTuple):
    """The scratch arrays of :func:`latent_plant_at`."""

    e: np.ndarray
    """(n,) the filtered error"""
    integral: np.ndarray
    """(l_z,) eq4.14's integral (not kept)"""
    e0: np.ndarray
    """(n,) e(0) (not kept)"""
    ref: ReferencePoint
    """the step's reference"""


class RefreshScratch(NamedTuple):
    """The scratch arrays of :func:`refresh_plant` (:func:`refresh_scratch` makes them)."""

    latent: LatentScratch
    """z's"""
    z: np.ndarray
    """(l_z,) z_k"""
    hold: HoldScratch
    """the generator's"""


@njit(cache=True, fastmath=FAST, inline="always")
def replay_point(st, s, sign, gamma, residual, phi):
    """Add (sign = 1) or remove (-1) the terms of b and M (eq4.10; the ConcurrentLearningBuffer.sums of
    metarl/data/replay.py) of the point in slot ``s`` of the plant's replay (``st``: its state, views), the discount
    ``gamma``, the residual gradient or eq4.10's (``residual``). ``phi`` is (l_c,) scratch."""
    a, g, a_dot, r, b, M = st.ra[s], st.rg[s], st.rad[s], st.rr[s], st.b, st.M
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
def latent_scratch(n, lz):
    """The scratch arrays of :func:`latent_plant_at`."""
    return LatentScratch(np.empty(n), np.empty(lz), np.empty(n), reference_point(n))


@njit(cache=True, fastmath=FAST)
def latent_plant_at(k, plant, p, seen, ctl, st, work, z):
    """z (l_z,) of plant p at step k from its carried state ``st`` (views), at the state ``seen`` (q, q_dot) its
    controller sees, without changing the state (what the generator is refreshed at), into ``z``; ``work`` a
    :class:`LatentScratch`."""
    n = seen.q.shape[0]
    q, qd, e, ref = seen.q, seen.qd, work.e, work.ref
    reference_at(plant, p, k, ref)
    xd, xd_dot = ref.xd, ref.xd_dot
    for j in range(n):
        e[j] = ctl.l1[j] * (qd[j] - xd_dot[j]) + ctl.l0[j] * (q[j] - xd[j])
    latent_plant(ctl.z_init[p], e, k == 0, ctl.eq414, ctl.bound, st, LatentOut(z, work.integral, work.e0))


@njit(cache=True)
def latent_at(k, plant, x, ctl, st):
    """z (B, l_z) at step k of every plant (:func:`latent_plant_at`) at the (q, q_dot) its controller sees (``x``, a
    PlantState)."""
    B, lz, n = st.w.shape
    z = np.empty((B, lz))
    work = latent_scratch(n, lz)
    for p in range(B):
        latent_plant_at(k, plant, p, PlantState(x.q[p], x.qd[p]), ctl, plant_state(st, p), work, z[p])
    return z


@njit(cache=True)
def refresh_scratch(gen, n, lz, n_out):
    """The scratch arrays of :func:`refresh_plant`."""
    return RefreshScratch(latent_scratch(n, lz), np.empty(lz), hold_scratch(gen, lz, n_out))


@njit(cache=True, fastmath=FAST)
def refresh_plant(k, plant, p, seen, ctl, gen, st, work):
    """AdaptiveCGANPolicy's refresh of plant p at step k in the kernel: z_k, then Gen(z_k) and dGen/dz(z_k) of
    the generator's input [z_k, label] (float32, as CGAN.generator_input) held in its state ``st`` (views)."""
    latent_plant_at(k, plant, p, seen, ctl, st, work.latent, work.z)
    hold_generator_at(work.z, ctl.label[p], gen, st, work.hold)


@njit(cache=True, fastmath=FAST, inline="always")
def feedforward_control(k, r, dt, seen, ref, phi, ctl, at):
    """One control step k of one plant (the module chain's order) at the state ``seen`` (q, q_dot) its controller sees,
    the reference ``ref`` and the TFS kernel ``phi``: the filtered error (eq18), z (eq4.14), the held generator output
    (eq16), RISE (eq17) into ``at.rise.act``; with ``ctl.adaptive``, the critic, TD and replay (eq4.81, eq3.19, eq3.20,
    eq4.10, eq4.11) and the adaptor (eq4.12, eq4.13); ``has_ff`` = False: no feedforward from the generator: RISE alone,
    or (``nn_features``, ``table_ff``) the caller's in ``at.rise.ff`` (the baseline's, the oracle's). RISE's beta term
    is dt beta-hat when it adapts (``beta_rate``), else ``kb``. The plant's carried state ``at.st`` (views) is updated
    in place; row ``r`` of ``at.log`` gets the log entry (the columns ``at.cols``; indexed, not viewed: a view per step
    would count references on an array the threads share). Returns whether the control is finite."""
    # every record's part taken here, at the top: a record's copy that lives on past a loop or branch of the step costs
    # a reference count per array of it and step (numba prunes them within a block only)
    st, work, log, cols, z_init = at.st, at.work, at.log, at.cols, at.z_init
    e, ff, u_reg, act = at.rise.e, at.rise.ff, at.rise.u_reg, at.rise.act
    q, qd, xd, xd_dot, xd_ddot = seen.q, seen.qd, ref.xd, ref.xd_dot, ref.xd_ddot
    l0, l1, eq414, bound, has_ff = ctl.l0, ctl.l1, ctl.eq414, ctl.bound, ctl.has_ff
    kp, ki, kb0, zero_u0, beta_rate, adaptive = ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, ctl.beta_rate, ctl.adaptive
    gamma_t, q_w, r_w, gamma, eta_v = ctl.gamma_t, ctl.q_w, ctl.r_w, ctl.gamma, ctl.eta_v
    gamma_u, eta_w = ctl.cols, ctl.eta_w
    p_size, rec_every, mon_every, residual = ctl.p_size, ctl.rec_every, ctl.mon_every, ctl.residual
    nn_features, table_ff = ctl.nn_features, ctl.table_ff
    z, a = work.z, work.a
    ext_ff = nn_features or table_ff
    n, lz, lc = q.shape[0], z.shape[0], a.shape[0]
    init = k == 0
    for j in range(n):  # eq18
        e[j] = l1[j] * (qd[j] - xd_dot[j]) + l0[j] * (q[j] - xd[j])
    if has_ff:
        latent_plant(z_init, e, init, eq414, bound, st, LatentOut(z, st.integral, st.e0))  # eq4.14
        held_plant(phi, st.c_hold, st.j_hold, z, st.z_hold, work.C, ff, work.du)  # eq16, first-order hold
    elif not ext_ff:
        ff[:] = 0.0
    kb = dt * st.beta[0] if beta_rate > 0 else kb0
    with_ff = has_ff or ext_ff
    finite = rise_plant(k, kp, ki, kb, zero_u0, with_ff, RiseAt(e, ff, u_reg, act, st.nu, st.u0))
    # the records for the helpers made where they are called (a copy dying in its block costs no reference count)
    log_tracking(
        k,
        r,
        dt,
        PlantState(q, qd),
        ReferencePoint(xd, xd_dot, xd_ddot),
        RiseAt(e, ff, u_reg, act, st.nu, st.u0),
        log,
        cols,
    )
    if not adaptive:  # RISE alone (z 0) or a fixed z (the cgan_* controllers)
        for j in range(lz):
            log[r, cols.z + j] = z[j] if has_ff else 0.0
        log[r, cols.value], log[r, cols.reward], log[r, cols.delta], log[r, cols.lambda_min] = 0.0, 0.0, 0.0, 0.0
        return finite
    reward = critic_features_plant(
        PlantState(q, qd), ReferencePoint(xd, xd_dot, xd_ddot), act, gamma_t, q_w, r_w, work.X, a
    )  # eq4.81, eq3.19
    value, delta = critic_td_plant(a, init, reward, dt, gamma, eta_v, st, work.next_v)  # eq3.20, eq4.10
    for j in range(lz):
        log[r, cols.z + j] = z[j]
    log[r, cols.value], log[r, cols.reward] = value, reward
    log[r, cols.delta], log[r, cols.lambda_min] = delta, st.lam[0]
    if p_size > 0 and k % rec_every == 0:  # record a point into the FIFO's slot (k / rec_every) mod p
        rap, rgp, radp, rrp, app, phi_r = st.ra, st.rg, st.rad, st.rr, st.a_prev, work.phi_r
        n_rec = k // rec_every
        slot, held = n_rec % p_size, min(n_rec + 1, p_size)
        if n_rec >= p_size and slot != 0:  # the oldest point leaves: its terms out (b, M updated, not re-summed)
            replay_point(st, slot, -1.0, gamma, residual, phi_r)
        for i in range(lc):
            ap = a[i] if init else app[i]
            rap[slot, i], rgp[slot, i], radp[slot, i] = a[i], ap, (a[i] - ap) / dt
        rrp[slot] = reward
        if slot == 0:  # once per turn of the FIFO, b and M re-summed from the points (no drift of the updates)
            st.b[:] = 0.0
            st.M[:, :] = 0.0
            for s in range(held):
                replay_point(st, s, 1.0, gamma, residual, phi_r)
        else:
            replay_point(st, slot, 1.0, gamma, residual, phi_r)
        st.count[0] = held
        if k % (rec_every * mon_every) == 0:  # eq4.11
            gram(rap, held, work.Pi)
            st.lam[0] = sym_lambda_min(work.Pi, work.sd, work.se)
    adaptor_plant(a, work.du, e, dt, gamma_u, eta_w, st, work)  # eq4.12, eq4.13
    vp, app, nv = st.v, st.a_prev, work.next_v
    for i in range(lc):
        vp[i] = nv[i]
        app[i] = a[i]
    return finite


@njit(cache=True)
def control_scratch(n, lz, lc, nc):
    """The scratch arrays of :func:`feedforward_control`, a :class:`ControlScratch`."""
    return ControlScratch(
        np.empty(lz),
        np.empty((n, nc)),
        np.empty((n, lz)),
        np.empty(5 * n),
        np.empty(lc),
        np.empty(lc),
        np.empty(n),
        np.empty(lz),
        np.empty((lc, lc)),
        np.empty(lc),
        np.empty(lc),
        np.empty(lc),
    )


@njit(cache=True, fastmath=FAST, inline="always")
def nn_output(ctl, ref, W, s_in, feats, u):
    """The baseline's u_nn = W^T phi(x_d) (NNFeedforward.forward): phi = [1, tanh(V^T [1, s])], s = the scaled desired
    state (``ref``), into ``u``; the features stay in ``feats`` for the weights' update."""
    xd, xd_dot, xd_ddot, scale, V = ref.xd, ref.xd_dot, ref.xd_ddot, ctl.nn_scale, ctl.nn_v
    n = xd.shape[0]
    s_in[0] = 1.0
    for j in range(n):
        s_in[1 + j] = xd[j] * scale[j]
        s_in[1 + n + j] = xd_dot[j] * scale[n + j]
        s_in[1 + 2 * n + j] = xd_ddot[j] * scale[2 * n + j]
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
    n, H, rate, leak, bound = e.shape[0], feats.shape[0], ctl.nn_rate, ctl.nn_leak, ctl.nn_bound
    ne = 0.0
    for j in range(n):
        ne += e[j] * e[j]
    ne = math.sqrt(ne)
    step = dt * rate
    for h in range(H):
        for j in range(n):
            W[h, j] = W[h, j] - step * (feats[h] * e[j] + leak * ne * W[h, j])
    if bound > 0:
        for j in range(n):
            norm = 0.0
            for h in range(H):
                norm += W[h, j] * W[h, j]
            scale = bound / max(math.sqrt(norm), bound)
            for h in range(H):
                W[h, j] = W[h, j] * scale


@njit(cache=True, fastmath=FAST)
def _plant_steps(p, chunk, phis, plant, model, ctl, gen, x, st, io):
    """Steps chunk.k0 .. chunk.k1 - 1 of plant ``p`` (see :func:`feedforward_steps`; ``phis`` (k1 - k0, n_c) the TFS
    kernel at those steps)."""
    n = x.q.shape[1]
    lz, lc, nc = st.w.shape[1], st.v.shape[1], st.c_hold.shape[2]
    k0, k1, log_start, ff_table, log, status = chunk
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    at = plant_at(plant, model, x, p)
    seen = seen_state(io, p, at.x)
    stp = plant_state(st, p)
    rise = rise_at(stp.nu, stp.u0)
    c = ControlAt(ctl.z_init[p], stp, control_scratch(n, lz, lc, nc), rise, log[p], log_offsets_of(ctl.log))
    logp, cols = c.log, c.cols
    work = refresh_scratch(gen, n, lz, n * nc)
    ref, applied, phi = reference_point(n), np.empty(n), np.empty(nc)
    nn = ctl.nn_features
    e_s, ff_s = rise.e, rise.ff  # the step's filtered error and feedforward
    Wp, betap = stp.W, stp.beta
    s_in, feats = np.empty(ctl.nn_v.shape[0]), np.empty(ctl.nn_v.shape[1] + 1)
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        if ctl.refresh_every > 0 and k % ctl.refresh_every == 0:
            refresh_plant(k, plant, p, seen, ctl, gen, stp, work)
        reference_at(plant, p, k, ref)
        for j in range(nc):
            phi[j] = phis[k - k0, j]
        r = k - log_start
        if nn:
            nn_output(ctl, ref, Wp, s_in, feats, ff_s)
        elif ctl.table_ff:
            for j in range(n):
                ff_s[j] = ff_table[p, r, j]
        finite = feedforward_control(k, r, plant.dt, seen, ref, phi, ctl, c)
        if nn:
            nn_update(ctl, feats, e_s, Wp, plant.dt)
        if ctl.beta_rate > 0:  # beta_hat_dot = gamma_beta |e|_1, after RISE used beta_hat(t)
            if cols.beta >= 0:
                logp[r, cols.beta] = betap[0]
            acc = 0.0
            for j in range(n):
                acc += abs(e_s[j])
            betap[0] = betap[0] + plant.dt * ctl.beta_rate * acc
        if cols.true_x >= 0:
            for j in range(n):
                logp[r, cols.true_x + j] = at.x.q[j]
        actuate(io, p, k, rise.act, applied)
        advance_plant(k, plant, at, applied, finite, status)
        sense(io, p, k - k0, at.x)


@njit(cache=True, parallel=True)
def feedforward_steps(chunk, plant, model, ctl, gen, x, st, io):
    """The steps of ``chunk`` (a :class:`Chunk`) of every plant (its tables ``plant``, a :class:`PlantTables`, and its
    compiled dynamics, step and friction ``model``, a StepModel: a record of its own, as numba types a record holding a
    cfunc in Python at every call) under the direct controller (``ctl``, a :class:`ControlGains`: ``has_ff``,
    ``adaptive``) or RISE alone (neither), in place on the plants' state ``x`` (a PlantState) and the controller's
    ``st`` (a :class:`FeedforwardState`), the sensor and the actuator between them (``io``, a
    metarl.loop.fused.instruments.Instruments, its state in place too); row k - log_start of ``chunk.log`` (B, L, W)
    gets step k's entry. With ``ctl.refresh_every`` > 0 the held generator output is refreshed here at every multiple of
    it (the generator ``gen``, a PackedGenerator, on [z_k, ``ctl.label``]); with 0 it is the caller's (k0 .. k1 - 1 then
    lie between two refreshes). A plant whose state leaves the box (or turns non-finite) stops with ``chunk.status[p]``
    = (its step, 1 if the action was not finite else 2); 0 in ``status[p, 1]`` = running. The plants are split over the
    cores (:func:`feedforward_steps_serial`: one core)."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in prange(x.q.shape[0]):
        _plant_steps(p, chunk, phis, plant, model, ctl, gen, x, st, io)


@njit(cache=True)
def feedforward_steps_serial(chunk, plant, model, ctl, gen, x, st, io):
    """:func:`feedforward_steps` on one core, for one plant: a parallel region's launch with a cfunc argument costs
    more than the steps."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in range(x.q.shape[0]):
        _plant_steps(p, chunk, phis, plant, model, ctl, gen, x, st, io)


@njit(cache=True)
def control_step(k, dt, obs, ref, ctl, st, act, log, r):
    """Control step k of every plant of a batch whose plant is stepped elsewhere (the spine, in MuJoCo): ``obs`` (B, >=
    2 n) holds q and q_dot first; the controls go to ``act`` (B, n), the log entries to row r of ``log`` (B, L, W, its
    columns ``ctl.log``). Returns the first plant whose control is not finite (-1: none)."""
    B, n = act.shape
    lz, lc, nc = st.w.shape[1], st.v.shape[1], st.c_hold.shape[2]
    work, cols = control_scratch(n, lz, lc, nc), log_offsets_of(ctl.log)
    e, ff, ureg = np.empty(n), np.empty(n), np.empty(n)
    phi = np.empty(nc)
    tfs_phi(k * dt, ctl.omega, ctl.n_u, phi)
    point = ReferencePoint(ref[k, 0].copy(), ref[k, 1].copy(), ref[k, 2].copy())
    bad = -1
    for p in range(B):
        seen = PlantState(obs[p, :n].copy(), obs[p, n : 2 * n].copy())
        stp = plant_state(st, p)
        at = ControlAt(ctl.z_init[p], stp, work, RiseAt(e, ff, ureg, act[p], stp.nu, stp.u0), log[p], cols)
        if not feedforward_control(k, r, dt, seen, point, phi, ctl, at) and bad < 0:
            bad = p
    return bad
