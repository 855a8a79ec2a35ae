"""The exact inverse-dynamics feedforward of the true plant: an oracle bound, not a controller."""

from __future__ import annotations

from torch import nn

from metarl import keys
from metarl.envs.plant import EulerLagrangePlant
from metarl.modules.td import TensorModule


class InverseDynamicsFeedforward(nn.Module):
    """u_ss(x_d) of eq3.8 from the true (privileged) parameters, optionally plus the true d(t)."""

    def __init__(self, plant: EulerLagrangePlant, include_disturbance: bool = True):
        super().__init__()
        self.plant = plant
        self.include_disturbance = include_disturbance

    def forward(self, x_d, x_d_dot, x_d_ddot, params, disturbance):
        p = self.plant.prepare(params)
        return self.plant.inverse_dynamics(x_d, x_d_dot, x_d_ddot, p, disturbance if self.include_disturbance else None)


def make_oracle_feedforward(plant: EulerLagrangePlant, include_disturbance: bool = True) -> TensorModule:
    return TensorModule(
        InverseDynamicsFeedforward(plant, include_disturbance),
        in_keys=[keys.REF_POS, keys.REF_VEL, keys.REF_ACC, keys.PLANT_PARAMS, keys.PLANT_DISTURBANCE],
        out_keys=[keys.FF_U],
    )
