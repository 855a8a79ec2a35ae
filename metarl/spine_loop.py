"""The spine's closed loop: filtered error -> RISE (virtual-DoF torques) -> computed muscle control."""

from __future__ import annotations

from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, InitTracker, TransformedEnv

from metarl.controllers import state_primer
from metarl.envs.spine_env import SpineEnv, SpineEnvConfig
from metarl.modules.cmc import CMCConfig, cmc_state, make_cmc_module
from metarl.modules.error import make_error_module
from metarl.modules.rise import RISEConfig, make_rise_module, rise_state


def make_spine_loop(env_cfg: SpineEnvConfig, rise: RISEConfig, cmc: CMCConfig) -> tuple[TransformedEnv, TensorDictSequential]:
    """The spine env with InitTracker and the carried state's primer, and the policy."""
    if len(rise.lambda0) != 3 or len(rise.lambda1) != 3:
        raise ValueError(f"gains.lambda0 and gains.lambda1 need 3 entries (the virtual DoF), got {rise.lambda0}, {rise.lambda1}")
    env = SpineEnv(env_cfg)
    B = env_cfg.batch_size
    state = {**rise_state(rise, 3, B), **cmc_state(3, B)}
    policy = TensorDictSequential(make_error_module(rise.lambda0, rise.lambda1), make_rise_module(rise, env.dt, feedforward=False), make_cmc_module(cmc))
    return TransformedEnv(env, Compose(InitTracker(), state_primer(state, B))), policy


SPINE_RISE = RISEConfig(k=300.0, beta=50.0, alpha=10.0, lambda0=[10.0, 10.0, 10.0], lambda1=[1.0, 1.0, 1.0])  # measured to track (the paper gives no spine gains)
