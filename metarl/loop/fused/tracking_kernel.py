"""The tracking laws' closed loop compiled (numba): one pass per plant.

:func:`tracking_steps` runs control steps k0 .. k1 - 1 of a batch of plants under ``direct`` with
``gains.direct.law=tracking`` or ``tracking_composite``: the same per-step equations, in the same order, as the module
chain ``error -> LatentSource -> AdaptiveCGANPolicy -> RISE -> TrackingLatentUpdate`` (metarl.modules.latent_tracking):
the filtered error (eq18), the held generator output and its du/dz (eq16, the first-order hold), RISE (eq17), then
z_dot = -Gamma Y_z^T e (with the dead zone, the leakage and tracking_composite's held prediction rate), projected onto
the box, and int Y_z^T Y_z dt. The
generator's refreshes, the blocks' lambda_min and tracking_composite's prediction step run between calls, in torch
(metarl.loop.fused.tracking_loop), so a call lies between two refreshes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.law_kernels import FAST, held_plant
from metarl.loop.fused.step_kernel import (
    advance_plant,
    log_offsets_of,
    log_tracking,
    plant_at,
    reference_at,
    reference_point,
    rise_at,
    rise_plant,
    step_phis,
)


class TrackingConstants(NamedTuple):
    """TrackingLatentUpdate's constants and the kernel's extra log columns."""

    z_init: np.ndarray
    """(B, l_z) z(0), the leakage's anchor"""
    gain: np.ndarray
    """(B, l_z, l_z) Gamma"""
    z_bound: float
    """the box |z_j| <= z_bound"""
    leakage: float
    """sigma (1/s)"""
    dead_zone: float
    """d (rad/s) on |e|"""
    start: float
    """no step before this time (s)"""
    cols: np.ndarray
    """(2,) int64: the log's columns of adapt/updates and adapt/bound_hits"""


class TrackingState(NamedTuple):
    """The carried state of the compiled tracking law (per plant, leading axis B)."""

    nu: np.ndarray
    """RISE's integral"""
    u0: np.ndarray
    """RISE's u(0)"""
    z: np.ndarray
    """(B, l_z) z"""
    pred: np.ndarray
    """(B, l_z) tracking_composite's prediction rate, held over a block (0: tracking)"""
    c_hold: np.ndarray
    """(B, n, n_c) the held Gen(z_k)"""
    j_hold: np.ndarray
    """(B, n, n_c, l_z) the held dGen/dz(z_k)"""
    z_hold: np.ndarray
    """(B, l_z) z_k"""
    excitation: np.ndarray
    """(B, l_z, l_z) int_0^t Y_z^T Y_z dt"""
    counts: np.ndarray
    """(B, 2) the steps taken and those the box cut"""


@njit(cache=True, fastmath=FAST, inline="always")
def tracking_step(k, dt, e, du, tc, p, z, pred, excitation, counts, grad, z_dot):
    """TrackingLatentUpdate's step of plant p at step k (its z, excitation and counts in place): int Y^T Y dt, then z +
    dt z_dot projected, z_dot with the held prediction rate ``pred`` (see metarl.modules.latent_tracking)."""
    n, lz = du.shape
    for i in range(lz):
        for j in range(lz):
            s = 0.0
            for c in range(n):
                s += du[c, i] * du[c, j]
            excitation[i, j] = excitation[i, j] + dt * s
    scale = 1.0
    if tc.dead_zone > 0:
        norm = 0.0
        for c in range(n):
            norm += e[c] * e[c]
        scale = max(1.0 - tc.dead_zone / max(math.sqrt(norm), 1e-300), 0.0)
    for i in range(lz):
        s = 0.0
        for c in range(n):
            s += du[c, i] * (e[c] * scale)
        grad[i] = s
    gain, z0 = tc.gain[p], tc.z_init[p]
    for i in range(lz):
        s = 0.0
        for j in range(lz):
            s += gain[i, j] * grad[j]
        z_dot[i] = -s
        if tc.leakage > 0:
            z_dot[i] = z_dot[i] - tc.leakage * (z[i] - z0[i])
        z_dot[i] = z_dot[i] + pred[i]
    if not (k * dt >= tc.start - 1e-9):
        return
    boxed = False
    for i in range(lz):
        v = z[i] + dt * z_dot[i]
        if abs(v) > tc.z_bound:
            boxed = True
        z[i] = min(max(v, -tc.z_bound), tc.z_bound)
    counts[0] += 1.0
    if boxed:
        counts[1] += 1.0


