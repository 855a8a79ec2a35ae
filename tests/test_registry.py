"""Controllers register themselves (metarl.loop.registry): a new one is a builder and one registration."""

from typing import NamedTuple

import pytest
import torch
from torch import nn

from metarl import keys
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.spine_env import SpineEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.registry import CONTROLLERS, ChainPart, Controller, controller, register_controller, spine_controllers
from metarl.loop.rollout import run_closed_loop
from metarl.loop.spine import make_spine_loop
from metarl.modules.tensor_module import TensorModule

NORM = ("zero_ff_test", "e_norm")  # a key of the user's own, logged through the registration


class ZeroFeedforwardOutput(NamedTuple):
    u_ff: torch.Tensor
    """(B, n) 0"""
    e_norm: torch.Tensor
    """(B, 1) |e|"""


class ZeroFeedforward(nn.Module):
    def forward(self, e) -> ZeroFeedforwardOutput:
        return ZeroFeedforwardOutput(torch.zeros_like(e), e.norm(dim=-1, keepdim=True))


def _zero_ff(ctx):
    module = TensorModule(ZeroFeedforward(), in_keys={"e": keys.REG_E}, out_keys={"u_ff": keys.FF_U, "e_norm": NORM})
    return ChainPart([module])


@pytest.fixture(scope="module")
def zero_ff():
    """A user's controller, registered in this file: RISE plus a feedforward that is always 0."""
    spec = register_controller(Controller("zero_ff_test", _zero_ff, spine=True, log_keys=(NORM,)))
    yield spec
    del CONTROLLERS[spec.name]


def test_a_registered_controller_runs_on_the_manipulator_and_the_spine(zero_ff):
    # RISE with a zero feedforward added is RISE alone, through another chain: the same trajectory
    env_cfg = TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=30.0, seed=2, t_final=0.5)
    logs = {}
    for name in ("rise", zero_ff.name):
        loop, policy = make_closed_loop(name, TrackingEnv(env_cfg), GainsConfig())
        logs[name] = run_closed_loop(loop, policy, progress=False)
    assert keys.FF_U in logs[zero_ff.name].keys(True, True) and keys.FF_U not in logs["rise"].keys(True, True)
    torch.testing.assert_close(logs[zero_ff.name][keys.POS], logs["rise"][keys.POS], rtol=0, atol=0)
    assert float(logs["rise"][keys.POS].abs().max()) > 0.1  # it moved
    assert zero_ff.name in spine_controllers()
    spine = {}
    for name in ("rise", zero_ff.name):
        loop, policy = make_spine_loop(SpineEnvConfig(t_final=0.1), name)
        spine[name] = run_closed_loop(loop, policy, progress=False)
    torch.testing.assert_close(spine[zero_ff.name][keys.POS], spine["rise"][keys.POS], rtol=0, atol=0)


def test_a_registered_controllers_own_log_keys_are_logged(zero_ff):
    from metarl.analysis.metrics import MetricsConfig
    from metarl.loop.experiment import run_controller

    cfg = TrackingEnvConfig(backend="torch", batch_size=1, t_final=0.2)
    log, _ = run_controller(zero_ff.name, cfg, GainsConfig(), MetricsConfig(rms_windows=[]), progress=False)
    e = GainsConfig().rise
    x_err, v_err = log[keys.POS] - log[keys.REF_POS], log[keys.VEL] - log[keys.REF_VEL]
    torch.testing.assert_close(
        log[NORM][..., 0], (torch.tensor(e.lambda1) * v_err + torch.tensor(e.lambda0) * x_err).norm(dim=-1)
    )  # eq18's e, by hand


def test_registry_errors_name_the_controller():
    with pytest.raises(ValueError, match="already registered"):
        register_controller(Controller("rise", _zero_ff))
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        controller("nope")
    with pytest.raises(
        ValueError, match="unknown spine controller 'oracle'"
    ):  # the oracle needs the manipulator's plant equations
        make_spine_loop(SpineEnvConfig(t_final=0.2), "oracle")
