"""The continuous-time TD loss of the critic (eq3.20, eq4.10; Doya 2000, Lee & He 2021) as a TorchRL LossModule."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from metarl import keys


def td_error(reward: torch.Tensor, v: torch.Tensor, a: torch.Tensor, a_dot: torch.Tensor, gamma: float) -> torch.Tensor:
    """delta = r + dV-hat/dt - gamma V-hat = r + (a_dot - gamma a)^T v  (eq3.20 with eq4.81), (..., 1)."""
    return reward + (v * (a_dot - gamma * a)).sum(-1, keepdim=True)


class ContinuousTDLoss(LossModule):
    """Semi-gradient continuous TD loss whose descent is the critic law of eq3.20 / eq4.10.

    For each point i (the current sample and the recorded ones), with V-hat_i = v^T a_i,

    .. math::
        \\delta_i = r_i + (\\dot a_i - \\gamma a_i)^T v,\\qquad
        L = -\\sum_i \\mathrm{sg}(\\delta_i)\\, \\hat V_i,\\qquad
        -\\partial L / \\partial v = \\sum_i \\delta_i a_i

    so v-dot = -eta_v dL/dv = eta_v sum_i a_i delta_i, which is eq4.10 (sg = stop-gradient: the
    TD target is not differentiated, as in eq3.20 where dv/dt = eta_v delta dV-hat/dv). The batch
    holds the features ``a``, their time derivative ``a_dot``, the reward and the per-plant v
    (v with the batch's leading dims; points of one plant share its v). ``forward`` returns
    ``loss_td`` (to differentiate w.r.t. v), ``td_error`` and the mean squared TD error.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the batch."""

        features: NestedKey = keys.CRITIC_FEATURES
        features_dot: NestedKey = ("critic", "a_dot")
        credited: NestedKey = keys.CRITIC_FEATURES_PREV
        reward: NestedKey = keys.CRITIC_REWARD
        weights: NestedKey = keys.CRITIC_V

    default_keys = _AcceptedKeys

    def __init__(self, gamma: float):
        super().__init__()
        if not (math.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma (the attenuation rate) must be finite and > 0, got {gamma}")
        self.gamma = gamma

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        a, a_dot, r, v = (tensordict.get(key) for key in (k.features, k.features_dot, k.reward, k.weights))
        g = tensordict.get(k.credited, a)
        delta = td_error(r, v, a, a_dot, self.gamma)
        value = (v * g).sum(-1, keepdim=True)
        return TensorDict(
            {
                "loss_td": -(delta.detach() * value).sum(),
                "td_error": delta.detach(),
                "td_error_squared": delta.detach().pow(2).mean(),
            },
            batch_size=[],
        )
