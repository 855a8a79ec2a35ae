"""The shared step of the fused closed loops (numba): the records every kernel takes, RISE with its beta-hat update,
the plant's advance and the tracking log.

The arguments are named records: the call's :class:`Chunk`, :class:`PlantTables`, :class:`ControlGains`, the plants'
:class:`~metarl.envs.compiled_step.StepModel` and PlantState, each law's own state, and the instruments; a kernel writes
its log row by the named columns of :class:`LogOffsets` (computed once from the loop's layout, a list of LogColumn:
metarl.loop.fused.loop.log_offsets). Each controller's law is a kernel file of its own (feedforward_kernel,
tracking_kernel, indirect_kernel, slotine_li_kernel) built on these.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.np.unsafe.ndarray import to_fixed_tuple

from metarl.envs.compiled_step import PlantState, StepModel, _sign, plant_step
from metarl.loop.fused.generator_kernel import generator_plant, generator_scratch
from metarl.loop.fused.law_kernels import (
    FAST,
    tfs_phi,
)


class PlantTables(NamedTuple):
    """What the kernels take from the env: its time steps, tables and bounds (TrackingEnv.kernel_tables)."""

    dt: float
    """the control period"""
    substeps: int
    """integration steps per control period"""
    ref: np.ndarray
    """(T + 1, 3, n) x_d and its first two derivatives per step, shared by the plants ((0, 3, n): one reference per
    plant)"""
    coeffs: np.ndarray
    """(B, n, K) each plant's reference coefficients (one reference per plant; (0, n, 1) when shared)"""
    phi: np.ndarray
    """(T + 1, 3, K) the TFS kernel and its first two derivatives per step (one reference per plant; (0, 3, 1) when
    shared)"""
    dist: np.ndarray
    """((T + 1) substeps, n) the disturbance per integration step ((0, n): none)"""
    load_step: int
    """the payload's step (-1: none)"""
    pre: np.ndarray
    """(B, P) the plants' kernel_params before the payload"""
    post: np.ndarray
    """(B, P) after it"""
    max_pos: float
    """|q| bound of the divergence check"""
    max_vel: float
    """|q_dot| bound"""


class SharedReference(NamedTuple):
    """The reference part of :class:`PlantTables` alone, for a loop whose plant is stepped elsewhere (the spine): one
    table for every plant."""

    ref: np.ndarray
    """(T + 1, 3, n) x_d and its first two derivatives per step"""
    coeffs: np.ndarray
    """(0, n, 1): no per-plant coefficients"""
    phi: np.ndarray
    """(0, 3, 1)"""


class LogOffsets(NamedTuple):
    """Where a kernel writes each logged quantity in a row of its log: the first column of each (-1: not in the layout).
    metarl.loop.fused.loop.log_offsets computes them from the loop's layout (its list of LogColumn, the one place a
    row's columns are declared); ControlGains.log carries them into the kernels, :func:`log_offsets_of` makes them this
    record."""

    t: int
    """the time"""
    x: int
    """the (measured) positions x"""
    x_dot: int
    """the velocities"""
    x_d: int
    """the reference x_d"""
    x_d_dot: int
    """its derivative"""
    u: int
    """the control"""
    u_ff: int
    """its feedforward part"""
    u_reg: int
    """RISE's part"""
    e: int
    """the filtered error"""
    z: int
    """the latent z"""
    value: int
    """the critic's V-hat"""
    reward: int
    """the reward"""
    delta: int
    """the TD error"""
    lambda_min: int
    """lambda_min of the replay's Pi"""
    theta: int
    """the parameter estimate (the EKF's theta-hat, Slotine-Li's pi-hat)"""
    beta: int
    """RISE's adaptive beta-hat"""
    true_x: int
    """the true positions (a sensor on)"""


N_LOG = len(LogOffsets._fields)


@njit(cache=True, inline="always")
def log_offsets_of(cols):
    """The :class:`LogOffsets` of ``cols`` (N_LOG,) int64, its fields in order (ControlGains.log: numba's parallel loops
    take no record nested in a record)."""
    return LogOffsets(*to_fixed_tuple(cols, N_LOG))


class ControlGains(NamedTuple):
    """The controller's constants in :func:`feedforward_control`'s terms (metarl.loop.fused.loop.ControllerConstants
    builds them)."""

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
    table_ff: bool = False
    """the feedforward is the caller's table (the oracle's inverse dynamics, :attr:`Chunk.ff`)"""
    refresh_every: int = 0
    """the held generator output refreshed in the kernel at every multiple of it (0: by the caller, between calls)"""
    label: np.ndarray = np.zeros((1, 1), np.float32)
    """(B, label_dim) float32: the generator's label per plant (CGAN.generator_input's), for the kernel's refreshes"""
    log: np.ndarray = np.full(N_LOG, -1, np.int64)
    """(N_LOG,) int64: the log's :class:`LogOffsets`, its fields in order (metarl.loop.fused.loop.log_offsets)"""


