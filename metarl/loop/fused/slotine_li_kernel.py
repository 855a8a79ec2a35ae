"""The Slotine-Li adaptive controllers' closed loop compiled (numba): one pass per plant.

:func:`slotine_li_steps` runs control steps k0 .. k1 - 1 of a batch of plants under ``slotine_li`` or
``slotine_li_composite``: the same per-step equations, in the same order, as the module chain
``error -> SlotineLiFeedforward -> RISE [-> ControlMemory]`` (metarl.modules.slotine_li, metarl.modules.rise), with the plant's compiled
regressors (its ``compiled_regressor``, ``compiled_momentum_regressor``, ``compiled_remainder_regressor`` cfuncs) and RISE
(eq17) of :mod:`metarl.loop.fused.kernels`. The arguments are named records: :class:`SlotineLiConstants` and
:class:`SlotineLiState`, with the plant's :class:`~metarl.loop.fused.kernels.PlantTables` and the controller's
:class:`~metarl.loop.fused.kernels.ControlGains` (RISE's part).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.kernels import advance_plant, reference_at, rise_and_log


class SlotineLiConstants(NamedTuple):
    """The Slotine-Li feedforward's constants (SlotineLiFeedforward's)."""

    pi_nominal: np.ndarray
    """(K,) the nominal plant's base parameters"""
    scale: np.ndarray
    """(K,) the box's half-widths (1 where the box is flat): pi-hat = pi_nominal + scale * delta"""
    delta_lo: np.ndarray
    """(K,) the box's lower corner in delta"""
    delta_hi: np.ndarray
    """(K,) its upper corner"""
    ratio: np.ndarray
    """(n,) lambda0 / lambda1: v = x_d_dot - ratio (x - x_d)"""
    friction: np.ndarray
    """the regressor's friction law (law code, eps, Stribeck ratio, Stribeck velocity)"""
    gamma: float
    """the adaptation gain"""
    kappa: float
    """the composite law's prediction weight"""
    lam_f: float
    """the composite law's filter bandwidth (rad/s)"""
    dt: float
    """the control period"""
    composite: bool
    """with the prediction-error term (slotine_li_composite)"""
    at_state: bool
    """Y at the measured state (else along the reference)"""


class SlotineLiState(NamedTuple):
    """The carried state of the compiled Slotine-Li controller (per plant, leading axis B)."""

    nu: np.ndarray
    """RISE's integral"""
    u0: np.ndarray
    """RISE's u(0)"""
    delta: np.ndarray
    """(B, K) the scaled estimate"""
    yp_f: np.ndarray
    """(B, n K) the low-passed momentum regressor"""
    yr_f: np.ndarray
    """(B, n K) the low-passed remainder regressor"""
    u_f: np.ndarray
    """(B, n) the low-passed control"""
    u_prev: np.ndarray
    """(B, n) the control of the last period"""
    theta: np.ndarray
    """(B, K) pi-hat of the step (logged)"""


# columns of one log row (metarl.loop.fused.slotine_li_loop.slotine_li_layout): t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e, pi-hat


@njit(cache=True)
def slotine_li_feedforward(k, x, x_dot, x_d, x_d_dot, x_d_ddot, e, sl, st, p, regressor, momentum, remainder, ff, work):
    """SlotineLiFeedforward.forward of plant p at step k: u_ff into ``ff``, pi-hat into st.theta[p], the next delta in
    st.delta[p] (and the composite law's filters advanced)."""
    v, a, Y, Yp, Yr, grad, W, eps = work
    n, K = x.shape[0], sl.pi_nominal.shape[0]
    for j in range(n):
        v[j] = x_d_dot[j] - sl.ratio[j] * (x[j] - x_d[j])
        a[j] = x_d_ddot[j] - sl.ratio[j] * (x_dot[j] - x_d_dot[j])
    if sl.at_state:
        regressor(x, x_dot, v, a, sl.friction, Y)
    else:
        regressor(x_d, x_d_dot, x_d_dot, x_d_ddot, sl.friction, Y)
    delta, theta = st.delta[p], st.theta[p]
    for c in range(K):
        theta[c] = sl.pi_nominal[c] + sl.scale[c] * delta[c]
    for j in range(n):
        s = 0.0
        for c in range(K):
            s += Y[j * K + c] * theta[c]
        ff[j] = s
    for c in range(K):
        s = 0.0
        for j in range(n):
            s += Y[j * K + c] * e[j]
        grad[c] = s
    if sl.composite:
        yp_f, yr_f, u_f, u_prev = st.yp_f[p], st.yr_f[p], st.u_f[p], st.u_prev[p]
        momentum(x, x_dot, Yp)
        remainder(x, x_dot, sl.friction, Yr)
        if k == 0:  # the filters' start: f[Y_p] = Y_p(x(0)), f[Y_r] = 0, f[u] = 0
            for i in range(n * K):
                yp_f[i], yr_f[i] = Yp[i], 0.0
            for j in range(n):
                u_f[j] = 0.0
        g = sl.lam_f * sl.dt  # f <- f + lambda_f dt (input - f)
        for i in range(n * K):
            yp_f[i] = yp_f[i] + g * (Yp[i] - yp_f[i])
            yr_f[i] = yr_f[i] + g * (Yr[i] - yr_f[i])
        for j in range(n):
            u_f[j] = u_f[j] + g * (u_prev[j] - u_f[j])
        for i in range(n * K):
            W[i] = sl.lam_f * (Yp[i] - yp_f[i]) + yr_f[i]
        for j in range(n):
            s = 0.0
            for c in range(K):
                s += W[j * K + c] * theta[c]
            eps[j] = s - u_f[j]
        for c in range(K):
            s = 0.0
            for j in range(n):
                s += W[j * K + c] * eps[j]
            grad[c] = grad[c] + sl.kappa * s
    for c in range(K):
        step = delta[c] - sl.dt * sl.gamma * sl.scale[c] * grad[c]
        delta[c] = min(max(step, sl.delta_lo[c]), sl.delta_hi[c])


