"""Inverse-dynamics feedforwards along x_d: of the true plant (the oracle, a bound, not a controller) or of fixed
parameters (``nominal_id``: the family's nominal plant, computed torque with the nominal model)."""

from __future__ import annotations

import torch
from torch import nn

from metarl import keys
from metarl.envs.plant import EulerLagrangePlant
from metarl.modules.tensor_module import TensorModule


class InverseDynamicsFeedforward(nn.Module):
    """u_ss(x_d) of eq3.8 from the true (privileged) parameters, optionally plus the true d(t); with ``fixed_params``
    (P,) from those parameters instead, whatever the plant's (and never d)."""

    def __init__(
        self, plant: EulerLagrangePlant, include_disturbance: bool = True, fixed_params: torch.Tensor | None = None
    ):
        super().__init__()
        self.plant = plant
        self.include_disturbance = include_disturbance and fixed_params is None
        self.fixed = None if fixed_params is None else plant.prepare(fixed_params.reshape(1, -1).to(torch.float64))

    def forward(self, x_d, x_d_dot, x_d_ddot, params, disturbance):
        p = self.fixed if self.fixed is not None else self.plant.prepare(params)
        return self.plant.inverse_dynamics(x_d, x_d_dot, x_d_ddot, p, disturbance if self.include_disturbance else None)


FEEDFORWARD_IN = {
    "x_d": keys.REF_POS,
    "x_d_dot": keys.REF_VEL,
    "x_d_ddot": keys.REF_ACC,
    "params": keys.PLANT_PARAMS,
    "disturbance": keys.PLANT_DISTURBANCE,
}  # what InverseDynamicsFeedforward reads


def make_oracle_feedforward(plant: EulerLagrangePlant, include_disturbance: bool = True) -> TensorModule:
    return TensorModule(
        InverseDynamicsFeedforward(plant, include_disturbance),
        in_keys=FEEDFORWARD_IN,
        out_keys={"u_ff": keys.FF_U},
    )


def make_nominal_feedforward(plant: EulerLagrangePlant, nominal: torch.Tensor) -> TensorModule:
    """``nominal_id``'s feedforward: the inverse dynamics of the parameters ``nominal`` (P,) along x_d (the same keys
    as the oracle's, so the fused loop serves both; the true parameters and d are read but not used)."""
    return TensorModule(
        InverseDynamicsFeedforward(plant, False, nominal),
        in_keys=FEEDFORWARD_IN,
        out_keys={"u_ff": keys.FF_U},
    )
