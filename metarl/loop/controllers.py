"""Builders of the closed loop: the built-in controllers (registered in :mod:`metarl.loop.registry`),
the policy chain around RISE, and the transforms that carry its state.

The chains (error = the filtered error, eq3.2-eq3.3):
- rise: error -> RISE;
- oracle: error -> the exact inverse dynamics of the true plant (and, with ``oracle_disturbance``,
  the true d) -> RISE; oracle_nod: the same never cancelling d (the bound of a latent);
- baseline: error -> NN feedforward -> RISE with adaptive beta;
- cgan_z0 / cgan_nominal / cgan_best: error -> CGAN policy with z fixed at 0 / at the family's nominal
  plant's latent z_nom / at each true plant's best z (the generator fixed, against the plant's exact C_uss
  on the reference) -> RISE; cgan_ideal: the best z, switched to the loaded plant's best z at the payload
  step (the ceiling of any latent law);
- direct: error -> z-hat (+ dither) -> CGAN policy -> RISE -> the latent adaptation
  (metarl.modules.latent_window), from the prior ``gains.direct.z_init``; direct_nominal: the same from
  z_nom whatever that setting (the EKF's prior: the nominal plant);
- direct_paper: error -> z from the adaptor (eq4.14) -> CGAN policy -> RISE -> critic with
  continuous TD and replay (eq4.10) -> adaptor weights (eq4.12);
- indirect: error -> EKF theta-hat -> adaptor psi_w -> z -> CGAN policy -> RISE (the adaptor
  trained on D3 of the CGAN's data and cached beside its checkpoint);
- nominal_id: error -> the inverse dynamics of the family's nominal plant along x_d -> RISE (computed torque with
  the nominal model: non-adaptive, model-based);
- slotine_li: error -> the regressor feedforward Y(x, x_dot, x_r_dot, x_r_ddot) pi-hat with the gradient law
  (Slotine & Li 1987) -> RISE; slotine_li_composite: the same with the low-passed torque's prediction error
  (Slotine & Li 1989) -> RISE -> the applied control kept for the filter (metarl.modules.slotine_li).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

from metarl import keys
from metarl.analysis.adaptation_metrics import true_coefficients
from metarl.data.family import reference_problems
from metarl.data.steady_state import pad_harmonics
from metarl.envs import TrackingEnv
from metarl.loop.registry import (
    CONTROLLERS,
    ChainContext,
    ChainPart,
    Controller,
    adaptive_controllers,
    cgan_controllers,
    controller,
    register_controller,
    state_primer,
)
from metarl.modules.cgan_policy import (
    adaptive_cgan_state,
    best_latent,
    cgan_state,
    make_adaptive_cgan_policy,
    make_cgan_policy,
    make_switched_latent,
)
from metarl.modules.ekf import EKFConfig, ekf_state, make_ekf_modules
from metarl.modules.error import make_error_module
from metarl.modules.fault_detector import fault_detector_state, make_fault_detector
from metarl.modules.fourier_encoder import (
    EncodedFamilyCheck,
    FourierEncoderConfig,
    encoder_state,
    guard_state,
    make_encoded_family_guard,
    make_fourier_encoder,
)
from metarl.modules.indirect import IndirectAdaptorConfig, make_indirect_latent
from metarl.modules.latent_tracking import make_tracking_modules, tracking_state
from metarl.modules.latent_window import TRACKING_LAWS, LatentAdaptationConfig, latent_state, make_latent_modules
from metarl.modules.meta_rl import DirectPaperConfig, direct_paper_state, make_direct_paper_modules
from metarl.modules.oracle import make_nominal_feedforward, make_oracle_feedforward
from metarl.modules.rise import RISEConfig, make_rise_module, rise_state
from metarl.modules.rise_nn import RISENNConfig, make_nn_feedforward, nn_state
from metarl.modules.slotine_li import SlotineLiConfig, make_slotine_li_modules, slotine_li_state
from metarl.training.cgan import load_cgan, stored_data_config
from metarl.training.indirect import ensure_latent_adaptor
from metarl.training.meta_generator import ensure_meta_generator

log = logging.getLogger(__name__)

__all__ = [
    "CONTROLLERS",
    "GainsConfig",
    "policy_chain",
    "make_policy",
    "make_closed_loop",
    "state_primer",
    "best_latent_for",
    "nominal_latent_for",
    "tunable_parameters",
    "adaptive_controllers",
    "cgan_controllers",
]


@dataclass
class GainsConfig:
    """Gains of every controller of the manipulator recipes."""

    rise: RISEConfig = field(default_factory=RISEConfig)
    """RISE regulator shared by all controllers (Table 3: alpha 5, k 20, lambda0 diag(4, 2))"""
    baseline: RISENNConfig = field(default_factory=RISENNConfig)
    """the RISE-NN baseline with adaptive beta"""
    oracle_disturbance: bool = True
    """the oracle's feedforward also cancels the true disturbance d(t)"""
    cgan_checkpoint: str | None = None
    """trained CGAN (recipes/train_cgan.py) for the cgan_*, direct and indirect controllers"""
    sac_checkpoint: str | None = None
    """the residual SAC agent of controller sac (recipes/train_agent.py; the manipulator recipe trains and caches one
    when unset)"""
    ppo_checkpoint: str | None = None
    """the residual PPO agent of controller ppo (recipes/train_agent.py kind=ppo; trained and cached when unset)"""
    rl2_checkpoint: str | None = None
    """the history-conditioned (RL²-style) residual agent of controller rl2 (recipes/train_agent.py kind=rl2; trained
    and cached when unset)"""
    direct: LatentAdaptationConfig = field(default_factory=LatentAdaptationConfig)
    """the direct controller's windowed latent adaptation (metarl.modules.latent_window; beta = 0, Table 3)"""
    direct_paper: DirectPaperConfig = field(default_factory=DirectPaperConfig)
    """critic, reward and adaptor of the paper's direct (Meta-RL) approach, eq4.10-eq4.14 (beta = 0, Table 3)"""
    generator_refresh: int = 10
    """control periods between evaluations of the generator and its Jacobian in the adaptive
    controllers (first-order hold in z between them; 1 = every period)"""
    ekf: EKFConfig = field(default_factory=EKFConfig)
    """the EKF identifier of the indirect approach"""
    indirect: IndirectAdaptorConfig = field(default_factory=IndirectAdaptorConfig)
    """the indirect adaptor psi_w(theta-hat) -> z and its training on D3"""
    slotine_li: SlotineLiConfig = field(default_factory=SlotineLiConfig)
    """the Slotine-Li adaptive feedforward on the plant's regressor (slotine_li, slotine_li_composite)"""
    encoder: FourierEncoderConfig = field(default_factory=FourierEncoderConfig)
    """the FourierEncoder (eq3.13) at the head of the chain when the env's reference is encoded
    (env.reference.source=encoder)"""
    encoder_check: EncodedFamilyCheck = field(default_factory=EncodedFamilyCheck)
    """the family check of the encoded reference against the CGAN's trained ranges, once the encoder has settled"""

    def __post_init__(self):
        if self.generator_refresh < 1:
            raise ValueError(f"generator_refresh must be >= 1, got {self.generator_refresh}")


