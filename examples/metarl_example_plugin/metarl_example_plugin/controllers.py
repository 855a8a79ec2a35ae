"""The controller ``example_zero_ff``: RISE plus a feedforward that is always zero, with a key of its own logged (|e|).

Its closed loop is RISE's, through another chain: a benchmark row of it equals RISE's row (tests/test_plugins.py checks
that).
"""

from typing import NamedTuple

import torch
from torch import nn

from metarl import keys
from metarl.loop.registry import ChainPart, Controller, register_controller
from metarl.modules.tensor_module import TensorModule

E_NORM = ("example_zero_ff", "e_norm")  # the controller's own log key


class ZeroFeedforwardOutput(NamedTuple):
    u_ff: torch.Tensor
    """(B, n) the feedforward: 0"""
    e_norm: torch.Tensor
    """(B, 1) |e|, RISE's filtered error's norm"""


class ZeroFeedforward(nn.Module):
    def forward(self, e) -> ZeroFeedforwardOutput:
        return ZeroFeedforwardOutput(torch.zeros_like(e), e.norm(dim=-1, keepdim=True))


def build(ctx) -> ChainPart:
    """ctx: the env, the gains, the loaded CGAN (needs_cgan=True) and z(0); the modules run before RISE."""
    return ChainPart(
        [TensorModule(ZeroFeedforward(), in_keys={"e": keys.REG_E}, out_keys={"u_ff": keys.FF_U, "e_norm": E_NORM})]
    )


register_controller(Controller("example_zero_ff", build, spine=True, log_keys=(E_NORM,)))
