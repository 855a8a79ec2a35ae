"""Closed loops of an analytic plant, fused: ``engine="fused"``.

:func:`metarl.loop.rollout.run_closed_loop` steps the TorchRL module chain of a controller and the
env once per control period: some 150 small tensor operations and kernel calls per step, whose
Python overhead is most of a step's cost for a few plants (PERFORMANCE.md).
:class:`FusedFeedforwardLoop` runs the same closed loop (the direct Meta-RL controller of
``policy_chain("direct_paper", ...)``, or RISE alone, on the analytic model (backend torch or compiled) of any plant
with a
``compiled_accel``: the manipulator, or a plant of your own) with every control step compiled:
:func:`metarl.loop.fused.feedforward_kernel.feedforward_steps` advances each plant over a chunk of periods. The
generator and its Jacobian are refreshed every ``generator_refresh`` periods: for fewer than
GENERATOR_BELOW plants inside the kernel (the compiled generator, as CompiledCGAN runs it), for
more here with the torch CGAN, for the whole batch, between kernel calls. The modules are built first (so every
gain and shape is checked as for the module chain) and their constants are what the kernel
uses; the log has the module chain's keys and layout and is tested equal to it.

What it does not cover raises before any work: other controllers, the MuJoCo backend, plants
without a compiled_accel, injected faults, the adaptive-beta RISE. direct_paper's replay history is read from the
kernel's replay slots (metarl.loop.fused.replay_history).
"""

from __future__ import annotations

import importlib
import math
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.data.replay import ReplayHistory
from metarl.data.steady_state import pad_harmonics
from metarl.envs import SimulationDiverged, TrackingEnv
from metarl.envs.compiled_step import PlantState, StepModel, friction_constants, step_model
from metarl.loop.controllers import policy_chain
from metarl.loop.fused.engine import choose_engine
from metarl.loop.fused.feedforward_kernel import (
    FeedforwardState,
    feedforward_steps,
    feedforward_steps_serial,
    latent_at,
)
from metarl.loop.fused.generator import GENERATOR_BELOW, CompiledCGAN
from metarl.loop.fused.generator_kernel import PackedGenerator
from metarl.loop.fused.instruments import Instruments, instruments, noise_draws
from metarl.loop.fused.replay_history import add_recorded_points, history_chunk
from metarl.loop.fused.step_kernel import Chunk, ControlGains, LogOffsets, PlantTables
from metarl.loop.registry import CONTROLLERS, cgan_controllers
from metarl.loop.rollout import ChunkedLog, RunOptions, closed_loop_run, run_options
from metarl.modules.cgan_policy import AdaptiveCGANPolicy, CGANPolicy
from metarl.modules.error import FilteredError
from metarl.modules.meta_rl import AdaptorUpdate, CriticUpdate, LatentFromAdaptor
from metarl.modules.oracle import InverseDynamicsFeedforward
from metarl.modules.rise import RISE
from metarl.modules.rise_nn import NNFeedforward

COMPILED_Z_LAWS = (
    "eq4.14",
    "gradient",
)  # the latent laws law_kernels.latent_plant implements (a new law runs the module chain)


def has_analytic_jacobian(plant) -> bool:
    """Whether ``plant`` gives the fused EKF its Jacobian analytically (docs/adding_a_plant.md)."""
    return plant.compiled_accel_jacobian is not None and plant.compiled_kernel_params_jacobian is not None


class LogColumn(NamedTuple):
    """One logged quantity in a row of the kernel's log."""

    key: tuple | str
    width: int


def log_layout(n: int, lz: int) -> list[LogColumn]:
    """The columns of one row of the kernel's log, in order."""
    return [
        LogColumn(k, w)
        for k, w in (
            (keys.TIME, 1),
            (keys.POS, n),
            (keys.VEL, n),
            (keys.REF_POS, n),
            (keys.REF_VEL, n),
            (keys.ACTION, n),
            (keys.FF_U, n),
            (keys.REG_U, n),
            (keys.REG_E, n),
            (keys.LATENT_Z, lz),
            (keys.CRITIC_VALUE, 1),
            (keys.CRITIC_REWARD, 1),
            (keys.CRITIC_TD, 1),
            (keys.REPLAY_LAMBDA_MIN, 1),
        )
    ]


