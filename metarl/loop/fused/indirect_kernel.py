"""The indirect approach's closed loop compiled (numba): one pass per plant.

:func:`indirect_steps` runs control steps k0 .. k1 - 1 of a batch of plants under the indirect controller:
the same per-step equations, in the same order, as the module chain
``error -> EKFIdentifier -> LatentAdaptor (psi_w) -> AdaptiveCGANPolicy -> RISE -> ControlMemory``
(metarl/loop/controllers.py) with the compiled EKF of the analytic Jacobian (:mod:`metarl.loop.fused.ekf_kernel`;
the plant constants of the estimate from the plant's ``compiled_kernel_params``), the adaptor MLP
psi_w(theta-hat, C_xd, omega) -> z (eq3.244) in float32 as the torch module, the held generator output (eq16) and
RISE (eq17) of :mod:`metarl.loop.fused.kernels`. The arguments are named records: :class:`EKFConstants`,
:class:`AdaptorNet`, :class:`IndirectState`, with the plant's :class:`~metarl.loop.fused.kernels.PlantTables` and
the controller's :class:`~metarl.loop.fused.kernels.ControlGains` (RISE's part).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.loop.fused.ekf_kernel import _filter_plant, ekf_jacobian, ekf_model_step
from metarl.loop.fused.generator_kernel import generator_plant, generator_scratch
from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.kernels import advance_plant, hold_generator_at, reference_at, rise_and_log, step_phis
from metarl.loop.fused.law_kernels import held_plant


class EKFConstants(NamedTuple):
    """The EKF identifier's constants (EKFIdentifier's, per plant where they differ)."""

    nominal: np.ndarray
    """(B, T) the family's nominal parameter row the ratios scale"""
    idx: np.ndarray
    """(P,) int64: the uncertain parameters' columns"""
    Q: np.ndarray
    """(S, S) the process noise"""
    P0: np.ndarray
    """(S, S) the prior covariance"""
    init_dist: np.ndarray
    """(n_d,) the prior of the disturbance states"""
    meas_var: float
    """the position measurement's variance"""
    fading: float
    """the fading-memory factor"""
    theta_min: float
    """the ratios' lower clamp"""
    theta_max: float
    """their upper clamp"""
    friction: np.ndarray
    """the EKF model's friction law (law code, eps, Stribeck ratio, Stribeck velocity)"""
    osc: bool
    """the disturbance state is an oscillator"""
    dt: float
    """the EKF's step (the control period)"""


class AdaptorNet(NamedTuple):
    """The indirect adaptor psi_w (LatentAdaptor) but its MLP (a PackedGenerator of std 1, mean 0, passed beside it: numba's
    parallel loops take no record nested in a record): the inputs that do not change."""

    label: np.ndarray
    """(B, L) float32: the CGAN's standardised label of each plant's reference"""
    denominator: np.ndarray
    """(P,) the uncertain parameters' nominal (1 where it is 0)"""
    known: np.ndarray
    """(P,) bool: a parameter whose nominal is 0 (its input 0)"""


class IndirectState(NamedTuple):
    """The carried state of the compiled indirect controller (per plant, leading axis B)."""

    nu: np.ndarray
    """RISE's integral"""
    u0: np.ndarray
    """RISE's u(0)"""
    mean: np.ndarray
    """the EKF's mean [q, q_dot, theta / theta_nominal, d]"""
    cov: np.ndarray
    """its covariance"""
    u_prev: np.ndarray
    """the control of the last period (the EKF's next prediction)"""
    theta: np.ndarray
    """theta-hat, the full parameter row"""
    z: np.ndarray
    """psi_w(theta-hat) of the step"""
    c_hold: np.ndarray
    """Gen(z) held since the last refresh"""
    j_hold: np.ndarray
    """dGen/dz held since the last refresh"""
    z_hold: np.ndarray
    """z at the last refresh"""

# columns of one log row (metarl.loop.fused.indirect_loop.indirect_layout): t, x, x_dot, x_d, x_d_dot, u, u_ff, u_reg, e, z, theta-hat


@njit(cache=True)
def estimate_scratch(S, n, K, T, P, L, net):
    """The scratch arrays of :func:`estimate_plant`."""
    return (np.empty(S), np.empty(n), np.empty(n), np.empty(n), np.empty((S, S)), np.empty((S, S)), np.empty((n, K)), np.empty(n * (3 * n + K)),
            np.empty(K * T), np.empty(S), np.empty((S, S)), np.empty((S, S), np.int64), np.empty(S, np.int64), np.empty((n, n)), np.empty((n, S)),
            np.empty(S), np.empty((S, S)), np.empty(T), np.empty(K), np.empty(P + L, np.float32), np.empty((net.dims[net.dims.shape[0] - 1], 0)),
            generator_scratch(net, 0))


