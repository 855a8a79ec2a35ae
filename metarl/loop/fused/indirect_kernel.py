"""The indirect approach's closed loop compiled (numba): one pass per plant.

:func:`indirect_steps` runs control steps k0 .. k1 - 1 of a batch of plants under the indirect controller:
the same per-step equations, in the same order, as the module chain
``error -> EKFIdentifier -> LatentAdaptor (psi_w) -> AdaptiveCGANPolicy -> RISE -> ControlMemory``
(metarl/loop/controllers.py) with the compiled EKF of the analytic Jacobian (:mod:`metarl.loop.fused.ekf_kernel`;
the plant constants of the estimate from the plant's ``compiled_kernel_params``), the adaptor MLP
psi_w(theta-hat, C_xd, omega) -> z (eq3.244) in float32 as the torch module, the held generator output (eq16) and
RISE (eq17) of :mod:`metarl.loop.fused.step_kernel`. The arguments are named records: :class:`IndirectLaw` (the
:class:`EKFConstants`, the :class:`AdaptorNet` and the two MLPs), :class:`IndirectState`, with the call's
:class:`~metarl.loop.fused.step_kernel.Chunk`, the plant's :class:`~metarl.loop.fused.step_kernel.PlantTables` and
:class:`~metarl.envs.compiled_step.PlantState`, the controller's :class:`~metarl.loop.fused.step_kernel.ControlGains`
(RISE's part, the generator's label and refresh, the log's columns) and the plant's
:class:`~metarl.envs.compiled_step.StepModel`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from metarl.loop.fused.ekf_kernel import (
    FilterScratch,
    JacobianScratch,
    _filter_plant,
    ekf_jacobian,
    ekf_model_step,
    filter_scratch,
    jacobian_scratch,
)
from metarl.loop.fused.generator_kernel import PackedGenerator, generator_plant, generator_scratch
from metarl.loop.fused.instruments import actuate, seen_state, sense
from metarl.loop.fused.law_kernels import held_plant
from metarl.loop.fused.step_kernel import (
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
    kernel_params: object
    """the model plant's compiled_kernel_params (a cfunc: the kernel constants pp of a parameter row)"""
    accel: object
    """its compiled_accel"""
    accel_jacobian: object
    """its compiled_accel_jacobian"""
    params_jacobian: object
    """its compiled_kernel_params_jacobian"""


class AdaptorNet(NamedTuple):
    """The indirect adaptor psi_w (LatentAdaptor) but its MLP (a PackedGenerator of std 1, mean 0, passed beside it:
    numba's parallel loops take no record nested in a record): the inputs that do not change."""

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


class IndirectLaw(NamedTuple):
    """The indirect controller's records but RISE's (ControlGains), for :func:`indirect_steps`."""

    ekf: EKFConstants
    """the EKF identifier's constants and model"""
    adaptor: AdaptorNet
    """the adaptor psi_w's inputs"""
    net: PackedGenerator
    """its MLP (std 1, mean 0)"""
    gen: PackedGenerator
    """the CGAN's generator (the held feedforward's refreshes)"""


class EstimateScratch(NamedTuple):
    """The scratch arrays of :func:`estimate_plant` (:func:`estimate_scratch` makes them)."""

    model_out: np.ndarray
    """(S,) the model's prediction s'"""
    qd_sign: np.ndarray
    """(n,) the velocity the dry friction's sgn is held at"""
    F: np.ndarray
    """(S, S) ds'/ds"""
    theta: np.ndarray
    """(T,) the parameter row at the estimate"""
    pp: np.ndarray
    """(K,) its kernel constants"""
    h0: np.ndarray
    """(P + L,) float32 the adaptor MLP's input"""
    z_jac: np.ndarray
    """(l_z, 0) the MLP's (empty) tangents"""
    net: tuple
    """generator_scratch's arrays for the MLP"""
    jacobian: JacobianScratch
    """ekf_jacobian's (and ekf_model_step's)"""
    filt: FilterScratch
    """the propagation's and correction's"""