# --- the built-in controllers ----------------------------------------------------------------


def _rise_alone(ctx: ChainContext) -> ChainPart:
    return ChainPart(rise_alone=True)


def _oracle(cancel_d: bool):
    def build(ctx: ChainContext) -> ChainPart:
        return ChainPart([make_oracle_feedforward(ctx.env.plant, ctx.gains.oracle_disturbance and cancel_d)])

    return build


def _baseline(ctx: ChainContext) -> ChainPart:
    cfg = ctx.gains
    return ChainPart(
        [make_nn_feedforward(cfg.baseline, ctx.n_dof, ctx.env.reference.omega, ctx.dt)],
        state=nn_state(cfg.baseline, ctx.n_dof, ctx.batch),
        rise=dataclasses.replace(cfg.rise, beta=cfg.baseline.beta0, beta_rate=cfg.baseline.beta_rate),
    )


def _cgan_fixed(ctx: ChainContext) -> ChainPart:
    return ChainPart([make_cgan_policy(ctx.cgan, ctx.z_init)], state=cgan_state(ctx.cgan, ctx.batch))


def _cgan_nominal(ctx: ChainContext) -> ChainPart:
    return _cgan_fixed(dataclasses.replace(ctx, z_init=nominal_latent_for(ctx.env, ctx.cgan)))


