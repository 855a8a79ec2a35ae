"""Builders of the closed loop: a policy chain and the transforms that carry its state."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictSequential
from torchrl.data import Composite
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

from metarl.envs import TrackingEnv
from metarl.modules.ekf import EKFConfig, ekf_state, make_ekf_modules
from metarl.modules.error import make_error_module
from metarl.modules.indirect import IndirectAdaptorConfig
from metarl.modules.latent_window import LatentAdaptationConfig, latent_state, make_latent_modules
from metarl.modules.meta_rl import DirectConfig, direct_state, make_direct_modules
from metarl.modules.oracle import make_oracle_feedforward
from metarl.modules.rise import RISEConfig, make_rise_module, rise_state
from metarl.modules.rise_nn import RISENNConfig, make_nn_feedforward, nn_state

CONTROLLERS = ("rise", "oracle", "oracle_nod", "baseline", "cgan_z0", "cgan_best", "cgan_ideal", "direct", "direct_paper", "indirect")
ADAPTIVE = ("direct", "direct_paper", "indirect")  # the controllers that adapt z online
CGAN_CONTROLLERS = ("cgan_z0", "cgan_best", "cgan_ideal", *ADAPTIVE)  # the controllers that need a trained CGAN
SAME_WITHOUT_DISTURBANCE = {"oracle_nod": "oracle"}  # controller -> the one whose closed loop it equals exactly when d = 0


@dataclass
class ControllersConfig:
    """Gains of every controller of the manipulator recipes."""

    rise: RISEConfig = field(default_factory=RISEConfig)
    """RISE regulator shared by all controllers (Table 3: alpha 5, k 20, lambda0 diag(4, 2))"""
    baseline: RISENNConfig = field(default_factory=RISENNConfig)
    """the RISE-NN baseline with adaptive beta"""
    oracle_disturbance: bool = True
    """the oracle's feedforward also cancels the true disturbance d(t)"""
    cgan_checkpoint: str | None = None
    """trained CGAN (recipes/train_cgan.py) for the cgan_*, direct and indirect controllers"""
    direct: LatentAdaptationConfig = field(default_factory=LatentAdaptationConfig)
    """the direct controller's windowed latent adaptation (metarl.modules.latent_window; beta = 0, Table 3)"""
    direct_paper: DirectConfig = field(default_factory=DirectConfig)
    """critic, reward and adaptor of the paper's direct (Meta-RL) approach, eq4.10-eq4.14 (beta = 0, Table 3)"""
    generator_refresh: int = 10
    """control periods between evaluations of the generator and its Jacobian in the adaptive
    controllers (first-order hold in z between them; 1 = every period)"""
    ekf: EKFConfig = field(default_factory=EKFConfig)
    """the EKF identifier of the indirect approach"""
    indirect: IndirectAdaptorConfig = field(default_factory=IndirectAdaptorConfig)
    """the indirect adaptor psi_w(theta-hat) -> z and its training on D3"""


def state_primer(state: dict, batch: int) -> TensorDictPrimer:
    """The TensorDictPrimer of carried state given as key -> (spec, initial value)."""
    return TensorDictPrimer(
        Composite({k: spec for k, (spec, _) in state.items()}, shape=(batch,)),
        default_value={k: v for k, (_, v) in state.items()},
        reset_key="_reset",
    )


