"""The indirect approach's closed loop of an analytic plant, fused: ``engine="fused"`` for ``indirect``.

:class:`FusedIndirectLoop` runs the module chain of ``policy_chain("indirect", ...)`` (the EKF identifier, the
adaptor psi_w, the held CGAN feedforward and RISE) on the analytic model of a plant with ``compiled_accel``,
its analytic Jacobian cfuncs and ``compiled_kernel_params`` (the manipulator has them; docs/adding_a_plant.md),
every control step compiled (:func:`metarl.loop.fused.indirect_kernel.indirect_steps`). The modules are built
first, so every gain and shape is checked as for the chain, and their constants are what the kernel uses. The
generator is refreshed every ``generator_refresh`` periods inside the kernel, with the compiled generator (per plant) at
every batch size. The log has the module chain's keys and layout;
tested equal to it to the float32 rounding of the adaptor's MLP (the torch module's GEMM and the kernel sum in
different orders).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from metarl import keys
from metarl.envs import TrackingEnv
from metarl.envs.compiled_step import PlantState, friction_constants
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.generator_kernel import PackedGenerator
from metarl.loop.fused.indirect_kernel import (
    AdaptorNet,
    EKFConstants,
    IndirectLaw,
    IndirectState,
    indirect_steps,
    indirect_steps_serial,
)
from metarl.loop.fused.loop import (
    ControllerConstants,
    FusedLoop,
    LogColumn,
    chain_modules,
    fused_unsupported,
    generator_record,
    has_analytic_jacobian,
    label_for,
    log_layout,
    log_offsets,
    plant_model,
    plant_tables,
    with_true_positions,
)
from metarl.loop.fused.step_kernel import Chunk
from metarl.loop.rollout import RunOptions, run_options
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.ekf import EKFIdentifier
from metarl.modules.error import FilteredError
from metarl.modules.indirect import LatentAdaptor
from metarl.modules.rise import RISE


def indirect_layout(n: int, lz: int, n_params: int) -> list[LogColumn]:
    """The columns of one row of the indirect kernel's log: the direct kernel's up to e, then z and theta-hat."""
    return [*log_layout(n, lz)[:9], LogColumn(keys.LATENT_Z, lz), LogColumn(keys.EKF_THETA, n_params)]


def pack_mlp(net: nn.Sequential) -> PackedGenerator:
    """An MLP [Linear, LeakyReLU] * L + Linear (metarl.modules.cgan.mlp) as the generator kernel's record, untransformed
    output (std 1, mean 0)."""
    layers = list(net)
    linears, acts = layers[0::2], layers[1::2]
    if not (
        all(isinstance(m, nn.Linear) for m in linears)
        and all(isinstance(m, nn.LeakyReLU) for m in acts)
        and len(layers) % 2 == 1
        and len({m.negative_slope for m in acts}) <= 1
    ):
        raise ValueError(f"pack_mlp takes [Linear, LeakyReLU] * L + Linear with one slope, got {net}")
    slope = acts[0].negative_slope if acts else 0.0
    dims = [linears[0].in_features] + [m.out_features for m in linears]
    d_out = dims[-1]
    return PackedGenerator(
        np.concatenate([m.weight.detach().numpy().T.ravel() for m in linears]).astype(np.float32),
        np.concatenate([m.bias.detach().numpy() for m in linears]).astype(np.float32),
        np.array(dims, dtype=np.int64),
        float(slope),
        np.ones(d_out, np.float32),
        np.zeros(d_out, np.float32),
    )


def ekf_constants(ekf: EKFIdentifier) -> EKFConstants:
    """The kernel's record of the torch EKF's constants and its model plant's compiled functions."""
    c, model = ekf.cfg, ekf.plant
    init_dist = np.zeros(ekf.n_d)
    if c.disturbance == "oscillator":
        init_dist[-1] = c.oscillator_omega**2
    return EKFConstants(
        np.ascontiguousarray(ekf.nominal.numpy()),
        np.ascontiguousarray(ekf.idx.numpy().astype(np.int64)),
        np.ascontiguousarray(ekf.Q.numpy()),
        np.ascontiguousarray(ekf.P0.numpy()),
        init_dist,
        float(c.meas_std**2),
        float(c.fading),
        float(c.theta_min),
        float(c.theta_max),
        friction_constants(model.friction_cfg),
        c.disturbance == "oscillator",
        float(ekf.dt),
        model.compiled_kernel_params,
        model.compiled_accel,
        model.compiled_accel_jacobian,
        model.compiled_kernel_params_jacobian,
    )


