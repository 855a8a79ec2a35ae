"""The spine's closed loop with the controller compiled: ``engine="fused"`` for recipes/spine.py.

:func:`metarl.loop.rollout.run_closed_loop` on :func:`metarl.loop.spine.make_spine_loop` issues the
module chain's ~150 small tensor operations a step; here one compiled call
(:func:`metarl.loop.fused.kernels.control_step`, the manipulator's control law) gives every spine's
virtual-DoF torques, the CMC solver (:mod:`metarl.modules.cmc`, compiled already) turns them into
activations, and the env steps MuJoCo as it always does (``SpineEnv.physics_step``, then
``read_state`` for the next state and torque model). The generator is refreshed with the torch CGAN
every ``generator_refresh`` periods. The modules are built first, so every gain is checked as for
the chain, and their constants are what the compiled step uses; the log has the chain's keys and
is tested equal to it. Controllers: rise and direct_paper (the paper's direct law).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs.spine_env import ACTIVATION, MARKERS, SpineEnvConfig
from metarl.envs.tracking_env import SimulationDiverged
from metarl.loop.fused.engine import choose_engine
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.kernels import SharedReference, control_step
from metarl.loop.fused.loop import ControllerConstants, label_for, log_columns, log_layout, refresh
from metarl.loop.rollout import ChunkedLog, LOG_KEYS, closed_loop_run, run_closed_loop
from metarl.loop.spine import make_spine_loop
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.cmc import CMC_TORQUE, STEPS, ComputedMuscleControl, solve_batch
from metarl.modules.error import FilteredError
from metarl.modules.meta_rl import AdaptorUpdate, CriticUpdate, LatentFromAdaptor
from metarl.modules.rise import RISE

SPINE_FUSED = ("rise", "direct_paper")
ADAPTIVE_KEYS = (keys.FF_U, keys.LATENT_Z, keys.CRITIC_VALUE, keys.CRITIC_REWARD, keys.CRITIC_TD, keys.REPLAY_LAMBDA_MIN)


class FusedSpineLoop:
    """``make_spine_loop(env_cfg, controller, gains)`` with the controller compiled."""

    def __init__(self, env_cfg: SpineEnvConfig, controller: str, gains):
        choose_engine("fused", spine_unsupported(controller, gains), f"{controller!r} on the spine")  # an error naming what it lacks
        loop, policy = make_spine_loop(env_cfg, controller, gains)  # every gain and shape checked as for the chain
        found = {type(m.module): m.module for m in policy.module}
        self.env, self.controller = loop.base_env, controller
        self.cmc = found[ComputedMuscleControl].cfg
        self.adaptive = controller == "direct_paper"
        self.policy = found.get(AdaptiveCGANPolicy)
        modules = (found[FilteredError], found[RISE], found.get(LatentFromAdaptor), found.get(CriticUpdate), found.get(AdaptorUpdate))
        self.ctl = ControllerConstants(*modules, self.policy.cgan if self.adaptive else None, env_cfg.batch_size, float(self.env.reference.omega))
        self.run(progress=False, steps=1)  # compiles or loads the kernels for these shapes now, not in the first timed run

    def run(self, log_keys=(*LOG_KEYS, ACTIVATION, CMC_TORQUE, MARKERS), progress: bool = True, desc: str = "spine (fused)",
            partial_log_path: str | os.PathLike | None = None, log_every: int = 1, on_chunk=None, chunk: int = 1000,
            steps: int | None = None) -> TensorDict:
        """The episode from a reset (its first ``steps`` control periods if given); the same contract as
        :func:`metarl.loop.rollout.run_closed_loop`."""
        env, ctl, dt = self.env, self.ctl, self.env.dt
        env.reset()
        B, n, m, T = env.batch_size[0], env.n_dof, env.n_muscles, env.n_steps if steps is None else min(steps, env.n_steps)
        tables = env.kernel_tables()
        o, ref = tables.layout, tables.ref
        shared = SharedReference(ref, np.zeros((0, n, 1)), np.zeros((0, 3, 1)))  # the refreshes' reference, as PlantTables holds it
        state = ctl.initial_state(B, n)
        layout = log_layout(n, ctl.lz)
        width = sum(w for _, w in layout)
        produced = [k for k, _ in layout if self.adaptive or k not in ADAPTIVE_KEYS] + [ACTIVATION, CMC_TORQUE, MARKERS]
        wanted = [key for key in log_keys if key in produced]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        if self.adaptive:
            cgan, R = CompiledCGAN.of(self.policy.cgan), self.policy.refresh_every  # the compiled pass for a few plants
            labels = {False: label_for(cgan, tables.coeffs_obs[0], env.reference.omega, B)}
            if tables.hold_step is not None:
                labels[True] = label_for(cgan, tables.coeffs_hold[0], env.reference.omega, B)
        cmc = (float(self.cmc.torque_weight), float(self.cmc.tolerance), int(self.cmc.max_iterations), STEPS)
        obs, lam = env.read_state(), np.zeros((B, n))
        act = np.empty((B, n))
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:  # one torch thread for few spines
            for start in range(0, T, chunk):
                L = min(chunk, T - start)
                buf, act_log, torque_log, marker_log = np.empty((B, L, width)), np.empty((B, L, m)), np.empty((B, L, n)), np.empty((B, L, 2, 3))
                columns = lambda rows: self._chunk_columns(buf, act_log, torque_log, marker_log, rows, layout, wanted)  # noqa: E731
                for k in range(start, start + L):
                    r = k - start
                    if self.adaptive and k % R == 0:
                        q, qd = np.ascontiguousarray(obs[:, :n]), np.ascontiguousarray(obs[:, n : 2 * n])
                        refresh(cgan, ctl, k, shared, q, qd, state, *labels[tables.hold_step is not None and k >= tables.hold_step])
                    bad = control_step(k, dt, obs, ref, ctl.gains, state, act, buf, r)
                    A, b = np.ascontiguousarray(obs[:, o[2] : o[3]]).reshape(B, n, m), np.ascontiguousarray(obs[:, o[3] : o[4]])
                    a, lam, achieved, it = solve_batch(A, b, act, lam, *cmc)
                    if it < 0 or bad >= 0:  # as ComputedMuscleControl: a controller that blew up stops the run, naming the time
                        record.add_chunk(columns(r))
                        plants = [i for i in range(B) if not np.isfinite(act[i]).all()][:4]
                        raise SimulationDiverged(f"the closed loop diverged at t = {k * dt:.4f} s: computed muscle control got non-finite input "
                                                 f"(required torques of plants {plants}: {act[plants].tolist()})", k * dt, {"u": act[plants].tolist()})
                    act_log[:, r], torque_log[:, r], marker_log[:, r] = a, achieved, obs[:, o[4] : o[5]].reshape(B, 2, 3)
                    env.physics_step(a)
                    obs = env.read_state(obs)
                    try:
                        env.check_state(obs[:, :n])
                    except SimulationDiverged:
                        record.add_chunk(columns(r + 1))
                        raise
                    if k % 100 == 99:
                        bar.update(100)
                record.add_chunk(columns(L))
        return record.result()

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
    problems = [] if controller in SPINE_FUSED else [f"it runs the spine controllers {SPINE_FUSED} only (got {controller!r})"]
    if gains.rise.beta_rate > 0:
        problems.append("it needs a fixed RISE beta (got gains.rise.beta_rate > 0)")
    if gains.direct_paper.probe_std > 0:
        problems.append("it has no probing noise (got gains.direct_paper.probe_std > 0)")
    return problems


def spine_engine(engine: str, controller: str, gains) -> str:
    """"modules" or "fused" for ``controller`` on the spine (:func:`metarl.loop.fused.engine.choose_engine`'s rule)."""
    return choose_engine(engine, spine_unsupported(controller, gains), f"{controller!r} on the spine")


def run_spine_loop(env_cfg: SpineEnvConfig, controller: str, gains, engine: str = "modules", **run):
    """The spine's closed loop of ``controller`` to the end of the episode with ``engine`` (modules, fused or auto:
    :func:`metarl.loop.fused.engine.choose_engine`); ``run`` goes to :func:`metarl.loop.rollout.run_closed_loop` (or its
    fused counterpart). Returns (the log, the env, the wall time of the run in s: the loop's, its building not included)."""
    if spine_engine(engine, controller, gains) == "fused":
        loop = FusedSpineLoop(env_cfg, controller, gains)
        t0 = time.perf_counter()
        return loop.run(**run), loop.env, time.perf_counter() - t0
    env, policy = make_spine_loop(env_cfg, controller, gains)
    t0 = time.perf_counter()
    return run_closed_loop(env, policy, **run), env.base_env, time.perf_counter() - t0