def _cgan_best(ctx: ChainContext) -> ChainPart:
    return _cgan_fixed(dataclasses.replace(ctx, z_init=best_latent_for(ctx.env, ctx.cgan)))


def _cgan_ideal(ctx: ChainContext) -> ChainPart:
    env, z_best = ctx.env, best_latent_for(ctx.env, ctx.cgan)
    ff = _cgan_fixed(dataclasses.replace(ctx, z_init=z_best))
    if env.cfg.events.load_time is not None:
        z_loaded = best_latent_for(env, ctx.cgan, env.events.loaded(env.base_params))
        ff.before.insert(0, make_switched_latent(z_best, z_loaded, env.cfg.events.load_time))
    return ff


def _direct_from(prior: str | None):
    """The direct controller from the prior ``prior`` (None: gains.direct.z_init)."""

    def build(ctx: ChainContext) -> ChainPart:
        cgan, gains = ctx.cgan, ctx.gains
        start = prior or gains.direct.z_init
        if start == "nominal" and not isinstance(ctx.env, TrackingEnv):
            raise ValueError("gains.direct.z_init=nominal needs the manipulator's env (on the spine, set gains.z_init)")
        z_init = nominal_latent_for(ctx.env, cgan) if start == "nominal" else ctx.z_init
        log.info(
            "direct (law %s) starts from z(0) = %s (%s prior)",
            gains.direct.law,
            [round(v, 4) for v in z_init[0].tolist()],
            start,
        )
        return _direct(ctx, z_init)

    return build


def _direct(ctx: ChainContext, z_init: torch.Tensor) -> ChainPart:
    cgan, gains = ctx.cgan, ctx.gains
    if gains.direct.generator == "meta":
        cgan = _meta_generator(ctx)
    tracking = gains.direct.law in TRACKING_LAWS
    make, state = (make_tracking_modules, tracking_state) if tracking else (make_latent_modules, latent_state)
    source, after = make(gains.direct, cgan, z_init, ctx.dt, float(ctx.env.reference.omega))
    return ChainPart(
        [source, make_adaptive_cgan_policy(cgan, ctx.dt, gains.generator_refresh)],
        after,
        {**state(cgan, ctx.batch), **adaptive_cgan_state(cgan, ctx.batch)},
    )


def _meta_generator(ctx: ChainContext):
    """The CGAN whose generator is fine-tuned through the tracking law's closed loop (metarl.training.meta_generator),
    trained and cached beside gains.cgan_checkpoint; the training's law is gains.direct's with law=tracking."""
    gains = ctx.gains
    if not isinstance(ctx.env, TrackingEnv):
        raise ValueError(
            "gains.direct.generator=meta needs the manipulator's env (the spine has no meta-trained generator)"
        )
    law = dataclasses.replace(gains.direct, law="tracking")
    path = ensure_meta_generator(
        gains.cgan_checkpoint, stored_data_config(ctx.cgan_meta), law, gains.direct.meta, ctx.progress
    )
    log.info("direct runs the meta-trained generator %s", path)
    return load_cgan(path)[0]


def _direct_paper(ctx: ChainContext) -> ChainPart:
    cgan, gains = ctx.cgan, ctx.gains
    latent, after = make_direct_paper_modules(gains.direct_paper, ctx.z_init, ctx.n_dof, ctx.dt)
    return ChainPart(
        [latent, make_adaptive_cgan_policy(cgan, ctx.dt, gains.generator_refresh)],
        after,
        {
            **direct_paper_state(gains.direct_paper, ctx.n_dof, cgan.cfg.latent_dim, ctx.batch),
            **adaptive_cgan_state(cgan, ctx.batch),
        },
    )


