"""The spine's closed loop: filtered error -> [CGAN steady-state policy, adapted] -> RISE
(virtual-DoF torques) -> [critic + adaptor] -> computed muscle control -> activations.

The controllers are the manipulator's registered ones with ``spine=True`` (metarl.loop.registry): only the
plant, the gains and the CMC stage at the end differ.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, InitTracker, TransformedEnv

from metarl.data.spine_steady_state import SpineInverseDynamics, SpineSteadyStateDataConfig, cached_spine_data
from metarl.data.steady_state import pad_harmonics
from metarl.envs.spine_env import SpineEnv, SpineEnvConfig
from metarl.fourier import tfs_fit_period
from metarl.loop.controllers import around_rise, chain_context, state_primer
from metarl.loop.registry import controller as registered
from metarl.modules.cgan import CGANConfig
from metarl.modules.cgan_policy import best_latent
from metarl.modules.cmc import CMCConfig, cmc_state, make_cmc_module
from metarl.modules.error import make_error_module
from metarl.modules.latent_window import LatentAdaptationConfig
from metarl.modules.meta_rl import DirectPaperConfig
from metarl.modules.rise import RISEConfig, rise_state
from metarl.training.cgan import CGANTrainConfig, ensure_cgan

SPINE_RISE = RISEConfig(
    k=300.0, beta=50.0, alpha=10.0, lambda0=[10.0, 10.0, 10.0], lambda1=[1.0, 1.0, 1.0]
)  # measured to track (the paper gives no spine gains)


def spine_direct() -> DirectPaperConfig:
    """The direct approach's critic and adaptor scaled to the spine (torques ~100 N m, errors ~0.01 rad;
    eta_w 1e4 and the projection |z_j| <= 4 measured on the F_FE task: unbounded, eta_w 3e4 and 1e5 drove z
    out of the generator's range after the load and the spine fell)."""
    return DirectPaperConfig(input_scale=[0.02, 0.2, 0.5, 2.0, 100.0], q=[20.0], r=[0.002], eta_w=1e4, z_bound=4.0)


@dataclass
class SpineGainsConfig:
    """Gains of the spine's controllers (torques on the 3 virtual DoF; CMC turns them into activations)."""

    rise: RISEConfig = field(default_factory=lambda: dataclasses.replace(SPINE_RISE))
    """RISE on the 3 virtual DoF (the paper gives no spine gains; k 300, beta 50, alpha 10, lambda0 10 measured to
    track)"""
    cgan_checkpoint: str | None = None
    """the spine's trained CGAN (recipes/spine.py trains and caches one) for cgan_z0 and direct"""
    z_init: list[float] | None = None
    """the latent the CGAN controllers start from (l_z values; None = 0, the prior's mean)"""
    direct: LatentAdaptationConfig = field(default_factory=lambda: LatentAdaptationConfig(law="realized"))
    """the direct controller's latent adaptation (the manipulator's laws and modules, metarl.modules.latent_window);
    the spine keeps the windowed realized law (the tracking laws' gains were tuned on the arm, not on the spine)"""
    direct_paper: DirectPaperConfig = field(default_factory=spine_direct)
    """critic, reward and adaptor of the paper's direct (Meta-RL) approach on the spine (eq4.10-eq4.14)"""
    generator_refresh: int = 10
    """control periods between evaluations of the generator and its Jacobian (first-order hold in z between)"""
    cmc: CMCConfig = field(default_factory=CMCConfig)
    """the static optimisation"""


@dataclass
class SpineCGANSourceConfig:
    """The spine's CGAN, trained (and cached) when ``gains.cgan_checkpoint`` is not given: its data, network, training
    and cache."""

    data: SpineSteadyStateDataConfig = field(default_factory=SpineSteadyStateDataConfig)
    """the spine's steady-state data it is trained on"""
    model: CGANConfig = field(default_factory=CGANConfig)
    """its sizes"""
    train: CGANTrainConfig = field(default_factory=lambda: CGANTrainConfig(steps=4000))
    """its optimisation"""
    cache: str = "checkpoints"
    """folder of the cached data set and CGAN (relative to the launch folder)"""


