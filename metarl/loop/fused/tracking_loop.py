"""The tracking laws' closed loop of an analytic plant, fused: ``engine="fused"`` for ``direct`` with
``gains.direct.law=tracking`` or ``tracking_composite``.

:class:`FusedTrackingLoop` runs the module chain of ``policy_chain("direct", ...)`` (LatentSource, the held CGAN
feedforward, RISE and :class:`~metarl.modules.latent_tracking.TrackingLatentUpdate`) with every control step compiled
(:func:`metarl.loop.fused.tracking_kernel.tracking_steps`: z's step per control period). Between kernel calls, in torch:
the generator's refresh every ``generator_refresh`` periods (for the whole batch, as the chain's AdaptiveCGANPolicy,
where z
has changed since the last), and at each block's end the module's own
:meth:`~metarl.modules.latent_tracking.TrackingLatentUpdate.close_block` (lambda_min; tracking_composite: the block's
projections summed from the kernel's log, the replay and the prediction step). The log has the module chain's keys and
layout and is tested equal to it.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs import TrackingEnv
from metarl.envs.compiled_step import PlantState
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.instruments import noise_draws
from metarl.loop.fused.latent_loop import ADAPT_COLUMNS, FusedLatentLoop, block_sums, refresh_where_changed
from metarl.loop.fused.loop import (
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
from metarl.loop.fused.tracking_kernel import TrackingConstants, TrackingState, tracking_steps, tracking_steps_serial
from metarl.loop.rollout import ChunkedLog, RunOptions, closed_loop_run, run_options
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.error import FilteredError
from metarl.modules.latent_tracking import TrackingLatentUpdate, tracking_gain
from metarl.modules.latent_window import ACC, TRACKING_LAWS, LatentSource
from metarl.modules.rise import RISE


def tracking_layout(n: int, lz: int) -> list[LogColumn]:
    """The columns of one row of the tracking kernel's log: the direct kernel's up to z, then the adaptation's."""
    return [*log_layout(n, lz)[:10], *(LogColumn(key, 1) for key in ADAPT_COLUMNS)]