@njit(cache=True, fastmath=FAST)
def _tracking_plant_steps(p, chunk, phis, plant, model, ctl, tc, x, st, io):
    """Steps chunk.k0 .. chunk.k1 - 1 of plant ``p`` (see :func:`tracking_steps`)."""
    n = x.q.shape[1]
    lz, nc = st.z.shape[1], st.c_hold.shape[2]
    k0, k1, log_start, _, log, status = chunk
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    at = plant_at(plant, model, x, p)
    seen = seen_state(io, p, at.x)
    rise = rise_at(st.nu[p], st.u0[p])
    z, pred, c_hold, j_hold, z_hold = st.z[p], st.pred[p], st.c_hold[p], st.j_hold[p], st.z_hold[p]
    excitation, counts = st.excitation[p], st.counts[p]
    logp, cols = log[p], log_offsets_of(ctl.log)
    c_up, c_hit = tc.cols[0], tc.cols[1]
    ref, applied, phi = reference_point(n), np.empty(n), np.empty(nc)
    C, du, grad, z_dot = np.empty((n, nc)), np.empty((n, lz)), np.empty(lz), np.empty(lz)
    q, qd, xd, xd_dot, e = seen.q, seen.qd, ref.xd, ref.xd_dot, rise.e
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        reference_at(plant, p, k, ref)
        for j in range(n):
            e[j] = ctl.l1[j] * (qd[j] - xd_dot[j]) + ctl.l0[j] * (q[j] - xd[j])  # eq18
        for j in range(nc):
            phi[j] = phis[k - k0, j]
        held_plant(phi, c_hold, j_hold, z, z_hold, C, rise.ff, du)  # eq16, first-order hold
        r = k - log_start
        finite = rise_plant(k, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, True, rise)
        log_tracking(k, r, plant.dt, seen, ref, rise, logp, cols)
        for j in range(lz):
            logp[r, cols.z + j] = z[j]
        logp[r, c_up], logp[r, c_hit] = counts[0], counts[1]
        if cols.true_x >= 0:
            for j in range(n):
                logp[r, cols.true_x + j] = at.x.q[j]
        tracking_step(k, plant.dt, e, du, tc, p, z, pred, excitation, counts, grad, z_dot)
        actuate(io, p, k, rise.act, applied)
        advance_plant(k, plant, at, applied, finite, status)
        sense(io, p, k - k0, at.x)


@njit(cache=True, parallel=True)
def tracking_steps(chunk, plant, model, ctl, tc, x, st, io):
    """The steps of ``chunk`` (a Chunk) of every plant (its tables ``plant``, a PlantTables, and its dynamics ``model``,
    a StepModel) under a tracking law (RISE's gains, omega, n_u and the log's columns in ``ctl``, a ControlGains; the
    law's ``tc``, a :class:`TrackingConstants`), in place on the plants' state ``x`` (a PlantState) and the controller's
    ``st`` (a :class:`TrackingState`), the sensor and the actuator between them (``io``, an Instruments); row k -
    log_start of ``chunk.log`` (B, L, W) gets step k's entry. A plant that leaves the box stops with ``chunk.status[p]``
    = (its step, 1 if the action was not finite else 2). The plants are split over the cores."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in prange(x.q.shape[0]):
        _tracking_plant_steps(p, chunk, phis, plant, model, ctl, tc, x, st, io)


@njit(cache=True)
def tracking_steps_serial(chunk, plant, model, ctl, tc, x, st, io):
    """:func:`tracking_steps` on one core (one plant: no parallel region to launch)."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in range(x.q.shape[0]):
        _tracking_plant_steps(p, chunk, phis, plant, model, ctl, tc, x, st, io)