class Chunk(NamedTuple):
    """The control steps one kernel call runs, what the caller gives for them and what they write besides the carried
    state."""

    k0: int
    """the first step"""
    k1: int
    """the step after the last"""
    log_start: int
    """the step of the log's first row: step k's entry goes to row k - log_start"""
    ff: np.ndarray
    """(B, L, n) the caller's feedforward of rows k - log_start under ControlGains.table_ff (the oracle's); (B, 0, n)"""
    log: np.ndarray
    """(B, L, W) the log rows (their columns: ControlGains.log)"""
    status: np.ndarray
    """(B, 2) int64: per plant (the step it stopped at, 1 if its action was not finite else 2); [p, 1] = 0: running"""


class ReferencePoint(NamedTuple):
    """The reference of one plant at one step, (n,) each (:func:`reference_at` writes it)."""

    xd: np.ndarray
    """x_d"""
    xd_dot: np.ndarray
    """x_d_dot"""
    xd_ddot: np.ndarray
    """x_d_ddot"""


class RiseAt(NamedTuple):
    """One plant's RISE arrays in a kernel call, (n,) each: its inputs, outputs and (views) carried state."""

    e: np.ndarray
    """the filtered error (eq18)"""
    ff: np.ndarray
    """the feedforward u_ff"""
    u_reg: np.ndarray
    """RISE's part of the control"""
    act: np.ndarray
    """the control"""
    nu: np.ndarray
    """RISE's integral (the state's view)"""
    u0: np.ndarray
    """RISE's u(0) (the state's view)"""


class PlantAt(NamedTuple):
    """Plant p in a kernel call (views made once), with its step's constants and scratch."""

    p: int
    """its index in the batch"""
    x: PlantState
    """its state (views, stepped in place)"""
    pre: np.ndarray
    """(P,) its kernel_params before the payload"""
    post: np.ndarray
    """(P,) after it"""
    model: StepModel
    """its dynamics, integration step and friction law"""
    d: np.ndarray
    """(n,) the disturbance of the integration step (zeros: none)"""
    tau: np.ndarray
    """(n,) scratch"""
    qdd: np.ndarray
    """(n,) scratch"""


class HoldScratch(NamedTuple):
    """The scratch arrays of :func:`hold_generator_at`."""

    h0: np.ndarray
    """(d_in,) float32 the generator's input"""
    out: np.ndarray
    """(n n_c,) its output"""
    jac: np.ndarray
    """(n n_c, l_z) its Jacobian"""
    gen: tuple
    """generator_scratch's arrays"""


@njit(cache=True, fastmath=FAST, inline="always")
def reference_at(plant, p, k, ref):
    """x_d, x_d_dot and x_d_ddot of plant p at step k into ``ref`` (a :class:`ReferencePoint`): the shared table's row,
    or the plant's coefficients times the TFS kernel's (TrackingEnv._observation's einsum)."""
    xd, xd_dot, xd_ddot = ref.xd, ref.xd_dot, ref.xd_ddot
    table, coeffs, phi = plant.ref, plant.coeffs, plant.phi
    n = xd.shape[0]
    if table.shape[0] > 0:
        for j in range(n):
            xd[j], xd_dot[j], xd_ddot[j] = table[k, 0, j], table[k, 1, j], table[k, 2, j]
        return
    K = phi.shape[2]
    for j in range(n):
        a, b, c2 = 0.0, 0.0, 0.0
        for c in range(K):
            a += coeffs[p, j, c] * phi[k, 0, c]
            b += coeffs[p, j, c] * phi[k, 1, c]
            c2 += coeffs[p, j, c] * phi[k, 2, c]
        xd[j], xd_dot[j], xd_ddot[j] = a, b, c2


@njit(cache=True, inline="always")
def reference_point(n):
    """A :class:`ReferencePoint` to write into."""
    return ReferencePoint(np.empty(n), np.empty(n), np.empty(n))


@njit(cache=True)
def hold_scratch(gen, lz, n_out):
    """The scratch arrays of :func:`hold_generator_at`."""
    return HoldScratch(
        np.empty(gen.dims[0], np.float32), np.empty(n_out), np.empty((n_out, lz)), generator_scratch(gen, lz)
    )