class FusedTrackingLoop(FusedLoop):
    """direct under a tracking law (``policy_chain("direct", env, cfg)``) and ``env`` as one compiled loop."""

    def __init__(self, env: TrackingEnv, cfg, controller: str = "direct"):
        problems = (
            fused_unsupported(controller, env, cfg)
            if controller == "direct"
            else [f"FusedTrackingLoop runs direct only (got {controller!r})"]
        )
        found = chain_modules(controller, env, cfg, problems)
        self.env = env
        self.error, self.rise = found[FilteredError], found[RISE]
        self.source, self.policy, self.update = (
            found[LatentSource],
            found[AdaptiveCGANPolicy],
            found[TrackingLatentUpdate],
        )
        if not isinstance(self.update, TrackingLatentUpdate):
            raise ValueError(f"FusedTrackingLoop runs the tracking laws only (got gains.direct.law={cfg.direct.law!r})")
        self.cgan = CompiledCGAN.of(self.policy.cgan)  # the refreshes' generator: the compiled pass for a few plants
        self.update.window.cgan = self.cgan  # and tracking_composite's fit

    def run(self, options: RunOptions | None = None, **overrides) -> TensorDict:
        """The episode from a reset; the same contract as :func:`metarl.loop.rollout.run_closed_loop`."""
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env, update = self.env, self.update
        obs = env.reset()
        B, n, T = env.batch_size[0], env.plant.n_dof, env.n_steps
        cgan, R, block, lz, cfg = (
            self.cgan,
            self.policy.refresh_every,
            update.window.block,
            self.cgan.cfg.latent_dim,
            update.cfg,
        )
        plant = plant_tables(env)
        x_coeffs, omega = label_for(cgan, env.reference.coeffs, env.reference.omega, B)  # the generator's label
        ref_omega = obs.get(keys.REF_OMEGA)  # what the update reads from the observation
        update.window.replay.empty()
        z_init = self.source.z_init.expand(B, lz).clone()
        ctl = ControllerConstants(
            self.error,
            self.rise,
            None,
            None,
            None,
            cgan,
            B,
            float(env.reference.omega),
            np.ascontiguousarray(z_init.numpy()),
        )
        n_c = 2 * cgan.n_u + 1
        state = TrackingState(
            np.zeros((B, n)),
            np.zeros((B, n)),
            z_init.numpy().copy(),
            np.zeros((B, lz)),
            np.zeros((B, n, n_c)),
            np.zeros((B, n, n_c, lz)),
            np.full((B, lz), np.nan),
            np.zeros((B, lz, lz)),
            np.zeros((B, 2)),
        )
        q, qd = env.backend.q.numpy().copy(), env.backend.qd.numpy().copy()
        status = np.zeros((B, 2), dtype=np.int64)
        layout, io = with_true_positions(tracking_layout(n, lz), env)
        width = sum(w for _, w in layout)
        col = {key: cols.start for key, cols in column_slices(layout).items()}
        gains, x, model = ctl.gains._replace(log=log_offsets(layout)), PlantState(q, qd), plant_model(env)
        wanted = [key for key in log_keys if any(key == k for k, _ in layout)]
        record = ChunkedLog(wanted, log_every, chunk, on_chunk)
        steps = tracking_steps if B > 1 else tracking_steps_serial  # one plant: no parallel region to launch
        lam, resid = torch.zeros(B, 1, dtype=torch.float64), torch.zeros(B, 1, dtype=torch.float64)
        carried = {ACC: torch.zeros(B, 3 * n, n_c, dtype=torch.float64)}
        tc, ends, no_table = None, torch.ones(B, 1, dtype=torch.bool), np.zeros((B, 0, n))
        z_now = state.z
        k = 0
        with closed_loop_run(B, T, desc, progress, partial_log_path, lambda: record) as bar:
            while k < T:
                start, L = k, min(chunk, T - k)
                buf = np.empty((B, L, width))
                while k < start + L:
                    J, _ = refresh_where_changed(cgan, k, R, z_now, state, x_coeffs, omega)
                    if tc is None:  # Gamma at the first step, from dGen/dz at z(0), as the module forms it
                        tc = TrackingConstants(
                            z_init.numpy(),
                            np.ascontiguousarray(tracking_gain(cfg, J).numpy()),
                            float(cfg.z_bound),
                            float(cfg.leakage),
                            float(cfg.dead_zone),
                            cfg.adapt_from,
                            np.array([col[keys.ADAPT_UPDATES], col[keys.ADAPT_BOUND_HITS]], dtype=np.int64),
                        )
                    k1 = min(start + L, (k // block + 1) * block, (k // R + 1) * R)
                    io = noise_draws(env, io, k1 - k)
                    steps(Chunk(k, k1, start, no_table, buf, status), plant, model, gains, tc, x, state, io)
                    rows = slice(k - start, k1 - start)
                    buf[:, rows, col[keys.ADAPT_LAMBDA_MIN]], buf[:, rows, col[keys.ADAPT_RESIDUAL]] = (
                        lam.numpy(),
                        resid.numpy(),
                    )
                    self._stopped(status, buf, start, k, k1, layout, record, q, qd)
                    if update.composite:
                        block_sums(update.window, buf[:, rows], layout, ref_omega, carried)
                    if (
                        k1 % block == 0
                    ):  # the block's last step was k1 - 1: its update, the prediction rate for the steps from k1
                        t_end = torch.from_numpy(buf[:, k1 - 1 - start, :1].copy())
                        pred, carried[ACC], lam, resid = update.close_block(
                            ends,
                            t_end,
                            ref_omega,
                            torch.from_numpy(z_now.copy()),
                            torch.from_numpy(state.pred.copy()),
                            torch.from_numpy(tc.gain),
                            torch.from_numpy(state.excitation),
                            carried[ACC],
                            lam,
                            resid,
                        )
                        state.pred[:] = pred.numpy()
                    bar.update(k1 - k)
                    k = k1
                record.add_chunk(log_columns(buf, layout, wanted))
        return record.result()


def direct_loop(env: TrackingEnv, cfg, controller: str = "direct") -> FusedLoop:
    """direct's fused loop for its law: the tracking laws' (FusedTrackingLoop), the windowed laws' (FusedLatentLoop)."""
    return (FusedTrackingLoop if cfg.direct.law in TRACKING_LAWS else FusedLatentLoop)(env, cfg, controller)
