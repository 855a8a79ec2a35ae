"""The Slotine-Li adaptive controllers' closed loop compiled (numba): one pass per plant.

:func:`slotine_li_steps` runs control steps k0 .. k1 - 1 of a batch of plants under ``slotine_li`` or
``slotine_li_composite``: the same per-step equations, in the same order, as the module chain
``error -> SlotineLiFeedforward -> RISE [-> ControlMemory]`` (metarl.modules.slotine_li, metarl.modules.rise), with
the plant's compiled regressors (its ``compiled_regressor``, ``compiled_momentum_regressor``,
``compiled_remainder_regressor`` cfuncs) and RISE (eq17) of :mod:`metarl.loop.fused.step_kernel`.
The arguments are named records:
:class:`SlotineLiConstants` (the regressors' cfuncs with them) and :class:`SlotineLiState`, with the call's
:class:`~metarl.loop.fused.step_kernel.Chunk`, the plant's :class:`~metarl.loop.fused.step_kernel.PlantTables`,
:class:`~metarl.envs.compiled_step.StepModel` and PlantState, and the controller's
:class:`~metarl.loop.fused.step_kernel.ControlGains` (RISE's part, the log's columns).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.step_kernel import (
    advance_plant,
    log_offsets_of,
    log_tracking,
    plant_at,
    reference_at,
    reference_point,
    rise_at,
    rise_plant,
)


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
    regressor: object
    """the plant's compiled_regressor (a cfunc: Y(q, q_dot, v, a), row-major (n, K))"""
    momentum: object
    """its compiled_momentum_regressor (Y_p(q, q_dot))"""
    remainder: object
    """its compiled_remainder_regressor (Y_r(q, q_dot))"""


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


class SlotineLiScratch(NamedTuple):
    """The scratch arrays of :func:`slotine_li_feedforward` (:func:`slotine_li_scratch` makes them)."""

    v: np.ndarray
    """(n,) the reference velocity v = x_d_dot - ratio (x - x_d)"""
    a: np.ndarray
    """(n,) its derivative"""
    Y: np.ndarray
    """(n K,) the regressor"""
    Yp: np.ndarray
    """(n K,) the momentum regressor"""
    Yr: np.ndarray
    """(n K,) the remainder regressor"""
    grad: np.ndarray
    """(K,) the law's gradient"""
    W: np.ndarray
    """(n K,) the prediction's regressor"""
    eps: np.ndarray
    """(n,) the prediction error"""


@njit(cache=True)
def slotine_li_scratch(n, K):
    """The scratch arrays of :func:`slotine_li_feedforward`."""
    return SlotineLiScratch(
        np.empty(n),
        np.empty(n),
        np.empty(n * K),
        np.empty(n * K),
        np.empty(n * K),
        np.empty(K),
        np.empty(n * K),
        np.empty(n),
    )


@njit(cache=True)
def slotine_li_feedforward(k, seen, ref, e, sl, st, ff, work):
    """SlotineLiFeedforward.forward of a plant at step k, at the state ``seen`` (q, q_dot) its controller sees and the
    reference ``ref``, on the filtered error ``e``: u_ff into ``ff``, pi-hat into st.theta, the next delta in st.delta
    (and the composite law's filters advanced), ``st`` the plant's :class:`SlotineLiState` (views)."""
    v, a, grad, eps = work.v, work.a, work.grad, work.eps
    Y, Yp, Yr, W = work.Y, work.Yp, work.Yr, work.W
    x, x_dot, x_d, x_d_dot, x_d_ddot = seen.q, seen.qd, ref.xd, ref.xd_dot, ref.xd_ddot
    regressor, momentum, remainder = sl.regressor, sl.momentum, sl.remainder
    n, K = x.shape[0], sl.pi_nominal.shape[0]
    for j in range(n):
        v[j] = x_d_dot[j] - sl.ratio[j] * (x[j] - x_d[j])
        a[j] = x_d_ddot[j] - sl.ratio[j] * (x_dot[j] - x_d_dot[j])
    if sl.at_state:
        regressor(x, x_dot, v, a, sl.friction, Y)
    else:
        regressor(x_d, x_d_dot, x_d_dot, x_d_ddot, sl.friction, Y)
    delta, theta = st.delta, st.theta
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
        yp_f, yr_f, u_f, u_prev = st.yp_f, st.yr_f, st.u_f, st.u_prev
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
def _slotine_li_plant_steps(p, chunk, plant, model, ctl, sl, x, st, io):
    """Steps chunk.k0 .. chunk.k1 - 1 of plant ``p`` (see :func:`slotine_li_steps`)."""
    n, K = x.q.shape[1], sl.pi_nominal.shape[0]
    k0, k1, log_start, _, log, status = chunk
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    at = plant_at(plant, model, x, p)
    seen = seen_state(io, p, at.x)
    own = SlotineLiState(st.nu[p], st.u0[p], st.delta[p], st.yp_f[p], st.yr_f[p], st.u_f[p], st.u_prev[p], st.theta[p])
    rise, work = rise_at(own.nu, own.u0), slotine_li_scratch(n, K)
    logp, cols = log[p], log_offsets_of(ctl.log)
    ref, applied = reference_point(n), np.empty(n)
    q, qd, xd, xd_dot, e = seen.q, seen.qd, ref.xd, ref.xd_dot, rise.e
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        reference_at(plant, p, k, ref)
        for j in range(n):
            e[j] = ctl.l1[j] * (qd[j] - xd_dot[j]) + ctl.l0[j] * (q[j] - xd[j])  # eq18
        slotine_li_feedforward(k, seen, ref, e, sl, own, rise.ff, work)
        r = k - log_start
        finite = rise_plant(k, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, True, rise)
        log_tracking(k, r, plant.dt, seen, ref, rise, logp, cols)
        for c in range(K):
            logp[r, cols.theta + c] = own.theta[c]
        if cols.true_x >= 0:
            for j in range(n):
                logp[r, cols.true_x + j] = at.x.q[j]
        for j in range(n):  # ControlMemory: the command for the next step's filter
            own.u_prev[j] = rise.act[j]
        actuate(io, p, k, rise.act, applied)
        advance_plant(k, plant, at, applied, finite, status)
        sense(io, p, k - k0, at.x)


@njit(cache=True, parallel=True)
def slotine_li_steps(chunk, plant, model, ctl, sl, x, st, io):
    """The steps of ``chunk`` (a Chunk) of every plant (its tables ``plant``, a PlantTables, and its dynamics ``model``,
    a StepModel) under the Slotine-Li controller (RISE's gains and the log's columns in ``ctl``, a ControlGains; the
    law's ``sl``, a :class:`SlotineLiConstants`), in place on the plants' state ``x`` (a PlantState) and the
    controller's ``st`` (a :class:`SlotineLiState`), the sensor and the actuator between them (``io``, an Instruments);
    row k - log_start of ``chunk.log`` (B, L, W) gets step k's entry. A plant that leaves the box stops with
    ``chunk.status[p]`` = (its step, 1 if the action was not finite else 2). The plants are split over the cores."""
    for p in prange(x.q.shape[0]):
        _slotine_li_plant_steps(p, chunk, plant, model, ctl, sl, x, st, io)


@njit(cache=True)
def slotine_li_steps_serial(chunk, plant, model, ctl, sl, x, st, io):
    """:func:`slotine_li_steps` on one core (one plant: no parallel region to launch)."""
    for p in range(x.q.shape[0]):
        _slotine_li_plant_steps(p, chunk, plant, model, ctl, sl, x, st, io)
