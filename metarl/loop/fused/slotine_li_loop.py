"""The Slotine-Li controllers' closed loop of an analytic plant, fused: ``engine="fused"`` for ``slotine_li`` and
``slotine_li_composite``.

:class:`FusedSlotineLiLoop` runs the module chain of ``policy_chain("slotine_li", ...)`` (the regressor feedforward, its
projected gradient law and, composite, the filtered prediction error; RISE) on the analytic model of a plant with
``compiled_accel`` and the compiled regressor cfuncs (the manipulator has them; docs/adding_a_plant.md), every control
step
compiled (:func:`metarl.loop.fused.slotine_li_kernel.slotine_li_steps`). The modules are built first, so every gain and
shape is checked as for the chain, and their constants are what the kernel uses. The log has the module chain's keys and
layout; tested equal to it to rounding.
"""

from __future__ import annotations

import numpy as np
from tensordict import TensorDict

from metarl import keys
from metarl.envs import TrackingEnv
from metarl.envs.compiled_step import PlantState, friction_constants
from metarl.loop.fused.loop import (
    ControllerConstants,
    FusedLoop,
    LogColumn,
    chain_modules,
    fused_unsupported,
    log_layout,
    log_offsets,
    plant_model,
    plant_tables,
    with_true_positions,
)
from metarl.loop.fused.slotine_li_kernel import (
    SlotineLiConstants,
    SlotineLiState,
    slotine_li_steps,
    slotine_li_steps_serial,
)
from metarl.loop.fused.step_kernel import Chunk
from metarl.loop.rollout import RunOptions, run_options
from metarl.modules.error import FilteredError
from metarl.modules.rise import RISE
from metarl.modules.slotine_li import SlotineLiFeedforward


def slotine_li_layout(n: int, K: int) -> list[LogColumn]:
    """The columns of one row of the Slotine-Li kernel's log: the direct kernel's up to e, then pi-hat."""
    return [*log_layout(n, 1)[:9], LogColumn(keys.SLI_THETA, K)]


def slotine_li_constants(law: SlotineLiFeedforward) -> SlotineLiConstants:
    """The kernel's record of the torch module's constants and its plant's compiled regressors."""
    c, model = law.cfg, law.plant
    arr = lambda t: np.ascontiguousarray(t.detach().numpy().astype(np.float64))  # noqa: E731
    return SlotineLiConstants(
        arr(law.pi_nominal),
        arr(law.scale),
        arr(law.delta_lo),
        arr(law.delta_hi),
        arr(law.ratio.expand(law.plant.n_dof)),
        friction_constants(law.plant.friction_cfg),
        float(c.gamma),
        float(c.prediction_weight),
        float(c.filter_bandwidth),
        float(law.dt),
        bool(law.composite),
        c.regressor_at == "state",
        model.compiled_regressor,
        model.compiled_momentum_regressor,
        model.compiled_remainder_regressor,
    )


class FusedSlotineLiLoop(FusedLoop):
    """slotine_li or slotine_li_composite (``policy_chain(controller, env, cfg)``) and ``env`` as one compiled loop."""

    @staticmethod
    def unsupported(env: TrackingEnv, cfg, controller: str) -> list[str]:
        """What this loop cannot run beyond :func:`fused_unsupported`'s common rules."""
        plant = env.plant
        if None in (plant.compiled_regressor, plant.compiled_momentum_regressor, plant.compiled_remainder_regressor):
            return [
                f"{controller} needs the plant's compiled regressor cfuncs ({plant.name!r} lacks them; "
                "docs/adding_a_plant.md)"
            ]
        return []

    def __init__(self, env: TrackingEnv, cfg, controller: str = "slotine_li"):
        found = chain_modules(controller, env, cfg, fused_unsupported(controller, env, cfg, loop=FusedSlotineLiLoop))
        self.env = env
        self.error, self.rise, self.law = found[FilteredError], found[RISE], found[SlotineLiFeedforward]

    def run(self, options: RunOptions | None = None, **overrides) -> TensorDict:
        """The episode from a reset; the same contract as :func:`metarl.loop.rollout.run_closed_loop`."""
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env = self.env
        env.reset()
        B, n = env.batch_size[0], env.plant.n_dof
        plant = plant_tables(env)
        ctl = ControllerConstants(self.error, self.rise, None, None, None, None, B, float(env.reference.omega))
        sl = slotine_li_constants(self.law)
        K = sl.pi_nominal.shape[0]
        zeros = lambda *s: np.zeros((B, *s))  # noqa: E731
        state = SlotineLiState(
            nu=zeros(n),
            u0=zeros(n),
            delta=zeros(K),
            yp_f=zeros(n * K),
            yr_f=zeros(n * K),
            u_f=zeros(n),
            u_prev=zeros(n),
            theta=zeros(K),
        )
        q, qd = env.backend.q.numpy().copy(), env.backend.qd.numpy().copy()
        status = np.zeros((B, 2), dtype=np.int64)
        layout, io = with_true_positions(slotine_li_layout(n, K), env)
        gains, x, model = ctl.gains._replace(log=log_offsets(layout)), PlantState(q, qd), plant_model(env)
        no_table = np.zeros((B, 0, n))
        steps = slotine_li_steps if B > 1 else slotine_li_steps_serial  # one plant: no parallel region to launch

        def kernel(k0, k1, io, buf):
            steps(Chunk(k0, k1, k0, no_table, buf, status), plant, model, gains, sl, x, state, io)

        return self._run_whole_chunks(
            kernel, layout, io, q, qd, status, log_keys, desc, progress, partial_log_path, log_every, on_chunk, chunk
        )