LOG_FIELDS = {
    keys.TIME: "t",
    keys.POS: "x",
    keys.VEL: "x_dot",
    keys.REF_POS: "x_d",
    keys.REF_VEL: "x_d_dot",
    keys.ACTION: "u",
    keys.FF_U: "u_ff",
    keys.REG_U: "u_reg",
    keys.REG_E: "e",
    keys.LATENT_Z: "z",
    keys.CRITIC_VALUE: "value",
    keys.CRITIC_REWARD: "reward",
    keys.CRITIC_TD: "delta",
    keys.REPLAY_LAMBDA_MIN: "lambda_min",
    keys.EKF_THETA: "theta",
    keys.SLI_THETA: "theta",
    keys.REG_BETA: "beta",
    keys.PLANT_POS: "true_x",
}
"""the log keys a kernel writes, by their field of metarl.loop.fused.step_kernel.LogOffsets"""
assert set(LOG_FIELDS.values()) == set(LogOffsets._fields)


def column_slices(layout: list[LogColumn]) -> dict:
    """Each key's columns (a slice) in a row of ``layout``."""
    out, c = {}, 0
    for key, w in layout:
        out[key] = slice(c, c + w)
        c += w
    return out


def log_offsets(layout: list[LogColumn]) -> np.ndarray:
    """Where a kernel writes each quantity in a row of ``layout``: the first column of each field of
    metarl.loop.fused.step_kernel.LogOffsets, in its order (-1: not in the layout), as ControlGains.log carries it."""
    first = dict.fromkeys(LogOffsets._fields, -1)
    for key, cols in column_slices(layout).items():
        if key in LOG_FIELDS:
            first[LOG_FIELDS[key]] = cols.start
    return np.array(list(first.values()), dtype=np.int64)