@njit(cache=True, fastmath=FAST)
def hold_generator_at(z, label, gen, st, work):
    """Gen(z) and dGen/dz(z) of a plant's generator input [z, ``label``] (float32, as CGAN.generator_input) held in its
    state ``st`` (views: c_hold, j_hold, z_hold); ``work`` a :class:`HoldScratch`."""
    h0, out, jac = work.h0, work.out, work.jac
    lz, nc = z.shape[0], st.c_hold.shape[1]
    for j in range(lz):
        h0[j] = np.float32(z[j])
        st.z_hold[j] = z[j]
    for c in range(label.shape[0]):
        h0[lz + c] = label[c]
    generator_plant(h0, lz, gen, out, jac, work.gen)
    for o in range(out.shape[0]):
        st.c_hold[o // nc, o % nc] = out[o]
        for j in range(lz):
            st.j_hold[o // nc, o % nc, j] = jac[o, j]


@njit(cache=True, inline="always")
def rise_at(nu, u0):
    """A plant's :class:`RiseAt`: fresh inputs and outputs, its state's (views) ``nu`` and ``u0``."""
    n = nu.shape[0]
    return RiseAt(np.empty(n), np.empty(n), np.empty(n), np.empty(n), nu, u0)


@njit(cache=True, fastmath=FAST, inline="always")
def rise_plant(k, kp, ki, kb, zero_u0, has_ff, rise):
    """RISE (eq17, u_new = u - u(0) when ``zero_u0``; the gains k + 1, dt alpha (k + 1) and the beta term ``kb``) on
    the filtered error ``rise.e`` plus the feedforward ``rise.ff`` (``has_ff``) into ``rise.act``, its integral
    ``rise.nu`` advanced. Returns whether the control is finite."""
    e, ff, ureg, act, nup, u0p = rise.e, rise.ff, rise.u_reg, rise.act, rise.nu, rise.u0
    n = e.shape[0]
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
    return finite


@njit(cache=True, fastmath=FAST, inline="always")
def log_tracking(k, r, dt, seen, ref, rise, log, cols):
    """The columns t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e (``cols``, a :class:`LogOffsets`) of row ``r`` of a
    plant's ``log`` at step k: the state its controller sees, the reference, RISE's arrays (indexed, not viewed: a view
    per step would count references on an array the threads share)."""
    q, qd, xd, xd_dot = seen.q, seen.qd, ref.xd, ref.xd_dot
    act, ff, ureg, e = rise.act, rise.ff, rise.u_reg, rise.e
    n = q.shape[0]
    log[r, cols.t] = k * dt
    for j in range(n):
        log[r, cols.x + j], log[r, cols.x_dot + j], log[r, cols.x_d + j] = q[j], qd[j], xd[j]
        log[r, cols.x_d_dot + j], log[r, cols.u + j], log[r, cols.u_ff + j] = xd_dot[j], act[j], ff[j]
        log[r, cols.u_reg + j], log[r, cols.e + j] = ureg[j], e[j]


@njit(cache=True, inline="always")
def plant_at(plant, model, x, p):
    """Plant p's :class:`PlantAt` in a kernel call (``model``: the plants' StepModel, ``x``: the batch's PlantState)."""
    n = x.q.shape[1]
    return PlantAt(
        p, PlantState(x.q[p], x.qd[p]), plant.pre[p], plant.post[p], model, np.zeros(n), np.empty(n), np.empty(n)
    )


@njit(cache=True, fastmath=FAST, inline="always")
def advance_plant(k, plant, at, act, finite, status):
    """Plant ``at`` (a :class:`PlantAt`) over control period k under ``act`` (the payload's constants from its step on,
    the disturbance per integration step), then TrackingEnv.advance's check: a state out of the box (or NaN) stops the
    plant with ``status[p]`` = (k, 1 if ``act`` was not finite else 2)."""
    # the records' parts taken at the top (see feedforward_control)
    q, qd, pre, post, model, d, tau = at.x.q, at.x.qd, at.pre, at.post, at.model, at.d, at.tau
    qdd, p = at.qdd, at.p
    dist, substeps, load_step = plant.dist, plant.substeps, plant.load_step
    max_pos, max_vel = plant.max_pos, plant.max_vel
    pp = post if load_step >= 0 and k >= load_step else pre
    n = q.shape[0]
    for s in range(substeps):
        if dist.shape[0] > 0:
            for j in range(n):
                d[j] = dist[k * substeps + s, j]
        plant_step(q, qd, act, d, pp, model, tau, qdd)
    for j in range(n):
        if not (abs(q[j]) <= max_pos and abs(qd[j]) <= max_vel):
            status[p, 0], status[p, 1] = k, 2 if finite else 1


@njit(cache=True, fastmath=FAST)
def step_phis(k0, k1, dt, omega, n_u, nc):
    """The TFS kernel Phi(t_k) (k1 - k0, n_c) of steps k0 .. k1 - 1."""
    phis = np.empty((k1 - k0, nc))
    for i in range(k1 - k0):
        tfs_phi((k0 + i) * dt, omega, n_u, phis[i])
    return phis
