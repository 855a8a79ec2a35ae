"""The spine's closed loop with the controller compiled: ``engine="fused"`` for recipes/spine.py.

:func:`metarl.loop.rollout.run_closed_loop` on :func:`metarl.loop.spine.make_spine_loop` issues the
module chain's ~150 small tensor operations a step; here one compiled call
(:func:`metarl.loop.fused.feedforward_kernel.control_step`, the manipulator's control law) gives every spine's
virtual-DoF torques, the CMC solver (:mod:`metarl.modules.cmc`, compiled already) turns them into
activations, and the env steps MuJoCo as it always does (``SpineEnv.physics_step``, then
``read_state`` for the next state and torque model). The modules are built first, so every gain is checked as for
the chain, and their constants are what the compiled step uses; the log has the chain's keys and
is tested equal to it. Controllers (SPINE_FUSED):

- rise: RISE alone;
- direct_paper, the paper's direct law: the generator refreshed every ``generator_refresh`` periods;
- cgan_z0: Gen(z(0)) held (its Jacobian 0), as FusedFeedforwardLoop runs a fixed z (evaluated anew when the label
  changes: a P2PREG hold);
- direct, the windowed latent law, as :class:`metarl.loop.fused.latent_loop.FusedLatentLoop` runs it: within a block
  z is constant, so the compiled step runs with a fixed z (written in place); at the block's end the module's own
  ``WindowedLatentUpdate.close_block`` takes the block's projections, summed from the step's log, and steps z; the
  generator is refreshed at the multiples of ``generator_refresh`` where z (or the label) has changed since the last
  refresh (the others would recompute the same output).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs.spine_env import ACTIVATION, MARKERS, SpineEnvConfig
from metarl.envs.tracking_env import SimulationDiverged
from metarl.loop.fused.engine import choose_engine
from metarl.loop.fused.feedforward_kernel import control_step
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.latent_loop import ADAPT_COLUMNS, block_sums, block_update
from metarl.loop.fused.loop import (
    FIXED_Z_KEYS,
    ControllerConstants,
    LogColumn,
    label_for,
    log_columns,
    log_layout,
    refresh,
)
from metarl.loop.fused.step_kernel import SharedReference
from metarl.loop.rollout import LOG_KEYS, ChunkedLog, RunOptions, closed_loop_run, run_closed_loop, run_options
from metarl.loop.spine import make_spine_loop
from metarl.modules.cgan_policy import AdaptiveCGANPolicy, CGANPolicy
from metarl.modules.cmc import CMC_TORQUE, STEPS, ComputedMuscleControl, solve_batch
from metarl.modules.error import FilteredError
from metarl.modules.latent_window import TRACKING_LAWS, LatentSource, WindowedLatentUpdate, latent_state
from metarl.modules.meta_rl import AdaptorUpdate, CriticUpdate, LatentFromAdaptor
from metarl.modules.rise import RISE

SPINE_FUSED = ("rise", "direct_paper", "cgan_z0", "direct")
ADAPTIVE_KEYS = (
    keys.FF_U,
    keys.LATENT_Z,
    keys.CRITIC_VALUE,
    keys.CRITIC_REWARD,
    keys.CRITIC_TD,
    keys.REPLAY_LAMBDA_MIN,
)  # not logged by RISE alone


SPINE_LOG_KEYS = (*LOG_KEYS, ACTIVATION, CMC_TORQUE, MARKERS)  # what the spine's fused loop logs by default


class FusedSpineLoop:
    """``make_spine_loop(env_cfg, controller, gains)`` with the controller compiled."""

    def __init__(self, env_cfg: SpineEnvConfig, controller: str, gains):
        # an error naming what it lacks
        choose_engine("fused", spine_unsupported(controller, gains), f"{controller!r} on the spine")
        loop, policy = make_spine_loop(env_cfg, controller, gains)  # every gain and shape checked as for the chain
        found = {type(m.module): m.module for m in policy.module}
        self.env, self.controller = loop.base_env, controller
        self.cmc = found[ComputedMuscleControl].cfg
        self.adaptive = controller == "direct_paper"
        self.policy = found.get(AdaptiveCGANPolicy)
        self.fixed = found.get(CGANPolicy)  # cgan_z0: its Gen(z(0)), held
        self.source, self.update = found.get(LatentSource), found.get(WindowedLatentUpdate)  # direct: z-hat, its law
        B, omega = env_cfg.batch_size, float(self.env.reference.omega)
        error, rise = found[FilteredError], found[RISE]
        if self.update is not None:  # direct: a fixed z per block, written in place at the block's end
            self.cgan = CompiledCGAN.of(self.policy.cgan)  # the refreshes' generator: the compiled pass for few plants
            self.update.cgan = self.cgan  # and the update's
            z0 = self.source.z_init.expand(B, -1).numpy().copy()  # written in place: not LatentSource's z(0)
            self.ctl = ControllerConstants(error, rise, None, None, None, self.cgan, B, omega, z0)
        elif self.fixed is not None:
            z0 = self.fixed.z_init.expand(B, -1).numpy().copy()
            self.ctl = ControllerConstants(error, rise, None, None, None, self.fixed.cgan, B, omega, z0)
        else:
            latent, critic, adaptor = found.get(LatentFromAdaptor), found.get(CriticUpdate), found.get(AdaptorUpdate)
            cgan = self.policy.cgan if self.adaptive else None
            self.ctl = ControllerConstants(error, rise, latent, critic, adaptor, cgan, B, omega)
        self.run(progress=False, steps=1)  # compiles or loads the kernels for these shapes now, not in the first run

    def run(self, options: RunOptions | None = None, steps: int | None = None, **overrides) -> TensorDict:
        """The episode from a reset (its first ``steps`` control periods if given); the same contract as
        :func:`metarl.loop.rollout.run_closed_loop` (the spine's muscle activations, CMC torques and markers logged
        by default)."""
        if options is None:
            options = RunOptions(log_keys=SPINE_LOG_KEYS, desc="spine (fused)")
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env, ctl, dt = self.env, self.ctl, self.env.dt
        first = env.reset()
        B, n, m = env.batch_size[0], env.n_dof, env.n_muscles
        T = env.n_steps if steps is None else min(steps, env.n_steps)
        tables = env.kernel_tables()
        o, ref, hold = tables.layout, tables.ref, tables.hold_step
        # the refreshes' reference, as PlantTables holds it
        shared = SharedReference(ref, np.zeros((0, n, 1)), np.zeros((0, 3, 1)))
        state = ctl.initial_state(B, n)
        latent = self.update is not None
        layout = log_layout(n, ctl.lz) + ([LogColumn(key, 1) for key in ADAPT_COLUMNS] if latent else [])
        width = sum(w for _, w in layout)
        logged = ADAPTIVE_KEYS if self.adaptive else FIXED_Z_KEYS if self.fixed is not None or latent else ()
        produced = [k for k, _ in layout if k in logged or k not in ADAPTIVE_KEYS] + [ACTIVATION, CMC_TORQUE, MARKERS]
        wanted = [key for key in log_keys if key in produced]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        if self.adaptive or latent:
            cgan = self.cgan if latent else CompiledCGAN.of(self.policy.cgan)  # the compiled pass for a few plants
            R = self.policy.refresh_every
            labels = {False: label_for(cgan, tables.coeffs_obs[0], env.reference.omega, B)}
            if hold is not None:
                labels[True] = label_for(cgan, tables.coeffs_hold[0], env.reference.omega, B)
        if self.fixed is not None:  # CGANPolicy's Gen(z(0)), held (its Jacobian 0): u_ff = Gen(z(0)) Phi(t) (eq16)
            self._hold_fixed(state, tables.coeffs_obs, B)
        if latent:  # LatentSource at the first step; the update's state at 0, its replay empty, its dither reseeded
            update, block = self.update, self.update.block
            z_hat, dither, carried = self._latent_start(B)
            z_now = ctl.gains.z_init  # the applied z, read by the compiled step (fixed within a block), written here
            z_now[:] = (z_hat + dither).numpy()
            adapt = np.concatenate([carried[key].numpy() for key in ADAPT_COLUMNS], -1)  # logged before a step's update
            ref_omega, ends, held_label = first.get(keys.REF_OMEGA), torch.ones(B, 1, dtype=torch.bool), False
        cmc = (float(self.cmc.torque_weight), float(self.cmc.tolerance), int(self.cmc.max_iterations), STEPS)
        obs, lam = env.read_state(), np.zeros((B, n))
        act = np.empty((B, n))
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:  # one torch thread
            for start in range(0, T, chunk):
                L = min(chunk, T - start)
                buf, act_log = np.empty((B, L, width)), np.empty((B, L, m))
                torque_log, marker_log = np.empty((B, L, n)), np.empty((B, L, 2, 3))
                columns = lambda rows: self._chunk_columns(  # noqa: E731
                    buf, act_log, torque_log, marker_log, rows, layout, wanted
                )
                summed = 0  # direct: the chunk's rows before this one are in the block's sums
                for k in range(start, start + L):
                    r = k - start
                    held = hold is not None and k >= hold  # the label of the held posture (P2PREG)
                    if self.adaptive and k % R == 0:
                        q, qd = np.ascontiguousarray(obs[:, :n]), np.ascontiguousarray(obs[:, n : 2 * n])
                        refresh(cgan, ctl, k, shared, q, qd, state, *labels[held])
                    elif (
                        latent
                        and k % R == 0
                        and (k == 0 or held != held_label or not np.array_equal(z_now, state.z_hold, equal_nan=True))
                    ):
                        # AdaptiveCGANPolicy's refresh (the same output where z and the label are unchanged)
                        C, J = cgan.generate_with_jacobian(torch.from_numpy(z_now.copy()), *labels[held])
                        state.c_hold[:], state.j_hold[:], state.z_hold[:] = C.numpy(), J.numpy(), z_now
                        held_label = held
                    elif self.fixed is not None and k == hold:  # CGANPolicy's Gen(z(0)) anew for the held label
                        self._hold_fixed(state, tables.coeffs_hold, B)
                    bad = control_step(k, dt, obs, ref, ctl.gains, state, act, buf, r)
                    if latent:  # the update's carried values, logged before the step's update as the chain logs them
                        buf[:, r, width - len(ADAPT_COLUMNS) :] = adapt
                    A = np.ascontiguousarray(obs[:, o[2] : o[3]]).reshape(B, n, m)
                    b = np.ascontiguousarray(obs[:, o[3] : o[4]])
                    a, lam, achieved, it = solve_batch(A, b, act, lam, *cmc)
                    if it < 0 or bad >= 0:  # as ComputedMuscleControl: a controller that blew up stops the run
                        record.add_chunk(columns(r))
                        plants = [i for i in range(B) if not np.isfinite(act[i]).all()][:4]
                        raise SimulationDiverged(
                            f"the closed loop diverged at t = {k * dt:.4f} s: computed muscle "
                            f"control got non-finite input (required torques of plants {plants}: "
                            f"{act[plants].tolist()})",
                            k * dt,
                            {"u": act[plants].tolist()},
                        )
                    act_log[:, r], torque_log[:, r] = a, achieved
                    marker_log[:, r] = obs[:, o[4] : o[5]].reshape(B, 2, 3)
                    env.physics_step(a)
                    obs = env.read_state(obs)
                    try:
                        env.check_state(obs[:, :n])
                    except SimulationDiverged:
                        record.add_chunk(columns(r + 1))
                        raise
                    if latent and ((k + 1) % block == 0 or r == L - 1):
                        # the block's sums int [x; u; u_ss-hat] Phi^T dt over the rows since the last ones, as
                        # FusedLatentLoop forms them (block_sums, on this loop's update)
                        block_sums(self.update, buf[:, summed : r + 1], layout, ref_omega, carried)
                        summed = r + 1
                        if (k + 1) % block == 0:  # the block's last step was k: its update, z for the steps from k + 1
                            x_coeffs = tables.coeffs_hold if held else tables.coeffs_obs  # the observation's at step k
                            t_end = torch.from_numpy(buf[:, r, :1].copy())
                            z_hat, dither = block_update(
                                update, ends, t_end, x_coeffs, ref_omega, (z_hat, dither), carried
                            )
                            z_now[:] = (z_hat + dither).numpy()
                            adapt = np.concatenate([carried[key].numpy() for key in ADAPT_COLUMNS], -1)
                    if k % 100 == 99:
                        bar.update(100)
                record.add_chunk(columns(L))
        return record.result()

    def _hold_fixed(self, state, coeffs: torch.Tensor, B: int) -> None:
        """CGANPolicy's Gen(z(0) | C_xd, omega) for the label ``coeffs`` (B, n, K), held with z_k = z(0) and the
        Jacobian 0 (eq16)."""
        fixed = self.fixed
        x_coeffs, omega = label_for(fixed.cgan, coeffs[0], self.env.reference.omega, B)
        with torch.no_grad():
            state.c_hold[:] = fixed.cgan.generate(fixed.z_init.expand(B, -1), x_coeffs, omega).to(torch.float64).numpy()
        state.z_hold[:] = self.ctl.gains.z_init

    def _latent_start(self, B: int) -> tuple:
        """direct at the first step: (z-hat = z(0), the dither 0, the update's carried state 0), its replay emptied
        and its dither's generator reseeded (every run as the chain's first)."""
        update, lz = self.update, self.cgan.cfg.latent_dim
        update.replay.empty()
        update.rng.manual_seed(update.cfg.seed)
        carried = {
            key: torch.zeros(spec.shape, dtype=spec.dtype) for key, (spec, _) in latent_state(self.cgan, B).items()
        }
        return self.source.z_init.expand(B, lz).clone(), torch.zeros(B, lz, dtype=torch.float64), carried

    @staticmethod
    def _chunk_columns(buf, act_log, torque_log, marker_log, rows: int, layout, wanted) -> dict:
        """The first ``rows`` steps of a chunk as (B, rows, ...) tensors of the wanted keys."""
        out = log_columns(buf[:, :rows], layout, wanted)
        for key, arr in ((ACTIVATION, act_log), (CMC_TORQUE, torque_log), (MARKERS, marker_log)):
            if key in wanted:
                out[key] = torch.from_numpy(arr[:, :rows])
        return {key: out[key] for key in wanted}


def spine_unsupported(controller: str, gains) -> list[str]:
    """Why ``engine=fused`` cannot run ``controller`` on the spine (empty: it can)."""
    problems = (
        [] if controller in SPINE_FUSED else [f"it runs the spine controllers {SPINE_FUSED} only (got {controller!r})"]
    )
    if gains.rise.beta_rate > 0:
        problems.append("it needs a fixed RISE beta (got gains.rise.beta_rate > 0)")
    if controller == "direct_paper" and gains.direct_paper.probe_std > 0:
        problems.append("it has no probing noise (got gains.direct_paper.probe_std > 0)")
    if controller == "direct" and gains.direct.law in TRACKING_LAWS:
        problems.append(
            f"it runs direct's windowed laws on the spine (got gains.direct.law={gains.direct.law!r}: the module chain "
            "runs it)"
        )
    return problems


def spine_engine(engine: str, controller: str, gains) -> str:
    """ "modules" or "fused" for ``controller`` on the spine (:func:`metarl.loop.fused.engine.choose_engine`'s rule)."""
    return choose_engine(engine, spine_unsupported(controller, gains), f"{controller!r} on the spine")


def run_spine_loop(env_cfg: SpineEnvConfig, controller: str, gains, engine: str = "modules", **run):
    """The spine's closed loop of ``controller`` to the end of the episode with ``engine`` (modules, fused or auto:
    :func:`metarl.loop.fused.engine.choose_engine`); ``run`` goes to :func:`metarl.loop.rollout.run_closed_loop` (or its
    fused counterpart). Returns (the log, the env, the wall time of the run in s: the loop's, its building not
    included)."""
    if spine_engine(engine, controller, gains) == "fused":
        loop = FusedSpineLoop(env_cfg, controller, gains)
        t0 = time.perf_counter()
        return loop.run(**run), loop.env, time.perf_counter() - t0
    env, policy = make_spine_loop(env_cfg, controller, gains)
    t0 = time.perf_counter()
    return run_closed_loop(env, policy, **run), env.base_env, time.perf_counter() - t0