class ControllerConstants:
    """What the compiled control step (metarl.loop.fused.feedforward_kernel.feedforward_control) takes from the built
    modules: ``gains``, a :class:`~metarl.loop.fused.step_kernel.ControlGains` record (its log's columns those of
    :func:`log_layout`), and the sizes (l_z, l_c, n_c, p). Without the adaptive modules (RISE alone) the critic and
    latent parts are placeholders of size 1 that the step does not read."""

    def __init__(
        self,
        error: FilteredError,
        rise: RISE,
        latent: LatentFromAdaptor | None,
        critic: CriticUpdate | None,
        adaptor: AdaptorUpdate | None,
        cgan,
        batch: int,
        omega: float,
        fixed_z: np.ndarray | None = None,
    ):
        n = error.lambda0.shape[0]
        self.beta0 = 0.0  # beta-hat(0) of an adaptive beta (with_external_feedforward)
        err, ris = error.kernel_constants(), rise.kernel_constants()
        rise_gains = dict(kp=float(ris.kp), ki=float(ris.ki), kb=float(ris.kb), zero_u0=bool(ris.zero_initial_control))
        if fixed_z is not None:  # a fixed z (cgan_*): the held Gen(z) from the start, no adaptor (w = 0: z = z(0))
            self.lz, self.lc, self.nc, self.p = fixed_z.shape[1], 1, 2 * cgan.n_u + 1, 0
            self.gains = ControlGains(
                err.lambda0,
                err.lambda1,
                np.ascontiguousarray(fixed_z),
                True,
                math.inf,
                float(omega),
                int(cgan.n_u),
                **rise_gains,
                gamma_t=np.zeros((5 * n, 1)),
                q_w=np.ones(n),
                r_w=np.ones(n),
                gamma=1.0,
                eta_v=1.0,
                p_size=0,
                rec_every=1,
                mon_every=1,
                residual=True,
                cols=np.zeros((1, n)),
                eta_w=1.0,
                has_ff=True,
                adaptive=False,
                log=log_offsets(log_layout(n, self.lz)),
            )
            return
        if latent is None:
            self.lz, self.lc, self.nc, self.p = 1, 1, 1, 0
            self.gains = ControlGains(
                err.lambda0,
                err.lambda1,
                np.zeros((batch, 1)),
                True,
                math.inf,
                float(omega),
                0,
                **rise_gains,
                gamma_t=np.zeros((5 * n, 1)),
                q_w=np.ones(n),
                r_w=np.ones(n),
                gamma=1.0,
                eta_v=1.0,
                p_size=0,
                rec_every=1,
                mon_every=1,
                residual=True,
                cols=np.zeros((1, n)),
                eta_w=1.0,
                has_ff=False,
                adaptive=False,
                log=log_offsets(log_layout(n, self.lz)),
            )
            return
        lat, crit, adapt = latent.kernel_constants(), critic.kernel_constants(), adaptor.kernel_constants()
        self.lz, self.lc, self.nc, self.p = cgan.cfg.latent_dim, crit.features, 2 * cgan.n_u + 1, crit.replay_size
        self.gains = ControlGains(
            err.lambda0,
            err.lambda1,
            lat.z_init,
            bool(lat.eq414),
            float(lat.bound),
            float(omega),
            int(cgan.n_u),
            **rise_gains,
            gamma_t=crit.gamma_T,
            q_w=crit.q,
            r_w=crit.r,
            gamma=float(crit.gamma),
            eta_v=float(crit.eta_v),
            p_size=int(crit.replay_size),
            rec_every=int(crit.record_every),
            mon_every=int(crit.monitor_every),
            residual=bool(crit.residual),
            cols=adapt.columns,
            eta_w=float(adapt.eta_w),
            has_ff=True,
            adaptive=True,
            log=log_offsets(log_layout(n, self.lz)),
        )

    def with_external_feedforward(self, nn: NNFeedforward | None, rise: RISE) -> None:
        """The baseline's RISE-NN feedforward ``nn`` and adaptive beta (logged where the layout has keys.REG_BETA), or
        (``nn`` None) the oracle's: the caller's table."""
        if nn is None:
            self.gains = self.gains._replace(table_ff=True)
            return
        c = nn.cfg
        self.gains = self.gains._replace(
            nn_features=True,
            nn_v=np.ascontiguousarray(nn.V.numpy()),
            nn_scale=np.ascontiguousarray(nn.scale.numpy()),
            nn_rate=float(c.weight_rate),
            nn_leak=float(c.leakage),
            nn_bound=float(c.weight_bound),
            beta_rate=float(rise.cfg.beta_rate),
        )
        self.beta0 = float(rise.cfg.beta)

    def initial_state(self, batch: int, n: int) -> FeedforwardState:
        """The carried state, all zeros (as direct_paper_state, rise_state, adaptive_cgan_state and nn_state start;
        beta-hat at beta)."""
        B, lz, lc, nc, p = batch, self.lz, self.lc, self.nc, max(self.p, 1)
        zeros = lambda *s: np.zeros((B, *s))  # noqa: E731
        return FeedforwardState(
            nu=zeros(n),
            u0=zeros(n),
            v=zeros(lc),
            a_prev=zeros(lc),
            b=zeros(lc),
            M=zeros(lc, lc),
            lam=zeros(1),
            count=zeros(1),
            w=zeros(lz, n),
            integral=zeros(lz),
            e0=zeros(n),
            c_hold=zeros(n, nc),
            j_hold=zeros(n, nc, lz),
            z_hold=zeros(lz),
            ra=zeros(p, lc),
            rg=zeros(p, lc),
            rad=zeros(p, lc),
            rr=zeros(p),
            W=zeros(self.gains.nn_v.shape[1] + 1, n),
            beta=np.full((B, 1), self.beta0),
        )