def policy_chain(name: str, env: TrackingEnv, cfg: ControllersConfig) -> tuple[TensorDictSequential, dict]:
    """The controller ``name`` as a TensorDictSequential and its carried state, key -> (spec, initial value).

    Chains: rise = error -> RISE; oracle = error -> exact inverse dynamics (and, with
    ``oracle_disturbance``, the true d) -> RISE; oracle_nod = the same never cancelling d (the
    bound of a latent, which cannot cancel d);
    baseline = error -> NN feedforward -> RISE with adaptive beta; cgan_z0 = error -> CGAN
    policy with z fixed at 0 -> RISE; cgan_best = the same with z fixed at the best z for each
    true plant (found with the generator fixed against the plant's exact C_uss on the
    reference); cgan_ideal = the best z, switched to the loaded plant's best z at the payload step
    (what perfect, instantaneous adaptation of z could reach: the ceiling of any latent law); direct = error -> z-hat (+ dither) -> CGAN
    policy -> RISE -> the windowed latent adaptation (metarl.modules.latent_window); direct_paper =
    error -> z from the adaptor (eq4.14) -> CGAN policy -> RISE -> critic with continuous TD and
    replay (eq4.10) -> adaptor weights (eq4.12); indirect = error -> EKF theta-hat -> adaptor psi_w -> z -> CGAN policy
    -> RISE (the adaptor trained on D3 of the CGAN's data and cached beside its checkpoint).
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")
    n, B, dt = env.plant.n_dof, env.batch_size[0], env.dt
    rise_cfg = cfg.rise
    if cfg.generator_refresh < 1:
        raise ValueError(f"generator_refresh must be >= 1, got {cfg.generator_refresh}")
    if len(rise_cfg.lambda0) != n:
        raise ValueError(f"rise.lambda0 has {len(rise_cfg.lambda0)} entries, the plant has {n} joints")
    chain = [make_error_module(rise_cfg.lambda0, rise_cfg.lambda1)]
    state, after_rise = {}, []
    if name in ("oracle", "oracle_nod"):
        chain.append(make_oracle_feedforward(env.plant, cfg.oracle_disturbance and name == "oracle"))
    elif name in CGAN_CONTROLLERS:
        from metarl.cgan_training import load_cgan, stored_data_config
        from metarl.modules.cgan_policy import adaptive_cgan_state, make_adaptive_cgan_policy

        if cfg.cgan_checkpoint is None:
            raise ValueError(f"controller {name!r} needs gains.cgan_checkpoint (train one with recipes/train_cgan.py)")
        cgan, meta = load_cgan(cfg.cgan_checkpoint)
        z_init = torch.zeros(B, cgan.cfg.latent_dim, dtype=torch.float64)
        if name in ("cgan_best", "cgan_ideal"):
            z_init = best_latent_for(env, cgan)
        if name == "cgan_ideal" and env.cfg.events.load_time is not None:
            from metarl.modules.cgan_policy import make_switched_latent

            z_loaded = best_latent_for(env, cgan, env.events.loaded(env.base_params))
            chain.append(make_switched_latent(z_init, z_loaded, env.cfg.events.load_time))
        if name == "indirect":
            from metarl.modules.indirect import ensure_latent_adaptor, make_indirect_latent

            adaptor = ensure_latent_adaptor(cfg.cgan_checkpoint, cgan, stored_data_config(meta), env.plant, cfg.indirect)
            ekf, memory = make_ekf_modules(env.plant, env.nominal.expand(B, -1), cfg.ekf, dt)
            chain += [ekf, make_indirect_latent(adaptor), make_adaptive_cgan_policy(cgan, dt, cfg.generator_refresh)]
            after_rise = [memory]
            state.update(ekf_state(env.plant, B, cfg.ekf))
            state.update(adaptive_cgan_state(cgan, B))
        else:
            before, after_rise, ff_state = cgan_feedforward(name, cgan, z_init, n, dt, cfg.direct_paper, cfg.generator_refresh, cfg.direct)
            chain += before
            state.update(ff_state)
    elif name == "baseline":
        chain.append(make_nn_feedforward(cfg.baseline, n, env.reference.omega, dt))
        state.update(nn_state(cfg.baseline, n, B))
        rise_cfg = dataclasses.replace(rise_cfg, beta=cfg.baseline.beta0, beta_rate=cfg.baseline.beta_rate)
    chain.append(make_rise_module(rise_cfg, dt, feedforward=name != "rise"))
    state.update(rise_state(rise_cfg, n, B))
    return TensorDictSequential(*chain, *after_rise), state


def cgan_feedforward(name: str, cgan, z_init: torch.Tensor, n_dof: int, dt: float, direct_paper: DirectConfig, generator_refresh: int,
                     direct: LatentAdaptationConfig | None = None) -> tuple[list, list, dict]:
    """The CGAN steady-state policy of a controller for any plant: (modules before RISE, modules after
    RISE, carried state). ``direct``: z-hat (+ dither) -> the adaptive CGAN policy, and after RISE
    the windowed latent adaptation (``direct``); ``direct_paper``: z from the adaptor (eq4.14) -> the
    adaptive CGAN policy, and after RISE the critic with continuous TD and replay (eq4.10) -> the
    adaptor weights (eq4.12); any other name: the CGAN policy with z fixed at ``z_init`` (B, l_z)."""
    from metarl.modules.cgan_policy import adaptive_cgan_state, cgan_state, make_adaptive_cgan_policy, make_cgan_policy

    B = z_init.shape[0]
    if name == "direct":
        source, after_rise = make_latent_modules(direct or LatentAdaptationConfig(), cgan, z_init, dt)
        state = {**latent_state(cgan, B), **adaptive_cgan_state(cgan, B)}
        return [source, make_adaptive_cgan_policy(cgan, dt, generator_refresh)], after_rise, state
    if name == "direct_paper":
        latent, after_rise = make_direct_modules(direct_paper, z_init, n_dof, dt)
        state = {**direct_state(direct_paper, n_dof, cgan.cfg.latent_dim, B), **adaptive_cgan_state(cgan, B)}
        return [latent, make_adaptive_cgan_policy(cgan, dt, generator_refresh)], after_rise, state
    return [make_cgan_policy(cgan, z_init)], [], cgan_state(cgan, B)


def make_policy(name: str, env: TrackingEnv, cfg: ControllersConfig) -> tuple[TensorDictSequential, TensorDictPrimer]:
    """The controller ``name`` as a TensorDictSequential and the primer of its carried state (see :func:`policy_chain`)."""
    policy, state = policy_chain(name, env, cfg)
    return policy, state_primer(state, env.batch_size[0])


def best_latent_for(env: TrackingEnv, cgan, params: torch.Tensor | None = None) -> torch.Tensor:
    """The best z (B, l_z) of each of the env's true plants (or of the plants ``params`` (B, P)) on its
    reference (generator fixed)."""
    from metarl.adaptation_metrics import true_coefficients
    from metarl.data.steady_state import pad_harmonics
    from metarl.modules.cgan_policy import best_latent

    B = env.batch_size[0]
    omega = torch.full((B,), env.reference.omega, dtype=torch.float64)
    target = true_coefficients(env, env.base_params if params is None else params, cgan.n_u)
    z, _ = best_latent(cgan, pad_harmonics(env.reference.coeffs.expand(B, -1, -1), cgan.n_x), omega, target)
    return z


def make_closed_loop(name: str, env: TrackingEnv, cfg: ControllersConfig, fault_detector=None) -> tuple[TransformedEnv, TensorDictSequential]:
    """The env with InitTracker and the controller's primers, and the policy; with a
    :class:`~metarl.modules.fault_detector.FaultDetectorConfig`, the discriminator of
    ``cfg.cgan_checkpoint`` watches the applied control (appended after the controller)."""
    policy, state = policy_chain(name, env, cfg)
    if fault_detector is not None:
        from metarl.cgan_training import load_cgan
        from metarl.modules.fault_detector import fault_detector_state, make_fault_detector

        if cfg.cgan_checkpoint is None:
            raise ValueError("the fault detector needs gains.cgan_checkpoint (its discriminator)")
        cgan, _ = load_cgan(cfg.cgan_checkpoint)
        omega = env.reference.omega
        state = {**state, **fault_detector_state(cgan, fault_detector, env.dt, omega, env.batch_size[0])}
        policy = TensorDictSequential(*policy.module, make_fault_detector(cgan, fault_detector, env.dt, omega))
    return TransformedEnv(env, Compose(InitTracker(), state_primer(state, env.batch_size[0]))), policy


def tunable_parameters(name: str, env: TrackingEnv, cfg: ControllersConfig) -> int:
    """N_p of Table 3: the parameters the policy tunes online (the baseline's output weights
    and beta-hat; the latent z of the CGAN controllers; none for RISE alone and the oracle)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")
    if name == "baseline":
        return cfg.baseline.n_features * env.plant.n_dof + 1
    if name in CGAN_CONTROLLERS:
        from metarl.cgan_training import load_cgan

        return load_cgan(cfg.cgan_checkpoint)[0].cfg.latent_dim
    return 0