def spine_gains_with_cgan(
    gains: SpineGainsConfig, controllers, data_cfg, cgan_cfg, train_cfg, cache_dir, progress: bool = True
) -> SpineGainsConfig:
    """``gains`` with a CGAN checkpoint if a controller needs one: the given one, or the spine CGAN of
    these data, network and training settings (the data set and the CGAN generated, trained and cached
    in ``cache_dir`` if absent)."""
    if gains.cgan_checkpoint is not None or all(c == "rise" for c in controllers):
        return gains
    data = cached_spine_data(data_cfg, cache_dir, progress)
    return dataclasses.replace(
        gains, cgan_checkpoint=str(ensure_cgan(data_cfg, cgan_cfg, train_cfg, cache_dir, progress, data=data))
    )


def make_spine_loop(
    env_cfg: SpineEnvConfig, controller: str = "rise", gains: SpineGainsConfig | None = None
) -> tuple[TransformedEnv, TensorDictSequential]:
    """The spine env with InitTracker and the carried state's primer, and the policy of ``controller``
    (a registered controller with ``spine=True``; metarl.loop.controllers): error -> its modules ->
    RISE -> its modules after RISE -> CMC. rise = error -> RISE -> CMC; cgan_z0 = error -> CGAN policy
    (z = gains.z_init) -> RISE -> CMC; direct_paper and direct as on the manipulator."""
    gains = gains or SpineGainsConfig()
    spec = registered(controller, spine=True)
    rise = gains.rise
    if len(rise.lambda0) != 3 or len(rise.lambda1) != 3:
        raise ValueError(
            f"gains.rise.lambda0 and lambda1 need 3 entries (the virtual DoF), got {rise.lambda0}, {rise.lambda1}"
        )
    if gains.generator_refresh < 1:
        raise ValueError(f"generator_refresh must be >= 1, got {gains.generator_refresh}")
    if spec.needs_cgan and gains.cgan_checkpoint is None:
        raise ValueError(f"controller {controller!r} needs gains.cgan_checkpoint (a CGAN trained on spine data)")
    env = SpineEnv(env_cfg)
    B = env_cfg.batch_size
    ctx = chain_context(spec, env, gains, env.n_dof)
    if ctx.cgan is not None:
        cgan = ctx.cgan
        n_x = (env.reference.coeffs.shape[-1] - 1) // 2
        if n_x > cgan.n_x:
            raise ValueError(f"the reference has {n_x} harmonics, the CGAN's labels {cgan.n_x}")
        if gains.z_init is not None:
            if len(gains.z_init) != cgan.cfg.latent_dim or not all(math.isfinite(v) for v in gains.z_init):
                raise ValueError(
                    f"gains.z_init needs {cgan.cfg.latent_dim} finite values (the CGAN's l_z), got {gains.z_init}"
                )
            ctx.z_init[:] = torch.tensor(gains.z_init, dtype=torch.float64)
    ff = spec.build(ctx)
    chain, rise = around_rise(ff, make_error_module(rise.lambda0, rise.lambda1), rise, env.dt)
    state = {**rise_state(rise, 3, B), **cmc_state(3, B), **ff.state}
    policy = TensorDictSequential(*chain, make_cmc_module(gains.cmc))
    return TransformedEnv(env, Compose(InitTracker(), state_primer(state, B))), policy


def best_spine_latent(cgan, env: SpineEnv, load_force, n_points: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """The best z (B, l_z) of each of the env's spines (its sampled body masses) under the load
    ``load_force`` (3,) N on its reference, the generator fixed (what perfect adaptation could
    reach; the spine's counterpart of :func:`metarl.loop.controllers.best_latent_for`), and the
    relative coefficient error there (B,)."""
    import numpy as np

    inv = SpineInverseDynamics(env.cfg.model)
    ref = env.reference
    t = torch.arange(n_points, dtype=torch.float64) / n_points * (2 * math.pi / ref.omega)
    x, xd, xdd = (ref(t, r).numpy() for r in range(3))
    B = env.batch_size[0]
    u = torch.stack(
        [
            torch.from_numpy(inv(env.factors["mass"][i], np.asarray(load_force, dtype=float), x, xd, xdd))
            for i in range(B)
        ]
    )
    target = tfs_fit_period(u, cgan.n_u, 0.0, ref.omega)
    C_x = pad_harmonics(ref.coeffs, cgan.n_x).expand(B, -1, -1)
    return best_latent(cgan, C_x, torch.full((B,), ref.omega, dtype=torch.float64), target)
