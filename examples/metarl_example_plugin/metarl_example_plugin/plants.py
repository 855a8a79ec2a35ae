"""The plant ``example_pendulum``: a point mass m on a massless rod of length l (docs/adding_a_plant.md's worked
example), m l^2 q_ddot + m g l cos(q) + tau_f = u, registered by name."""

import torch

from metarl.envs import EulerLagrangePlant, register_plant


@register_plant
class ExamplePendulum(EulerLagrangePlant):
    name = "example_pendulum"
    n_dof = 1
    param_names = ("m", "l", "fs1", "fv1", "g")
    nominal = {"m": 1.0, "l": 0.5, "fs1": 0.1, "fv1": 0.5, "g": 9.8}
    uncertain = ("m", "l", "fs1", "fv1")
    positive = ("m", "l")

    def mass_matrix(self, q, p):
        return (p["m"] * p["l"] ** 2)[:, None, None]

    def bias_forces(self, q, qd, p):
        return (p["m"] * p["g"] * p["l"])[:, None] * torch.cos(q)