def _indirect(ctx: ChainContext) -> ChainPart:
    env, cgan, cfg = ctx.env, ctx.cgan, ctx.gains
    adaptor = ensure_latent_adaptor(
        cfg.cgan_checkpoint, cgan, stored_data_config(ctx.cgan_meta), env.plant, cfg.indirect, ctx.progress
    )
    log.info("indirect starts from theta-hat(0) = the nominal plant (the EKF's prior)")
    ekf, memory = make_ekf_modules(env.plant, env.nominal.expand(ctx.batch, -1), cfg.ekf, ctx.dt)
    return ChainPart(
        [ekf, make_indirect_latent(adaptor), make_adaptive_cgan_policy(cgan, ctx.dt, cfg.generator_refresh)],
        [memory],
        {**ekf_state(env.plant, ctx.batch, cfg.ekf), **adaptive_cgan_state(cgan, ctx.batch)},
    )


def _nominal_id(ctx: ChainContext) -> ChainPart:
    return ChainPart([make_nominal_feedforward(ctx.env.plant, ctx.env.nominal)])


def _slotine_li(composite: bool):
    def build(ctx: ChainContext) -> ChainPart:
        env, gains = ctx.env, ctx.gains
        before, after = make_slotine_li_modules(
            env.plant,
            env.nominal,
            env.uncertain,
            gains.rise.lambda0,
            gains.rise.lambda1,
            gains.slotine_li,
            ctx.dt,
            composite,
        )
        return ChainPart(before, after, slotine_li_state(env.plant, ctx.batch, composite))

    return build


PRIORS = {
    "zero": "z(0) = 0 (the latent prior's centre)",
    "nominal": "z(0) = z_nom (the nominal plant's latent on the run's reference)",
}


def _base_param_count(ctx: ChainContext) -> int:
    return ctx.env.plant.base_params(ctx.env.nominal[None]).shape[-1]


def _latent_dim(ctx: ChainContext) -> int:
    return ctx.cgan.cfg.latent_dim