@njit(cache=True)
def estimate_scratch(S, n, K, T, P, L, net):
    """The scratch arrays of :func:`estimate_plant`: S states, n joints, K kernel constants, T parameters, P ratios, an
    L-wide label."""
    return EstimateScratch(
        np.empty(S),
        np.empty(n),
        np.empty((S, S)),
        np.empty(T),
        np.empty(K),
        np.empty(P + L, np.float32),
        np.empty((net.dims[net.dims.shape[0] - 1], 0)),
        generator_scratch(net, 0),
        jacobian_scratch(n, K, T),
        filter_scratch(S, n),
    )


@njit(cache=True)
def estimate_plant(k, q, ekf, adaptor, net, st, p, work):
    """The EKF step of plant p at step k (the prior at k = 0, else the prediction with the last control and the
    analytic Jacobian; then the correction by y = q) and z = psi_w(theta-hat) (eq3.244) of the MLP ``net``, into ``st``;
    ``work`` an :class:`EstimateScratch`."""
    out0, qd_sign, F, th, pp, h0 = work.model_out, work.qd_sign, work.F, work.theta, work.pp, work.h0
    jw, filt = work.jacobian, work.filt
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
        for c in range(th.shape[0]):
            th[c] = nominal[c]
        for i in range(P):
            th[idx[i]] = nominal[idx[i]] * m[2 * n + i]
        ekf.kernel_params(th, pp)
        for j in range(n):
            qd_sign[j] = m[n + j]
        u = st.u_prev[p]
        ekf_model_step(m, u, pp, qd_sign, ekf, out0, jw.tau, jw.qdd)
        ekf_jacobian(m, u, pp, th, nominal, ekf, F, jw)
    _filter_plant(predicted, m, cov, q, out0, F, ekf, filt)
    m[:] = filt.new_mean
    cov[:, :] = filt.new_cov
    theta = st.theta[p]
    for c in range(theta.shape[0]):
        theta[c] = nominal[c]
    for i in range(P):  # EKFIdentifier.params: the uncertain columns at ratio x nominal
        theta[idx[i]] = nominal[idx[i]] * m[2 * n + i]
    for i in range(
        P
    ):  # LatentAdaptor.forward_latent: (theta / theta_nominal - 1) / 0.3, 0 where the nominal is 0, float32
        h0[i] = (
            np.float32(0.0) if adaptor.known[i] else np.float32((theta[idx[i]] / adaptor.denominator[i] - 1.0) / 0.3)
        )
    for c in range(adaptor.label.shape[1]):
        h0[P + c] = adaptor.label[p, c]
    generator_plant(h0, 0, net, st.z[p], work.z_jac, work.net)


@njit(cache=True)
def _indirect_plant_steps(p, chunk, phis, plant, model, ctl, ekf, adaptor, net, gen, x, st, io):
    """Steps chunk.k0 .. chunk.k1 - 1 of plant ``p`` (see :func:`indirect_steps`; ``phis`` (k1 - k0, n_c) the TFS kernel
    at those steps)."""
    n = x.q.shape[1]
    lz, nc, S, T = st.z.shape[1], st.c_hold.shape[2], st.mean.shape[1], st.theta.shape[1]
    k0, k1, log_start, _, log, status = chunk
    at = plant_at(plant, model, x, p)
    seen = seen_state(io, p, at.x)
    work = estimate_scratch(S, n, at.pre.shape[0], T, ekf.idx.shape[0], adaptor.label.shape[1], net)
    gen_work = hold_scratch(gen, lz, n * nc)
    # per-plant views made once (a view per step costs a reference count, shared by the threads)
    own = IndirectState(
        st.nu[p],
        st.u0[p],
        st.mean[p],
        st.cov[p],
        st.u_prev[p],
        st.theta[p],
        st.z[p],
        st.c_hold[p],
        st.j_hold[p],
        st.z_hold[p],
    )
    rise, label = rise_at(own.nu, own.u0), ctl.label[p]
    logp, cols = log[p], log_offsets_of(ctl.log)
    ref, applied, phi = reference_point(n), np.empty(n), np.empty(nc)
    C, du = np.empty((n, nc)), np.empty((n, lz))
    q, qd, xd, xd_dot, e = seen.q, seen.qd, ref.xd, ref.xd_dot, rise.e
    for k in range(k0, k1):
        if status[p, 1] != 0:
            break
        estimate_plant(k, q, ekf, adaptor, net, st, p, work)
        if k % ctl.refresh_every == 0:  # AdaptiveCGANPolicy's refresh at this z
            hold_generator_at(own.z, label, gen, own, gen_work)
        reference_at(plant, p, k, ref)
        for j in range(n):
            e[j] = ctl.l1[j] * (qd[j] - xd_dot[j]) + ctl.l0[j] * (q[j] - xd[j])  # eq18
        for c in range(nc):
            phi[c] = phis[k - k0, c]
        held_plant(phi, own.c_hold, own.j_hold, own.z, own.z_hold, C, rise.ff, du)  # eq16, first-order hold
        r = k - log_start
        finite = rise_plant(k, ctl.kp, ctl.ki, ctl.kb, ctl.zero_u0, True, rise)
        log_tracking(k, r, plant.dt, seen, ref, rise, logp, cols)
        for j in range(lz):
            logp[r, cols.z + j] = own.z[j]
        for c in range(T):
            logp[r, cols.theta + c] = own.theta[c]
        if cols.true_x >= 0:
            for j in range(n):
                logp[r, cols.true_x + j] = at.x.q[j]
        for j in range(n):  # ControlMemory: the command for the next prediction
            own.u_prev[j] = rise.act[j]
        actuate(io, p, k, rise.act, applied)
        advance_plant(k, plant, at, applied, finite, status)
        sense(io, p, k - k0, at.x)


