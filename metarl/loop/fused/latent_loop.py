"""The windowed latent law's closed loop of an analytic plant, fused: ``engine="fused"`` for ``direct``.

:class:`FusedLatentLoop` runs the module chain of ``policy_chain("direct", ...)`` (the latent source, the held CGAN
feedforward, RISE and :class:`~metarl.modules.latent_window.WindowedLatentUpdate`) with every control step compiled:
within a block z is constant, so :func:`metarl.loop.fused.feedforward_kernel.feedforward_steps` runs the block's steps
with the
held
Gen(z) (its first-order hold between a z's change and the next refresh, as the chain's), and at the block's end the
module's own :meth:`~metarl.modules.latent_window.WindowedLatentUpdate.close_block` takes the block's projections,
summed here from the kernel's log, and steps z in torch. The generator is refreshed (in torch, for the whole batch, as
the chain's AdaptiveCGANPolicy) at the multiples of ``generator_refresh`` where z has changed since the last refresh
(the
others would recompute the same output). The log has the module chain's keys and layout and is tested equal to it.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs import TrackingEnv
from metarl.envs.compiled_step import PlantState
from metarl.fourier import tfs_kernel
from metarl.loop.fused.feedforward_kernel import feedforward_steps, feedforward_steps_serial
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.instruments import noise_draws
from metarl.loop.fused.loop import (
    NO_GENERATOR,
    ControllerConstants,
    FusedLoop,
    LogColumn,
    chain_modules,
    column_slices,
    fused_unsupported,
    label_for,
    log_columns,
    log_layout,
    log_offsets,
    plant_model,
    plant_tables,
    with_true_positions,
)
from metarl.loop.fused.step_kernel import Chunk
from metarl.loop.rollout import ChunkedLog, RunOptions, closed_loop_run, run_options
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.error import FilteredError
from metarl.modules.latent_window import (
    ACC,
    ACC_COST,
    TRACKING_LAWS,
    LatentSource,
    LatentUpdateOutput,
    WindowedLatentUpdate,
    latent_state,
)
from metarl.modules.rise import RISE

ADAPT_COLUMNS = (
    keys.ADAPT_LAMBDA_MIN,
    keys.ADAPT_RESIDUAL,
    keys.ADAPT_UPDATES,
    keys.ADAPT_BOUND_HITS,
)  # carried (B, 1) each, logged
NOT_LOGGED = (
    keys.CRITIC_VALUE,
    keys.CRITIC_REWARD,
    keys.CRITIC_TD,
    keys.REPLAY_LAMBDA_MIN,
)  # the kernel's critic columns: not this law's
SUMMED = (keys.TIME, keys.POS, keys.REF_POS, keys.ACTION, keys.FF_U)  # what a block's projections are summed from
BLOCK_STATE = (
    ACC,
    ACC_COST,
    keys.ADAPT_LAMBDA_MIN,
    keys.ADAPT_RESIDUAL,
    keys.ADAPT_INFO,
    keys.ADAPT_UPDATES,
    keys.ADAPT_BOUND_HITS,
)
"""the carried state WindowedLatentUpdate.close_block takes and returns after z-hat and the dither, in its order"""


def block_update(update: WindowedLatentUpdate, ends, t_end, x_coeffs, omega, z: tuple, carried: dict) -> tuple:
    """A block's update by the module's own ``close_block`` (one law whatever the engine): (z_hat, dither) after it from
    ``z`` = (z_hat, dither) before, the block's carried sums (BLOCK_STATE, in LatentUpdateOutput's order) updated in
    ``carried``."""
    out = update.close_block(
        ends, t_end, x_coeffs, omega, LatentUpdateOutput(*z, *(carried[key] for key in BLOCK_STATE))
    )
    carried.update(zip(BLOCK_STATE, out[2:]))
    return out.next_z_hat, out.next_dither


def refresh_where_changed(
    cgan, k: int, every: int, z_now: np.ndarray, state, x_coeffs, omega
) -> tuple[torch.Tensor | None, bool]:
    """AdaptiveCGANPolicy's refresh at step k of a loop whose z (``z_now``) is written between kernel calls: Gen(z) and
    dGen/dz held in ``state`` (c_hold, j_hold, z_hold) at k = 0 and at the multiples of ``every`` where z has changed
    since the last refresh (elsewhere it would compute the same output). Returns (the new dGen/dz, or None; whether z
    still differs from the held z_k)."""
    changed = not np.array_equal(z_now, state.z_hold, equal_nan=True)
    if not (k % every == 0 and (k == 0 or changed)):
        return None, changed
    C, J = cgan.generate_with_jacobian(torch.from_numpy(z_now.copy()), x_coeffs, omega)
    state.c_hold[:], state.j_hold[:], state.z_hold[:] = C.numpy(), J.numpy(), z_now
    return J, False


def block_sums(update: WindowedLatentUpdate, rows: np.ndarray, layout, omega: torch.Tensor, carried: dict) -> None:
    """The block's sums over the kernel's log ``rows`` (B, m, W) added to ``carried``: int [x; u; u_ss-hat] Phi^T dt
    and, for the advantage law, its cost (WindowedLatentUpdate.accumulate's, per step there)."""
    dt = update.dt
    v = log_columns(rows, layout, SUMMED)
    phi_dt = tfs_kernel(v[keys.TIME][..., 0], omega, update.n_u) * dt  # (B, m, K)
    x, u, u_ff = v[keys.POS], v[keys.ACTION], v[keys.FF_U]
    carried[ACC] = carried[ACC] + torch.einsum("bmi,bmk->bik", torch.cat([x, u, u_ff], -1), phi_dt)
    cfg = update.cfg
    if cfg.law == "advantage":
        cost = cfg.cost_q * (x - v[keys.REF_POS]).abs().sum(-1) + cfg.cost_r * (u - u_ff).abs().sum(-1)  # (B, m)
        carried[ACC_COST] = carried[ACC_COST] + dt * cost.sum(-1, keepdim=True)


class FusedLatentLoop(FusedLoop):
    """The windowed latent controller (``policy_chain("direct", env, cfg)``) and ``env`` as one compiled loop."""

    def __init__(self, env: TrackingEnv, cfg, controller: str = "direct"):
        problems = (
            fused_unsupported(controller, env, cfg)
            if controller == "direct"
            else [f"FusedLatentLoop runs direct only (got {controller!r})"]
        )
        if controller == "direct" and cfg.direct.law in TRACKING_LAWS:
            problems.append(
                f"FusedLatentLoop runs the windowed laws (got gains.direct.law={cfg.direct.law!r}: FusedTrackingLoop)"
            )
        found = chain_modules(controller, env, cfg, problems)
        self.env = env
        self.error, self.rise = found[FilteredError], found[RISE]
        self.source, self.policy, self.update = (
            found[LatentSource],
            found[AdaptiveCGANPolicy],
            found[WindowedLatentUpdate],
        )
        self.cgan = CompiledCGAN.of(self.policy.cgan)  # the refreshes' generator: the compiled pass for a few plants
        self.update.cgan = self.cgan  # and the update's

    def run(self, options: RunOptions | None = None, **overrides) -> TensorDict:
        """The episode from a reset; the same contract as :func:`metarl.loop.rollout.run_closed_loop`."""
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env, update = self.env, self.update
        obs = env.reset()
        B, n, T = env.batch_size[0], env.plant.n_dof, env.n_steps
        cgan, R, block, lz = self.cgan, self.policy.refresh_every, update.block, self.cgan.cfg.latent_dim
        plant = plant_tables(env)
        x_coeffs, omega = label_for(cgan, env.reference.coeffs, env.reference.omega, B)  # the generator's label
        ref_coeffs, ref_omega = (
            obs.get(keys.REF_COEFFS),
            obs.get(keys.REF_OMEGA),
        )  # what the update reads from the observation
        carried = {key: torch.zeros(spec.shape, dtype=spec.dtype) for key, (spec, _) in latent_state(cgan, B).items()}
        update.replay.empty()
        z_hat, dither = (
            self.source.z_init.expand(B, lz).clone(),
            torch.zeros(B, lz, dtype=torch.float64),
        )  # LatentSource at the first step
        ctl = ControllerConstants(
            self.error,
            self.rise,
            None,
            None,
            None,
            cgan,
            B,
            float(env.reference.omega),
            np.ascontiguousarray((z_hat + dither).numpy()),
        )
        z_now = (
            ctl.gains.z_init
        )  # the applied z, read by the kernel (a fixed z within each call), written here in place
        state = ctl.initial_state(B, n)
        q, qd = env.backend.q.numpy().copy(), env.backend.qd.numpy().copy()
        status = np.zeros((B, 2), dtype=np.int64)
        layout, io = with_true_positions([*log_layout(n, lz), *(LogColumn(key, 1) for key in ADAPT_COLUMNS)], env)
        width = sum(w for _, w in layout)
        col = {key: cols.start for key, cols in column_slices(layout).items()}
        gains, x, model = ctl.gains._replace(log=log_offsets(layout)), PlantState(q, qd), plant_model(env)
        wanted = [key for key in log_keys if any(key == k for k, _ in layout) and key not in NOT_LOGGED]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        steps = feedforward_steps if B > 1 else feedforward_steps_serial  # one plant: no parallel region to launch
        no_table = np.zeros((B, 0, n))
        ends = torch.ones(B, 1, dtype=torch.bool)
        k = 0
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:
            while k < T:
                start, L = k, min(chunk, T - k)
                buf = np.empty((B, L, width))
                while k < start + L:
                    _, changed = refresh_where_changed(cgan, k, R, z_now, state, x_coeffs, omega)
                    k1 = min(start + L, (k // block + 1) * block, (k // R + 1) * R if changed else T)
                    io = noise_draws(env, io, k1 - k)
                    steps(Chunk(k, k1, start, no_table, buf, status), plant, model, gains, NO_GENERATOR, x, state, io)
                    rows = slice(k - start, k1 - start)
                    for (
                        key
                    ) in ADAPT_COLUMNS:  # the carried values, logged before a step's update as the chain logs them
                        buf[:, rows, col[key]] = carried[key].numpy()
                    self._stopped(status, buf, start, k, k1, layout, record, q, qd)
                    block_sums(update, buf[:, rows], layout, ref_omega, carried)
                    if k1 % block == 0:  # the block's last step was k1 - 1: its update, z for the steps from k1
                        t_end = torch.from_numpy(buf[:, k1 - 1 - start, :1].copy())
                        z_hat, dither = block_update(
                            update, ends, t_end, ref_coeffs, ref_omega, (z_hat, dither), carried
                        )
                        z_now[:] = (z_hat + dither).numpy()
                    bar.update(k1 - k)
                    k = k1
                record.add_chunk(log_columns(buf, layout, wanted))
        return record.result()