for _c in (
    Controller("rise", _rise_alone, spine=True, fused="metarl.loop.fused.loop:FusedFeedforwardLoop"),
    Controller("oracle", _oracle(True), fused="metarl.loop.fused.loop:FusedFeedforwardLoop"),
    Controller(
        "oracle_nod",
        _oracle(False),
        same_without_disturbance="oracle",
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller(
        "baseline",
        _baseline,
        tunable=lambda ctx: ctx.gains.baseline.n_features * ctx.n_dof + 1,
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller(
        "cgan_z0",
        _cgan_fixed,
        needs_cgan=True,
        spine=True,
        tunable=_latent_dim,
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller(
        "cgan_nominal",
        _cgan_nominal,
        needs_cgan=True,
        tunable=_latent_dim,
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller(
        "cgan_best",
        _cgan_best,
        needs_cgan=True,
        tunable=_latent_dim,
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller("cgan_ideal", _cgan_ideal, needs_cgan=True, tunable=_latent_dim),
    Controller(
        "direct",
        _direct_from(None),
        needs_cgan=True,
        adaptive=True,
        spine=True,
        tunable=_latent_dim,
        prior=lambda g: PRIORS[g.direct.z_init],
        fused="metarl.loop.fused.tracking_loop:direct_loop",
    ),
    Controller(
        "direct_nominal",
        _direct_from("nominal"),
        needs_cgan=True,
        adaptive=True,
        tunable=_latent_dim,
        prior=lambda g: PRIORS["nominal"],
    ),
    Controller(
        "direct_paper",
        _direct_paper,
        needs_cgan=True,
        adaptive=True,
        spine=True,
        tunable=_latent_dim,
        prior=lambda g: "z(0) = 0 (eq4.14's z(0))",
        fused="metarl.loop.fused.loop:FusedFeedforwardLoop",
    ),
    Controller(
        "indirect",
        _indirect,
        needs_cgan=True,
        adaptive=True,
        tunable=_latent_dim,
        prior=lambda g: "theta-hat(0) = the nominal plant (the EKF's)",
        fused="metarl.loop.fused.indirect_loop:FusedIndirectLoop",
    ),
    Controller("nominal_id", _nominal_id, fused="metarl.loop.fused.loop:FusedFeedforwardLoop"),
    Controller(
        "slotine_li",
        _slotine_li(False),
        tunable=_base_param_count,
        log_keys=(keys.SLI_THETA,),
        fused="metarl.loop.fused.slotine_li_loop:FusedSlotineLiLoop",
    ),
    Controller(
        "slotine_li_composite",
        _slotine_li(True),
        tunable=_base_param_count,
        log_keys=(keys.SLI_THETA,),
        fused="metarl.loop.fused.slotine_li_loop:FusedSlotineLiLoop",
    ),
):
    register_controller(_c)


def same_without_disturbance() -> dict[str, str]:
    """controller -> the one whose closed loop it equals exactly when d = 0."""
    return {n: c.same_without_disturbance for n, c in CONTROLLERS.items() if c.same_without_disturbance}


# --- the chain ---------------------------------------------------------------------------------


def chain_context(
    spec: Controller, env, gains, n_dof: int, z_init: torch.Tensor | None = None, progress: bool = True
) -> ChainContext:
    """The builder's context: the CGAN loaded (and checked against the plant's ``n_dof``) for a controller that needs
    one."""
    cgan = meta = None
    if spec.needs_cgan:
        if gains.cgan_checkpoint is None:
            raise ValueError(
                f"controller {spec.name!r} needs gains.cgan_checkpoint (train one with recipes/train_cgan.py)"
            )
        cgan, meta = load_cgan(gains.cgan_checkpoint)
        if cgan.n_dof != n_dof:
            raise ValueError(
                f"the CGAN {gains.cgan_checkpoint} was trained for {cgan.n_dof} DoF, the plant has {n_dof}"
            )
        if z_init is None:
            z_init = torch.zeros(env.batch_size[0], cgan.cfg.latent_dim, dtype=torch.float64)
    return ChainContext(env, gains, cgan, z_init, meta, n_dof, progress)


def around_rise(ff: ChainPart, error, rise_cfg: RISEConfig, dt: float) -> tuple[list, RISEConfig]:
    """The chain error -> the controller's modules -> RISE -> its modules after RISE, and RISE's gains
    (the controller's own, if it changes them)."""
    rise_cfg = ff.rise or rise_cfg
    return [error, *ff.before, make_rise_module(rise_cfg, dt, feedforward=not ff.rise_alone), *ff.after], rise_cfg


def policy_chain(
    name: str, env: TrackingEnv, cfg: GainsConfig, z_init: torch.Tensor | None = None, progress: bool = True
) -> tuple[TensorDictSequential, dict]:
    """The controller ``name`` as a TensorDictSequential (error -> its modules -> RISE -> its
    modules after RISE; see the module docstring) and its carried state, key -> (spec, initial value).
    ``z_init`` (B, l_z): the latent a CGAN controller starts from (default 0); ``progress``: a bar for
    training a part the controller needs (the indirect adaptor)."""
    spec = controller(name)
    n, B, dt = env.plant.n_dof, env.batch_size[0], env.dt
    cfg.rise.check_joints(n, "gains.rise")
    ctx = chain_context(spec, env, cfg, n, z_init, progress)
    ff = spec.build(ctx)
    chain, rise_cfg = around_rise(ff, make_error_module(cfg.rise.lambda0, cfg.rise.lambda1), cfg.rise, dt)
    chain, state = with_encoder(chain, {**ff.state, **rise_state(rise_cfg, n, B)}, env, cfg, ctx.cgan_meta)
    return TensorDictSequential(*chain), state


def reads_description(modules) -> bool:
    """Whether any of ``modules`` reads the reference's TFS description (C_xd, omega)."""
    return any(k in (keys.REF_COEFFS, keys.REF_OMEGA) for m in modules for k in m.in_keys)


def with_encoder(modules: list, state: dict, env, cfg: GainsConfig, cgan_meta: dict | None = None) -> tuple[list, dict]:
    """``modules`` with the FourierEncoder (and, when the CGAN's data are known, the family check of what it encodes) at
    their head when the env's reference is encoded and a module reads (C_xd, omega); else ``modules`` as they are."""
    if (
        not getattr(env, "encoded", False)
        or not reads_description(modules)
        or any(keys.REF_COEFFS in m.out_keys for m in modules)
    ):
        return modules, state
    n, B = env.plant.n_dof, env.batch_size[0]
    head = [make_fourier_encoder(cfg.encoder, env.dt)]
    state = {**encoder_state(cfg.encoder, n, B), **state}
    if cgan_meta is not None:
        data = stored_data_config(cgan_meta)
        head.append(
            make_encoded_family_guard(
                cfg.encoder_check, lambda C, w: reference_problems(C, w, data, n), env.dt, cfg.encoder.omega0
            )
        )
        state = {**guard_state(B), **state}
    return head + list(modules), state


def make_policy(
    name: str, env: TrackingEnv, cfg: GainsConfig, progress: bool = True
) -> tuple[TensorDictSequential, TensorDictPrimer]:
    """The controller ``name`` as a TensorDictSequential and the primer of its carried state (see
    :func:`policy_chain`)."""
    policy, state = policy_chain(name, env, cfg, progress=progress)
    return policy, state_primer(state, env.batch_size[0])


def best_latent_for(env: TrackingEnv, cgan, params: torch.Tensor | None = None) -> torch.Tensor:
    """The best z (B, l_z) of each of the env's true plants (or (N, l_z) of the plants ``params`` (N, P)) on its
    reference (generator fixed)."""
    params = env.base_params if params is None else params
    if not env.reference.shared and params.shape[0] == 1:  # one plant (the nominal) on each plant's own reference
        params = params.expand(env.reference.coeffs.shape[0], -1)
    B = params.shape[0]
    omega = torch.full((B,), env.reference.omega, dtype=torch.float64)
    target = true_coefficients(env, params, cgan.n_u)
    z, _ = best_latent(cgan, pad_harmonics(env.reference.coeffs.expand(B, -1, -1), cgan.n_x), omega, target)
    return z


def nominal_latent_for(env: TrackingEnv, cgan) -> torch.Tensor:
    """z_nom (B, l_z): the best z of the family's nominal plant on the env's reference (the same for every plant, or on
    each plant's own reference; computed offline, as :func:`best_latent_for` of the nominal parameters)."""
    return best_latent_for(env, cgan, env.nominal.reshape(1, -1)).expand(env.batch_size[0], -1).clone()


def make_closed_loop(
    name: str, env: TrackingEnv, cfg: GainsConfig, fault_detector=None, progress: bool = True
) -> tuple[TransformedEnv, TensorDictSequential]:
    """The env with InitTracker and the controller's primers, and the policy; with a
    :class:`~metarl.modules.fault_detector.FaultDetectorConfig`, the discriminator of
    ``cfg.cgan_checkpoint`` watches the applied control (appended after the controller)."""
    policy, state = policy_chain(name, env, cfg, progress=progress)
    if fault_detector is not None:
        if cfg.cgan_checkpoint is None:
            raise ValueError("the fault detector needs gains.cgan_checkpoint (its discriminator)")
        cgan, _ = load_cgan(cfg.cgan_checkpoint)
        omega = env.reference.omega
        state = {**state, **fault_detector_state(cgan, fault_detector, env.dt, omega, env.batch_size[0])}
        modules, state = with_encoder(
            [*policy.module, make_fault_detector(cgan, fault_detector, env.dt, omega)], state, env, cfg
        )
        policy = TensorDictSequential(*modules)
    return TransformedEnv(env, Compose(InitTracker(), state_primer(state, env.batch_size[0]))), policy


def tunable_parameters(name: str, env: TrackingEnv, cfg: GainsConfig) -> int:
    """N_p of Table 3: the parameters the policy tunes online (the baseline's output weights
    and beta-hat; the latent z of the CGAN controllers; none for RISE alone and the oracle)."""
    spec = controller(name)
    return 0 if spec.tunable is None else spec.tunable(chain_context(spec, env, cfg, env.plant.n_dof))


def _agent_builder(kind: str):
    def build(ctx: ChainContext) -> ChainPart:
        # function-local: the agents (SAC, PPO, their collectors and losses) load only when an agent is built
        from metarl.agents.controller import agent_part

        return agent_part(kind, ctx)

    return build


for _kind in ("sac", "ppo", "rl2"):  # the trained agents (metarl.agents.controller): residuals over nominal_id
    register_controller(Controller(_kind, _agent_builder(_kind)))