@njit(cache=True)
def slotine_li_plant_steps(p, k0, k1, log_start, plant, accel, ctl, sl, q, qd, st, io, regressor, momentum, remainder, log, status):
    """Steps k0 .. k1 - 1 of plant ``p`` (see :func:`slotine_li_steps`)."""
    n, K = q.shape[1], sl.pi_nominal.shape[0]
    friction = plant.friction
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    qp, qdp, pre_p, post_p, logp = q[p], qd[p], plant.pre[p], plant.post[p], log[p]
    qs, qds = seen_state(io, p, qp, qdp)
    work = (np.empty(n), np.empty(n), np.empty(n * K), np.empty(n * K), np.empty(n * K), np.empty(K), np.empty(n * K), np.empty(n))
    act, applied, xd, xdd, xddd, e, d = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.zeros(n)
    ff, ureg, tau, qdd = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    nup, u0p = st.nu[p], st.u0[p]
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        reference_at(plant, p, k, xd, xdd, xddd)
        for j in range(n):
            e[j] = ctl.l1[j] * (qds[j] - xdd[j]) + ctl.l0[j] * (qs[j] - xd[j])  # eq18
        slotine_li_feedforward(k, qs, qds, xd, xdd, xddd, e, sl, st, p, regressor, momentum, remainder, ff, work)
        r = k - log_start
        finite = rise_and_log(k, plant.dt, qs, qds, xd, xdd, e, ff, True, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, nup, u0p, act, ureg, logp, r)
        for c in range(K):
            logp[r, 1 + 8 * n + c] = st.theta[p, c]
        if io.true_col >= 0:
            for j in range(n):
                logp[r, io.true_col + j] = qp[j]
        for j in range(n):  # ControlMemory: the command for the next step's filter
            st.u_prev[p, j] = act[j]
        actuate(io, p, k, act, applied)
        advance_plant(k, plant, qp, qdp, applied, finite, pre_p, post_p, law, eps, ratio, vs, accel, d, tau, qdd, status, p)
        sense(io, p, k - k0, qp, qdp)


@njit(cache=True, parallel=True)
def slotine_li_steps(k0, k1, log_start, plant, accel, ctl, sl, q, qd, st, io, regressor, momentum, remainder, log, status):
    """Steps k0 .. k1 - 1 of every plant (its tables ``plant``, a PlantTables, and compiled dynamics ``accel``) under the
    Slotine-Li controller (RISE's gains in ``ctl``, a ControlGains; the law's ``sl``, a :class:`SlotineLiConstants`), in
    place on q, q_dot and the carried state ``st`` (a :class:`SlotineLiState`), the sensor and the actuator between them
    (``io``, an Instruments); row k - log_start of ``log`` (B, L, W) gets step k's entry. A plant that leaves the box stops
    with ``status[p]`` = (its step, 1 if the action was not finite else 2). The plants are split over the cores."""
    for p in prange(q.shape[0]):
        slotine_li_plant_steps(p, k0, k1, log_start, plant, accel, ctl, sl, q, qd, st, io, regressor, momentum, remainder, log, status)


@njit(cache=True)
def slotine_li_steps_serial(k0, k1, log_start, plant, accel, ctl, sl, q, qd, st, io, regressor, momentum, remainder, log, status):
    """:func:`slotine_li_steps` on one core (one plant: no parallel region to launch)."""
    for p in range(q.shape[0]):
        slotine_li_plant_steps(p, k0, k1, log_start, plant, accel, ctl, sl, q, qd, st, io, regressor, momentum, remainder, log, status)