def label_for(cgan, coeffs: torch.Tensor, omega: float, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The generator's label for a reference's TFS coefficients (padded to the CGAN's harmonics) and omega, per
    plant."""
    x_coeffs = coeffs.expand(batch, -1, -1)
    if x_coeffs.shape[-1] != 2 * cgan.n_x + 1:
        x_coeffs = pad_harmonics(x_coeffs, cgan.n_x)
    return x_coeffs, torch.full((batch,), omega, dtype=torch.float64)


def refresh(
    cgan,
    ctl: ControllerConstants,
    k: int,
    plant: PlantTables,
    q: np.ndarray,
    qd: np.ndarray,
    state: FeedforwardState,
    x_coeffs,
    omega,
) -> None:
    """AdaptiveCGANPolicy's refresh at step k: Gen(z_k) and dGen/dz(z_k) at this step's z (of the (q, q_dot) the
    controller sees), held in ``state``."""
    z = latent_at(k, plant, PlantState(q, qd), ctl.gains, state)
    C, J = cgan.generate_with_jacobian(torch.from_numpy(z), x_coeffs, omega)
    state.c_hold[:], state.j_hold[:], state.z_hold[:] = C.numpy(), J.numpy(), z


def inverse_dynamics_table(
    oracle: InverseDynamicsFeedforward, env: TrackingEnv, plant: PlantTables, start: int, L: int
) -> np.ndarray:
    """(B, L, n) the oracle's feedforward at steps start .. start + L - 1, as the chain computes it from each step's
    observation: x_d and its derivatives, the true parameters (the payload's from the observation after its step on, one
    step after the plant's) and the disturbance."""
    B, n = env.batch_size[0], env.plant.n_dof
    steps = np.arange(start, start + L)
    if plant.ref.shape[0] > 0:
        ref = torch.from_numpy(plant.ref[start : start + L]).expand(B, -1, -1, -1)
    else:
        ref = torch.einsum(
            "bnk,lrk->blrn", torch.from_numpy(plant.coeffs), torch.from_numpy(plant.phi[start : start + L])
        )
    pre = env.params
    loaded = torch.from_numpy(steps > plant.load_step) if plant.load_step >= 0 else torch.zeros(L, dtype=torch.bool)
    params = (
        torch.where(loaded[None, :, None], env.events.loaded(pre)[:, None, :], pre[:, None, :])
        if bool(loaded.any())
        else pre[:, None, :].expand(-1, L, -1)
    )
    dist = (
        torch.from_numpy(plant.dist[steps * plant.substeps]).expand(B, -1, -1)
        if plant.dist.shape[0]
        else torch.zeros(B, L, n, dtype=torch.float64)
    )
    flat = lambda x: x.reshape(B * L, x.shape[-1])  # noqa: E731
    with torch.no_grad():
        u = oracle(flat(ref[:, :, 0]), flat(ref[:, :, 1]), flat(ref[:, :, 2]), flat(params), flat(dist))
    return np.ascontiguousarray(u.reshape(B, L, n).numpy())


def plant_tables(env: TrackingEnv) -> PlantTables:
    """The kernels' record of ``env``'s steps, tables and bounds (its reference shared, or one per plant)."""
    tables = env.kernel_tables()
    pre = env.plant.kernel_params(env.params)
    post = env.plant.kernel_params(env.events.loaded(env.params)) if tables.load_step >= 0 else pre
    c = env.cfg
    return PlantTables(
        float(env.dt),
        int(c.substeps),
        tables.ref,
        tables.coeffs,
        tables.phi,
        tables.dist,
        int(tables.load_step),
        pre,
        post,
        float(c.max_position),
        float(c.max_velocity),
    )


def plant_model(env: TrackingEnv) -> StepModel:
    """The kernels' record of ``env``'s plant step: its compiled_accel, the integration step dt / substeps, the friction
    law (a record of its own beside PlantTables: numba types a record holding a cfunc in Python at every call)."""
    c = env.cfg
    return step_model(env.plant.compiled_accel, float(env.dt / c.substeps), friction_constants(c.friction))


def with_true_positions(layout: list[LogColumn], env: TrackingEnv) -> tuple[list[LogColumn], Instruments]:
    """The layout with the true positions last when a sensor is on (the chain logs them as ("plant", "x")), and the
    record of the env's sensor and actuator (after its reset)."""
    if env.sensor is not None:
        layout = [*layout, LogColumn(keys.PLANT_POS, env.plant.n_dof)]
    return layout, instruments(env)


def generator_record(cgan, x_coeffs, omega) -> tuple[PackedGenerator, np.ndarray]:
    """The compiled generator and its label (B, label_dim), float32 as CGAN.generator_input, for the kernel's
    refreshes."""
    lz = cgan.cfg.latent_dim
    label = cgan.generator_input(torch.zeros(x_coeffs.shape[0], lz, dtype=torch.float64), x_coeffs, omega)[:, lz:]
    return cgan.packed, np.ascontiguousarray(label.numpy())


NO_GENERATOR = PackedGenerator(
    np.zeros(1, np.float32),
    np.zeros(1, np.float32),
    np.ones(2, np.int64),
    0.0,
    np.zeros(1, np.float32),
    np.zeros(1, np.float32),
)  # RISE alone: the kernel's generator argument, never read


ADAPTIVE_KEYS = (
    keys.FF_U,
    keys.LATENT_Z,
    keys.CRITIC_VALUE,
    keys.CRITIC_REWARD,
    keys.CRITIC_TD,
    keys.REPLAY_LAMBDA_MIN,
)  # not logged by RISE alone
FIXED_Z_KEYS = (keys.FF_U, keys.LATENT_Z)  # logged by a fixed-z controller (of ADAPTIVE_KEYS)


def chain_modules(controller: str, env: TrackingEnv, cfg, problems: list[str]) -> dict:
    """The modules of ``policy_chain(controller, env, cfg)`` by type (built first: every gain and shape checked as for
    the chain), after refusing the ``problems`` (what the fused loop cannot run) with a clear error."""
    if problems:
        raise ValueError("engine=fused cannot run this closed loop: " + "; ".join(problems) + "; use engine=modules")
    policy, _ = policy_chain(controller, env, cfg)
    return {type(m.module): m.module for m in policy.module}


class FusedLoop:
    """What every fused loop shares: the episode in whole-chunk kernel calls, and the stopped plants held or raised as
    the env's on_divergence says (as the module chain does). A subclass sets ``self.env`` and defines ``run``."""

    def _run_whole_chunks(
        self, kernel, layout, io, q, qd, status, log_keys, desc, progress, partial_log_path, log_every, on_chunk, chunk
    ) -> TensorDict:
        """The episode in chunks of ``chunk`` steps, each one ``kernel(k0, k1, io, buf)`` call of a kernel that runs the
        whole chunk (its noise drawn first), the stopped plants handled and the chunk's log kept: the loops of their
        own."""
        env = self.env
        B, T = env.batch_size[0], env.n_steps
        width = sum(w for _, w in layout)
        wanted = [key for key in log_keys if any(key == k for k, _ in layout)]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        k = 0
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:
            while k < T:
                start, L = k, min(chunk, T - k)
                k1 = start + L
                buf = np.empty((B, L, width))
                io = noise_draws(env, io, L)
                kernel(k, k1, io, buf)
                self._stopped(status, buf, start, k, k1, layout, record, q, qd)
                bar.update(k1 - k)
                k = k1
                record.add_chunk(log_columns(buf, layout, wanted))
        return record.result()

    def _stopped(self, status, buf, start, k, k1, layout, record, q, qd) -> None:
        """After a kernel call over steps k .. k1 - 1: the plants that stopped, held or raised as the env's
        on_divergence says."""
        if status[:, 1].any():
            if self.env.cfg.on_divergence == "hold":
                self._hold(status, buf, start, k, k1, layout, q, qd)
            else:
                self._diverged(status, buf, start, layout, record, q, qd)

    def _hold(self, status, buf, start, k, k1, layout, q, qd) -> None:
        """on_divergence="hold": mark each plant that stopped (the env's diverged_at and divergence, as the
        env does) and write NaN into its log rows after the failing step (a stopped plant's rows are not written), their
        time column kept: the metrics' windows (rms_<t0>_<t1>) count the held plant's samples, as the env's log has
        them."""
        env, cols = self.env, column_slices(layout)
        u, time_col = cols[keys.ACTION], cols[keys.TIME].start
        for p in np.flatnonzero(status[:, 1]):
            kd = int(status[p, 0])
            if p not in env.divergence:
                t = (kd + 1) * env.dt
                what = "the action is not finite" if status[p, 1] == 1 else "the plant state diverged"
                env.divergence[int(p)] = {
                    "t": t,
                    "what": what,
                    "x": q[p].tolist(),
                    "x_dot": qd[p].tolist(),
                    "u": buf[p, kd - start, u].tolist() if kd >= start else [],
                }
                env.diverged_at[p] = t
            a, b = max(kd + 1, k), k1
            buf[p, a - start : b - start] = np.nan
            buf[p, a - start : b - start, time_col] = (
                np.arange(a, b) * env.dt
            )  # the time column, as the kernel writes it

    def _diverged(self, status, buf, start, layout, record, q, qd) -> None:
        """Keep the log up to the first failing step (its entry holds the control that diverged) and
        raise SimulationDiverged as TrackingEnv does."""
        failed = status[:, 1] != 0
        kd = int(status[failed, 0].min())
        plants = [p for p in range(status.shape[0]) if failed[p] and status[p, 0] == kd][:4]
        record.add_chunk(log_columns(buf[:, : kd - start + 1], layout, record.keys))
        if status[plants[0], 1] == 1:
            u = column_slices(layout)[keys.ACTION]
            what, shown = "the action is not finite", {"u": buf[plants, kd - start, u].tolist()}
        else:
            what, shown = "the plant state diverged", {"x": q[plants].tolist(), "x_dot": qd[plants].tolist()}
        t = (kd + 1) * self.env.dt
        raise SimulationDiverged(
            f"simulation diverged at t = {t:.4f} s: {what} (plants {plants}); state {shown}", t, shown
        )


class FusedFeedforwardLoop(FusedLoop):
    """RISE with a feedforward of fixed form (``policy_chain(controller, env, cfg)``) and ``env`` as one compiled loop:
    RISE alone, the CGAN at a fixed z, the RISE-NN baseline, an inverse-dynamics model (the oracle's, nominal_id's) or
    direct_paper's adaptive CGAN (metarl.loop.fused.feedforward_kernel); the plant steps by its own
    ``compiled_accel``."""

    @staticmethod
    def unsupported(env: TrackingEnv, cfg, controller: str) -> list[str]:
        """What this loop cannot run beyond :func:`fused_unsupported`'s common rules."""
        problems = []
        if controller == "direct_paper" and cfg.direct_paper.z_law not in COMPILED_Z_LAWS:
            problems.append(
                f"it has the z laws {COMPILED_Z_LAWS} only (got direct_paper.z_law={cfg.direct_paper.z_law!r})"
            )
        if controller == "direct_paper" and cfg.direct_paper.probe_std > 0:
            problems.append("it has no probing noise (got direct_paper.probe_std > 0)")
        return problems

    def __init__(self, env: TrackingEnv, cfg, controller: str = "direct_paper"):
        found = chain_modules(controller, env, cfg, fused_unsupported(controller, env, cfg, loop=FusedFeedforwardLoop))
        self.env, self.adaptive = env, controller == "direct_paper"
        self.error, self.rise = found[FilteredError], found[RISE]
        self.latent, self.policy = found.get(LatentFromAdaptor), found.get(AdaptiveCGANPolicy)
        self.critic, self.adaptor = found.get(CriticUpdate), found.get(AdaptorUpdate)
        self.fixed = found.get(CGANPolicy)  # a fixed z: its Gen(z) once, held
        self.nn, self.oracle = (
            found.get(NNFeedforward),
            found.get(InverseDynamicsFeedforward),
        )  # the baseline's, the oracle's feedforward
        # the refreshes' generator: the compiled pass for a few plants
        self.cgan = CompiledCGAN.of(self.policy.cgan) if self.adaptive else None

    def run(
        self, options: RunOptions | None = None, replay_history: ReplayHistory | None = None, **overrides
    ) -> TensorDict:
        """The episode from a reset; the same contract as :func:`metarl.loop.rollout.run_closed_loop`. A
        ``replay_history`` gets what direct_paper's replay was offered and held, as the module chain's critic keeps it
        (metarl.loop.fused.replay_history)."""
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env = self.env
        env.reset()
        B, n, T = env.batch_size[0], env.plant.n_dof, env.n_steps
        cgan, R = self.cgan, (self.policy.refresh_every if self.adaptive else T + 1)
        plant = plant_tables(env)
        fixed = self.fixed
        ctl = ControllerConstants(
            self.error,
            self.rise,
            self.latent,
            self.critic,
            self.adaptor,
            fixed.cgan if fixed else cgan,
            B,
            float(env.reference.omega),
            fixed.z_init.expand(B, -1).numpy() if fixed else None,
        )
        q, qd = env.backend.q.numpy().copy(), env.backend.qd.numpy().copy()
        layout = log_layout(n, ctl.lz)
        if self.nn is not None or self.oracle is not None:
            if self.nn is not None:  # beta-hat's column
                layout.append(LogColumn(keys.REG_BETA, 1))
            ctl.with_external_feedforward(self.nn, self.rise)
        state = ctl.initial_state(B, n)
        if fixed:  # CGANPolicy's Gen(z(0)), held (its Jacobian 0): u_ff = Gen(z(0)) Phi(t) (eq16)
            x_coeffs, omega = label_for(fixed.cgan, env.reference.coeffs, env.reference.omega, B)
            with torch.no_grad():
                state.c_hold[:] = (
                    fixed.cgan.generate(fixed.z_init.expand(B, -1), x_coeffs, omega).to(torch.float64).numpy()
                )
            state.z_hold[:] = ctl.gains.z_init
        status = np.zeros((B, 2), dtype=np.int64)
        gen, label, in_kernel = NO_GENERATOR, np.zeros((B, 1), np.float32), False
        if self.adaptive:
            x_coeffs, omega = label_for(cgan, env.reference.coeffs, env.reference.omega, B)
            in_kernel = (
                B < GENERATOR_BELOW and cgan.compiles
            )  # the compiled generator, as CompiledCGAN chooses: one kernel call per chunk
            if in_kernel:
                gen, label = generator_record(cgan, x_coeffs, omega)
        layout, io = with_true_positions(layout, env)
        width = sum(w for _, w in layout)
        logged = (
            ADAPTIVE_KEYS
            if self.adaptive
            else FIXED_Z_KEYS
            if fixed
            else (keys.FF_U,)
            if self.nn is not None or self.oracle is not None
            else ()
        )
        wanted = [
            key for key in log_keys if any(key == k for k, _ in layout) and (key in logged or key not in ADAPTIVE_KEYS)
        ]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        seen_q, seen_qd = (io.qm, io.vm) if io.sensing else (q, qd)  # what the controller sees (the refreshes' z)
        gains = ctl.gains._replace(refresh_every=R if in_kernel else 0, label=label, log=log_offsets(layout))
        x, model = PlantState(q, qd), plant_model(env)
        steps = feedforward_steps if B > 1 else feedforward_steps_serial  # one plant: no parallel region to launch
        history = replay_history if self.adaptive and gains.p_size > 0 else None
        if history is not None:
            chunk, lam_col = history_chunk(chunk, gains), column_slices(layout)[keys.REPLAY_LAMBDA_MIN].start
        ff_table = np.zeros((B, 0, n))  # the oracle's feedforward, per chunk
        k = 0
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:
            while k < T:
                start, L = k, min(chunk, T - k)
                buf = np.empty((B, L, width))
                while k < start + L:
                    if self.adaptive and not in_kernel and k % R == 0:
                        refresh(cgan, ctl, k, plant, seen_q, seen_qd, state, x_coeffs, omega)
                    k1 = (
                        start + L if in_kernel else min((k // R + 1) * R, start + L)
                    )  # RISE alone: R = T + 1, the chunk
                    io = noise_draws(env, io, k1 - k)
                    if (
                        self.oracle is not None and k == start
                    ):  # the chunk's feedforward (RISE and the oracle: one call per chunk)
                        ff_table = inverse_dynamics_table(self.oracle, env, plant, start, L)
                    steps(Chunk(k, k1, start, ff_table, buf, status), plant, model, gains, gen, x, state, io)
                    self._stopped(status, buf, start, k, k1, layout, record, q, qd)
                    if (
                        history is not None
                    ):  # lambda_min after steps k .. k1 - 1: logged at the next step, the last in the state
                        lam_after = np.concatenate([buf[:, k + 1 - start : k1 - start, lam_col], state.lam], 1)
                        add_recorded_points(history, state, gains, k, k1, env.dt, status, lam_after)
                    bar.update(k1 - k)
                    k = k1
                record.add_chunk(log_columns(buf, layout, wanted))
        return record.result()


def log_columns(buf: np.ndarray, layout, wanted) -> dict:
    """The log keys of a (B, m, W) block as (B, m, width) tensors (strided views: the block is fresh per chunk)."""
    out, c = {}, 0
    for key, w in layout:
        if key in wanted:
            out[key] = torch.from_numpy(buf[:, :, c : c + w])
        c += w
    return out


def fused_factory(name: str):
    """The fused loop registered for controller ``name`` (its Controller's ``fused``: a FusedLoop class or a function of
    (env, gains, controller) returning one), or None."""
    spec = CONTROLLERS.get(name)
    target = None if spec is None else spec.fused
    if target is None:
        return None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def fused_loop(env: TrackingEnv, cfg, name: str) -> FusedLoop:
    """The fused closed loop of controller ``name`` on ``env`` (the loop its registration names)."""
    factory = fused_factory(name)
    if factory is None:
        raise ValueError(f"controller {name!r} has no fused loop (its Controller's fused is None); use engine=modules")
    return factory(env, cfg, name)


def fused_unsupported(name: str, env: TrackingEnv, cfg, fault_detector=None, loop=None) -> list[str]:
    """Why ``engine='fused'`` cannot run controller ``name`` on ``env`` (empty: it can): the rules every fused loop
    shares, then its own (an ``unsupported`` function on the loop its registration names). ``loop``: the loop class
    being built, which must be the one the registration names."""
    problems = []
    factory = fused_factory(name)
    if factory is None:
        fused = [n for n, c in CONTROLLERS.items() if c.fused is not None]
        problems.append(f"it runs the controllers {fused} only (got {name!r})")
    elif loop is not None and factory is not loop:
        problems.append(f"{name!r} has a fused loop of its own ({CONTROLLERS[name].fused}), not {loop.__name__}")
    checker = loop if loop is not None else factory
    if hasattr(checker, "unsupported"):
        problems += checker.unsupported(env, cfg, name)
    if env.cfg.backend not in ("torch", "compiled"):
        problems.append(f"it needs the analytic model: backend torch or compiled (got {env.cfg.backend!r})")
    if env.plant.compiled_accel is None:
        problems.append(f"the plant {env.plant.name!r} has no compiled_accel (docs/adding_a_plant.md)")
    if getattr(env, "encoded", False) and name in cgan_controllers():
        problems.append(
            "the FourierEncoder of an encoded reference (env.reference.source=encoder) runs in the module chain only"
        )
    if env.fault.active_kind:
        problems.append(f"it has no injected faults (got {env.cfg.fault.kind!r})")
    if cfg.rise.beta_rate > 0:
        problems.append("it needs a fixed RISE beta (got rise.beta_rate > 0)")
    if fault_detector is not None:
        problems.append("it has no fault detector")
    return problems


def resolve_engine(engine: str, name: str, env: TrackingEnv, cfg, fault_detector=None) -> str:
    """ "modules" or "fused" for controller ``name`` on ``env`` (:func:`metarl.loop.fused.engine.choose_engine`'s rule
    on :func:`fused_unsupported`)."""
    return choose_engine(engine, fused_unsupported(name, env, cfg, fault_detector), f"{name!r} on {env.plant.name!r}")