@njit(cache=True, parallel=True)
def _indirect_steps(chunk, plant, model, ctl, ekf, adaptor, net, gen, x, st, io):
    """:func:`indirect_steps`' plants split over the cores (its records one by one: numba's parallel loops take no
    record nested in a record)."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in prange(x.q.shape[0]):
        _indirect_plant_steps(p, chunk, phis, plant, model, ctl, ekf, adaptor, net, gen, x, st, io)


@njit(cache=True)
def _indirect_steps_serial(chunk, plant, model, ctl, ekf, adaptor, net, gen, x, st, io):
    """:func:`_indirect_steps` on one core."""
    phis = step_phis(chunk.k0, chunk.k1, plant.dt, ctl.omega, ctl.n_u, st.c_hold.shape[2])
    for p in range(x.q.shape[0]):
        _indirect_plant_steps(p, chunk, phis, plant, model, ctl, ekf, adaptor, net, gen, x, st, io)


@njit(cache=True)
def indirect_steps(chunk, plant, model, ctl, law, x, st, io):
    """The steps of ``chunk`` (a Chunk) of every plant (its tables ``plant``, a PlantTables, and its dynamics ``model``,
    a StepModel) under the indirect controller (RISE's gains, the reference's harmonics, the generator's label and
    refresh interval and the log's columns in ``ctl``, a ControlGains; the EKF, the adaptor and the generator in
    ``law``, an :class:`IndirectLaw`), in place on the plants' state ``x`` (a PlantState) and the controller's ``st``
    (an :class:`IndirectState`), the sensor and the actuator between them (``io``, an Instruments); row k - log_start of
    ``chunk.log`` (B, L, W) gets step k's entry. The held generator output is refreshed at every multiple of
    ``ctl.refresh_every`` with the compiled generator ``law.gen`` on [z_k, ``ctl.label``] (per plant, so a plant's
    numbers do not depend on its batch; at the study's 50 plants as fast as torch's GEMMs between kernel calls, and no
    call per refresh). A plant that leaves the box stops with ``chunk.status[p]`` = (its step, 1 if the action was not
    finite else 2). The plants are split over the cores."""
    _indirect_steps(chunk, plant, model, ctl, law.ekf, law.adaptor, law.net, law.gen, x, st, io)


@njit(cache=True)
def indirect_steps_serial(chunk, plant, model, ctl, law, x, st, io):
    """:func:`indirect_steps` on one core (one plant: no parallel region to launch)."""
    _indirect_steps_serial(chunk, plant, model, ctl, law.ekf, law.adaptor, law.net, law.gen, x, st, io)
