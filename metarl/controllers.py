"""Builders of the closed loop: a policy chain and the transforms that carry its state."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from tensordict.nn import TensorDictSequential
from torchrl.data import Composite
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv

from metarl.envs import TrackingEnv
from metarl.modules.error import make_error_module
from metarl.modules.oracle import make_oracle_feedforward
from metarl.modules.rise import RISEConfig, make_rise_module, rise_state
from metarl.modules.rise_nn import RISENNConfig, make_nn_feedforward, nn_state

CONTROLLERS = ("rise", "oracle", "baseline")


@dataclass
class ControllersConfig:
    """Gains of every controller of the manipulator recipes."""

    rise: RISEConfig = field(default_factory=RISEConfig)
    """RISE regulator shared by all controllers (Table 3: alpha 5, k 20, lambda0 diag(4, 2))"""
    baseline: RISENNConfig = field(default_factory=RISENNConfig)
    """the RISE-NN baseline with adaptive beta"""
    oracle_disturbance: bool = True
    """the oracle's feedforward also cancels the true disturbance d(t)"""


def make_policy(name: str, env: TrackingEnv, cfg: ControllersConfig) -> tuple[TensorDictSequential, TensorDictPrimer]:
    """The controller ``name`` as a TensorDictSequential and the primer of its carried state.

    Chains: rise = error -> RISE; oracle = error -> exact inverse dynamics -> RISE;
    baseline = error -> NN feedforward -> RISE with adaptive beta.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")
    n, B, dt = env.plant.n_dof, env.batch_size[0], env.dt
    rise_cfg = cfg.rise
    if len(rise_cfg.lambda0) != n:
        raise ValueError(f"rise.lambda0 has {len(rise_cfg.lambda0)} entries, the plant has {n} joints")
    chain = [make_error_module(rise_cfg.lambda0, rise_cfg.lambda1)]
    state = {}
    if name == "oracle":
        chain.append(make_oracle_feedforward(env.plant, cfg.oracle_disturbance))
    elif name == "baseline":
        chain.append(make_nn_feedforward(cfg.baseline, n, env.reference.omega, dt))
        state.update(nn_state(cfg.baseline, n, B))
        rise_cfg = dataclasses.replace(rise_cfg, beta=cfg.baseline.beta0, beta_rate=cfg.baseline.beta_rate)
    chain.append(make_rise_module(rise_cfg, dt, feedforward=name != "rise"))
    state.update(rise_state(rise_cfg, n, B))
    primer = TensorDictPrimer(
        Composite({k: spec for k, (spec, _) in state.items()}, shape=(B,)),
        default_value={k: v for k, (_, v) in state.items()},
        reset_key="_reset",
    )
    return TensorDictSequential(*chain), primer


def make_closed_loop(name: str, env: TrackingEnv, cfg: ControllersConfig) -> tuple[TransformedEnv, TensorDictSequential]:
    """The env with InitTracker and the controller's primers, and the policy."""
    policy, primer = make_policy(name, env, cfg)
    return TransformedEnv(env, Compose(InitTracker(), primer)), policy
