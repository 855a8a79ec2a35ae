"""Physics backends: MuJoCo through dm-control (the reference), the analytic torch model, and the
same analytic model stepped per plant by its compiled dynamics (``compiled``).

Both integrate  M(q) q_ddot + h + tau_f + d = u  with semi-implicit Euler at step h
(v' = v + h a(q, v), q' = q + h v'), MuJoCo's ``Euler`` integrator with implicit damping
disabled, and hold u and d constant over a step. In MuJoCo the mass matrix, Coriolis, gravity
and viscous friction come from the MJCF; the Coulomb part of the friction law and d are applied
as a generalised force.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; nothing is rendered

import mujoco
import numpy as np
import torch

from metarl.envs.compiled_step import PlantState, batch_step, friction_constants, step_model
from metarl.envs.plant import EulerLagrangePlant

BACKENDS = ("mujoco", "torch", "compiled")


class TorchBackend:
    """A batch of B plants integrated by the analytic model in float64."""

    def __init__(self, plant: EulerLagrangePlant, params: torch.Tensor, timestep: float):
        self.plant = plant
        self.timestep = timestep
        self.set_params(params)
        self.q = torch.zeros(params.shape[0], plant.n_dof, dtype=torch.float64)
        self.qd = torch.zeros_like(self.q)

    def set_params(self, params: torch.Tensor) -> None:
        self.params = params.clone()
        self._p = self.plant.prepare(self.params)

    def set_state(self, q: torch.Tensor, qd: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        if mask is None:
            self.q, self.qd = q.clone(), qd.clone()
        else:
            self.q = torch.where(mask[:, None], q, self.q)
            self.qd = torch.where(mask[:, None], qd, self.qd)

    def step(self, u: torch.Tensor, d: torch.Tensor) -> None:
        qdd = self.plant.forward_dynamics(self.q, self.qd, u, self._p, d)  # d may be None (no disturbance)
        self.qd = self.qd + self.timestep * qdd
        self.q = self.q + self.timestep * self.qd


class CompiledBackend(TorchBackend):
    """:class:`TorchBackend`'s model and step, each plant stepped by the plant's ``compiled_accel`` in one
    numba call per step (:func:`metarl.envs.compiled_step.batch_step`): the same numbers to rounding
    (tested), without torch's dispatch of some twenty small operations per step, most of a step's
    cost for a few plants (PERFORMANCE.md)."""

    def __init__(self, plant: EulerLagrangePlant, params: torch.Tensor, timestep: float):
        if plant.compiled_accel is None:
            raise ValueError(
                f"plant {plant.name!r} has no compiled_accel (docs/adding_a_plant.md); use backend='torch'"
            )
        self._model = step_model(plant.compiled_accel, float(timestep), friction_constants(plant.friction_cfg))
        super().__init__(plant, params, timestep)
        self._no_d = np.zeros((params.shape[0], plant.n_dof))

    def set_params(self, params: torch.Tensor) -> None:
        super().set_params(params)
        self._pp = self.plant.kernel_params(self.params)

    def step(self, u: torch.Tensor, d: torch.Tensor) -> None:
        q, qd = self.q.numpy().copy(), self.qd.numpy().copy()  # fresh tensors each step, as TorchBackend's
        d_np = self._no_d if d is None else np.ascontiguousarray(d.numpy())
        batch_step(PlantState(q, qd), np.ascontiguousarray(u.numpy()), d_np, self._pp, self._model)
        self.q, self.qd = torch.from_numpy(q), torch.from_numpy(qd)


class MujocoBackend:
    """B independent dm-control ``Physics`` instances, one MJCF each, stepped in turn."""

    def __init__(self, plant: EulerLagrangePlant, params: torch.Tensor, timestep: float):
        if not plant.has_mjcf:
            raise ValueError(f"plant {plant.name!r} has no MJCF; use backend='torch'")
        from dm_control import mujoco as dm_mujoco  # imported here: MUJOCO_GL is set above

        self._dm_mujoco = dm_mujoco
        self.plant = plant
        self.timestep = timestep
        self.physics = [None] * params.shape[0]
        self.params = params.clone()
        self.set_params(params)

    def _build(self, row: torch.Tensor):
        physics = self._dm_mujoco.Physics.from_xml_string(
            self.plant.mjcf(dict(zip(self.plant.param_names, row.tolist())))
        )
        physics.model.opt.timestep = self.timestep
        return physics

    def set_params(self, params: torch.Tensor) -> None:
        """Rebuild the model of every plant whose parameters changed, keeping its state."""
        for i, row in enumerate(params):
            old = self.physics[i]
            if old is not None and torch.equal(row, self.params[i]):
                continue
            new = self._build(row)
            if old is not None:
                new.data.qpos[:] = old.data.qpos
                new.data.qvel[:] = old.data.qvel
                new.data.time = old.data.time
            self.physics[i] = new
        self.params = params.clone()
        self._p = self.plant.prepare(self.params)
        self._raw = [(ph.model.ptr, ph.data.ptr) for ph in self.physics]
        self._read_state()

    def _read_state(self) -> None:
        """Copy qpos, qvel of every plant into fresh (B, n) tensors (read once per step)."""
        if len(self._raw) == 1:  # np.stack costs ~5 us even for one row
            d = self._raw[0][1]
            self.q = torch.from_numpy(d.qpos.copy()).unsqueeze(0)
            self.qd = torch.from_numpy(d.qvel.copy()).unsqueeze(0)
        else:
            self.q = torch.from_numpy(np.stack([d.qpos for _, d in self._raw]))
            self.qd = torch.from_numpy(np.stack([d.qvel for _, d in self._raw]))

    def set_state(self, q: torch.Tensor, qd: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        for i, (m, d) in enumerate(self._raw):
            if mask is None or bool(mask[i]):
                mujoco.mj_resetData(m, d)
                d.qpos[:] = q[i].numpy()
                d.qvel[:] = qd[i].numpy()
        self._read_state()

    def step(self, u: torch.Tensor, d: torch.Tensor) -> None:
        dry = self.plant.coulomb_friction(self.qd, self._p)
        applied = -(dry if d is None else dry + d)
        u_np = u.numpy()
        f_np = applied.numpy()
        for i, (m, data) in enumerate(self._raw):
            data.ctrl[:] = u_np[i]
            data.qfrc_applied[:] = f_np[i]
            mujoco.mj_step(m, data)
        self._read_state()


def make_backend(name: str, plant: EulerLagrangePlant, params: torch.Tensor, timestep: float):
    if name == "torch":
        return TorchBackend(plant, params, timestep)
    if name == "compiled":
        return CompiledBackend(plant, params, timestep)
    if name == "mujoco":
        return MujocoBackend(plant, params, timestep)
    raise ValueError(f"unknown backend {name!r}; choose one of {BACKENDS}")