@njit(cache=True)
def estimate_plant(k, q, ekf, adaptor, net, st, p, params_fn, accel, accel_jacobian, params_jacobian, work):
    """The EKF step of plant p at step k (the prior at k = 0, else the prediction with the last control and the
    analytic Jacobian; then the correction by y = q) and z = psi_w(theta-hat) (eq3.244), into ``st``."""
    (out0, tau, qdd, qd_sign, F, FP, G, jac, dpp, s_pred, P_pred, nz, nnz, L, Kt, new_mean, new_cov, th, pp, h0, z_jac,
     net_scratch) = work
    n = q.shape[0]
    m, cov, nominal, idx = st.mean[p], st.cov[p], ekf.nominal[p], ekf.idx
    P, S = idx.shape[0], m.shape[0]
    predicted = k > 0
    if not predicted:  # EKFIdentifier.start: the prior, no prediction
        for j in range(n):
            m[j], m[n + j] = q[j], 0.0
            st.u_prev[p, j] = 0.0
        for i in range(P):
            m[2 * n + i] = 1.0
        for i in range(2 * n + P, S):
            m[i] = ekf.init_dist[i - 2 * n - P]
        cov[:, :] = ekf.P0
    else:
        dt = ekf.dt
        for c in range(th.shape[0]):
            th[c] = nominal[c]
        for i in range(P):
            th[idx[i]] = nominal[idx[i]] * m[2 * n + i]
        params_fn(th, pp)
        for j in range(n):
            qd_sign[j] = m[n + j]
        u = st.u_prev[p]
        ekf_model_step(m, u, pp, qd_sign, n, P, ekf.osc, dt, ekf.friction, accel, out0, tau, qdd)
        ekf_jacobian(m, u, pp, th, nominal, idx, n, P, ekf.osc, dt, ekf.friction, accel_jacobian, params_jacobian, F, tau, qdd, jac, dpp, G)
    _filter_plant(predicted, m, cov, q, out0, F, ekf.Q, ekf.fading, ekf.meas_var, n, P, ekf.theta_min, ekf.theta_max, new_mean, new_cov,
                  s_pred, P_pred, FP, nz, nnz, L, Kt)
    m[:] = new_mean
    cov[:, :] = new_cov
    theta = st.theta[p]
    for c in range(theta.shape[0]):
        theta[c] = nominal[c]
    for i in range(P):  # EKFIdentifier.params: the uncertain columns at ratio x nominal
        theta[idx[i]] = nominal[idx[i]] * m[2 * n + i]
    for i in range(P):  # LatentAdaptor.forward_latent: (theta / theta_nominal - 1) / 0.3, 0 where the nominal is 0, float32
        h0[i] = np.float32(0.0) if adaptor.known[i] else np.float32((theta[idx[i]] / adaptor.denominator[i] - 1.0) / 0.3)
    for c in range(adaptor.label.shape[1]):
        h0[P + c] = adaptor.label[p, c]
    generator_plant(h0, 0, net, st.z[p], z_jac, net_scratch)


@njit(cache=True)
def refresh_indirect(p, gen, label, st, work):
    """AdaptiveCGANPolicy's refresh of plant p at its z: Gen(z), dGen/dz of [z, label] (float32) held."""
    h0, out, jac, gen_scratch = work
    hold_generator_at(st.z[p], p, gen, label, st, h0, out, jac, gen_scratch)


@njit(cache=True)
def refresh_scratch_indirect(gen, lz, n_out):
    """The scratch arrays of :func:`refresh_indirect`."""
    return np.empty(gen.dims[0], np.float32), np.empty(n_out), np.empty((n_out, lz)), generator_scratch(gen, lz)