def adaptor_net(
    adaptor: LatentAdaptor, x_coeffs: torch.Tensor, omega: torch.Tensor
) -> tuple[AdaptorNet, PackedGenerator]:
    """The kernel's records of the adaptor psi_w: each plant's standardised label (as LatentAdaptor.forward_latent),
    its MLP."""
    with torch.no_grad():
        label = adaptor.cgan.normalized_label(x_coeffs, omega).to(torch.float32)
    return (
        AdaptorNet(
            np.ascontiguousarray(label.numpy()),
            np.ascontiguousarray(adaptor.denominator.numpy()),
            np.ascontiguousarray(adaptor.known.numpy()),
        ),
        pack_mlp(adaptor.net),
    )


class FusedIndirectLoop(FusedLoop):
    """The indirect controller (``policy_chain("indirect", env, cfg)``) and ``env`` as one compiled loop."""

    @staticmethod
    def unsupported(env: TrackingEnv, cfg, controller: str) -> list[str]:
        """What this loop cannot run beyond :func:`fused_unsupported`'s common rules."""
        if not (has_analytic_jacobian(env.plant) and env.plant.compiled_kernel_params is not None):
            return [
                f"indirect needs the plant's analytic Jacobian cfuncs and compiled_kernel_params ({env.plant.name!r} "
                "lacks them; docs/adding_a_plant.md)"
            ]
        return []

    def __init__(self, env: TrackingEnv, cfg, controller: str = "indirect"):
        found = chain_modules(controller, env, cfg, fused_unsupported(controller, env, cfg, loop=FusedIndirectLoop))
        self.env = env
        self.error, self.rise, self.ekf = found[FilteredError], found[RISE], found[EKFIdentifier]
        self.adaptor, self.policy = found[LatentAdaptor], found[AdaptiveCGANPolicy]
        self.cgan = CompiledCGAN.of(self.policy.cgan)  # the refreshes' generator: the compiled pass for a few plants

    def run(self, options: RunOptions | None = None, **overrides) -> TensorDict:
        """The episode from a reset; the same contract as :func:`metarl.loop.rollout.run_closed_loop`."""
        log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
        env = self.env
        env.reset()
        B, n = env.batch_size[0], env.plant.n_dof
        cgan, R, env_plant = self.cgan, self.policy.refresh_every, env.plant
        plant = plant_tables(env)
        x_coeffs, omega = label_for(cgan, env.reference.coeffs, env.reference.omega, B)
        lz = cgan.cfg.latent_dim
        ctl = ControllerConstants(
            self.error, self.rise, None, None, None, cgan, B, float(env.reference.omega), np.zeros((B, lz))
        )
        ekf, (adaptor, net) = ekf_constants(self.ekf), adaptor_net(self.adaptor, x_coeffs, omega)
        S, n_params, nc = self.ekf.cfg.state_size(n, self.ekf.P), len(env_plant.param_names), ctl.nc
        zeros = lambda *s: np.zeros((B, *s))  # noqa: E731
        state = IndirectState(
            nu=zeros(n),
            u0=zeros(n),
            mean=zeros(S),
            cov=zeros(S, S),
            u_prev=zeros(n),
            theta=zeros(n_params),
            z=zeros(lz),
            c_hold=zeros(n, nc),
            j_hold=zeros(n, nc, lz),
            z_hold=zeros(lz),
        )
        q, qd = env.backend.q.numpy().copy(), env.backend.qd.numpy().copy()
        status = np.zeros((B, 2), dtype=np.int64)
        gen, label = generator_record(cgan, x_coeffs, omega)  # the compiled generator in the kernel at every batch size
        layout, io = with_true_positions(indirect_layout(n, lz, n_params), env)
        gains = ctl.gains._replace(refresh_every=R, label=label, log=log_offsets(layout))
        law, x, model = IndirectLaw(ekf, adaptor, net, gen), PlantState(q, qd), plant_model(env)
        steps = indirect_steps if B > 1 else indirect_steps_serial  # one plant: no parallel region to launch
        no_table = np.zeros((B, 0, n))

        def kernel(k0, k1, io, buf):
            steps(Chunk(k0, k1, k0, no_table, buf, status), plant, model, gains, law, x, state, io)

        return self._run_whole_chunks(
            kernel, layout, io, q, qd, status, log_keys, desc, progress, partial_log_path, log_every, on_chunk, chunk
        )