@njit(cache=True)
def indirect_plant_steps(p, k0, k1, log_start, plant, accel, ctl, ekf, adaptor, net, gen, label, refresh_every, q, qd, st, io, phis,
                         params_fn, accel_jacobian, params_jacobian, log, status):
    """Steps k0 .. k1 - 1 of plant ``p`` (see :func:`indirect_steps`)."""
    n = q.shape[1]
    lz, nc, S, T = st.z.shape[1], st.c_hold.shape[2], st.mean.shape[1], st.theta.shape[1]
    friction = plant.friction
    law, eps, ratio, vs = int(friction[0]), friction[1], friction[2], friction[3]
    qp, qdp, pre_p, post_p, logp = q[p], qd[p], plant.pre[p], plant.post[p], log[p]
    qs, qds = seen_state(io, p, qp, qdp)
    work = estimate_scratch(S, n, pre_p.shape[0], T, ekf.idx.shape[0], adaptor.label.shape[1], net)
    gen_work = refresh_scratch_indirect(gen, lz, n * nc)
    act, applied, xd, xdd, xddd, e, d, phi = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.zeros(n), np.empty(nc)
    C, ff, du, ureg, tau, qdd = np.empty((n, nc)), np.empty(n), np.empty((n, lz)), np.empty(n), np.empty(n), np.empty(n)
    nup, u0p, zp, chp, jhp, zhp = st.nu[p], st.u0[p], st.z[p], st.c_hold[p], st.j_hold[p], st.z_hold[p]
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        estimate_plant(k, qs, ekf, adaptor, net, st, p, params_fn, accel, accel_jacobian, params_jacobian, work)
        if k % refresh_every == 0:
            refresh_indirect(p, gen, label, st, gen_work)
        reference_at(plant, p, k, xd, xdd, xddd)
        for j in range(n):
            e[j] = ctl.l1[j] * (qds[j] - xdd[j]) + ctl.l0[j] * (qs[j] - xd[j])  # eq18
        for c in range(nc):
            phi[c] = phis[k - k0, c]
        held_plant(phi, chp, jhp, zp, zhp, C, ff, du)  # eq16, first-order hold
        r = k - log_start
        finite = rise_and_log(k, plant.dt, qs, qds, xd, xdd, e, ff, True, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, nup, u0p, act, ureg, logp, r)
        for j in range(lz):
            logp[r, 1 + 8 * n + j] = zp[j]
        for c in range(T):
            logp[r, 1 + 8 * n + lz + c] = st.theta[p, c]
        if io.true_col >= 0:
            for j in range(n):
                logp[r, io.true_col + j] = qp[j]
        for j in range(n):  # ControlMemory: the command for the next prediction
            st.u_prev[p, j] = act[j]
        actuate(io, p, k, act, applied)
        advance_plant(k, plant, qp, qdp, applied, finite, pre_p, post_p, law, eps, ratio, vs, accel, d, tau, qdd, status, p)
        sense(io, p, k - k0, qp, qdp)


@njit(cache=True, parallel=True)
def indirect_steps(k0, k1, log_start, plant, accel, ctl, ekf, adaptor, net, gen, label, refresh_every, q, qd, st, io, params_fn,
                   accel_jacobian, params_jacobian, log, status):
    """Steps k0 .. k1 - 1 of every plant (its tables ``plant``, a PlantTables, and compiled dynamics ``accel``) under the
    indirect controller (RISE's gains and the reference's harmonics in ``ctl``, a ControlGains; the EKF's ``ekf``, an
    :class:`EKFConstants`; the adaptor's ``adaptor``, an :class:`AdaptorNet`), in place on q, q_dot and the carried
    state ``st`` (an :class:`IndirectState`), the sensor and the actuator between them (``io``, an Instruments); row k - log_start
    of ``log`` (B, L, W) gets step k's entry. The held generator output is refreshed at every multiple of ``refresh_every``
    with the compiled generator ``gen`` on [z_k, ``label``] (per plant, so a plant's numbers do not depend on its batch; at
    the study's 50 plants as fast as torch's GEMMs between kernel calls, and no call per refresh). A plant that leaves the box stops with
    ``status[p]`` = (its step, 1 if the action was not finite else 2). The plants are split over the cores."""
    phis = step_phis(k0, k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in prange(q.shape[0]):
        indirect_plant_steps(p, k0, k1, log_start, plant, accel, ctl, ekf, adaptor, net, gen, label, refresh_every, q, qd, st, io, phis,
                             params_fn, accel_jacobian, params_jacobian, log, status)


@njit(cache=True)
def indirect_steps_serial(k0, k1, log_start, plant, accel, ctl, ekf, adaptor, net, gen, label, refresh_every, q, qd, st, io, params_fn,
                          accel_jacobian, params_jacobian, log, status):
    """:func:`indirect_steps` on one core (one plant: no parallel region to launch)."""
    phis = step_phis(k0, k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in range(q.shape[0]):
        indirect_plant_steps(p, k0, k1, log_start, plant, accel, ctl, ekf, adaptor, net, gen, label, refresh_every, q, qd, st, io, phis,
                             params_fn, accel_jacobian, params_jacobian, log, status)
