"""A TorchRL env of B uncertain lumbar spines (MyoTorso through dm-control) tracking a TFS reference.

State: the 3 virtual DoF (``flex_extension``, ``lat_bending``, ``axial_rotation``; negative
flex_extension is flexion) under the usual keys (``"x"``, ``"x_dot"``, ``"ref"``, ...), so the
manipulator's modules (filtered error, RISE, the CGAN policy, the adaptors) run on it unchanged;
the two C7 marker sites on the trunk (``("spine", "markers")``, (B, 2, 3) in m). Action: the
activations of the selected muscles, ``("muscle", "activation")`` (B, m) in [0, 1]. The
observation also carries what computed muscle control needs — the muscles' affine torque model
on the virtual DoF, ``("muscle", "A")`` (B, 3, m) and ``("muscle", "b")`` (B, 3), at the
current state — see :mod:`metarl.envs.spine` and :mod:`metarl.modules.cmc`. A step is MuJoCo's
mj_step split in two: mj_step2 integrates under the new activations, then mj_step1 evaluates
the new state's kinematics, muscle lengths and velocities (what the observation and the next
control need), so every observed quantity is current at the cost of one mj_step.

Per plant, uncertainty (uniform within +-p % of MyoTorso's values, seeded): every body mass (and
its inertia, with it), every muscle's peak force F0, and the muscles' passive force scale
(MyoTorso's passive stiffness: it has no joint springs). An external load unknown to the
controller, a force ``load_force`` (N, world frame) at the torso's centre of mass, is switched on
at ``load_time``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from metarl import keys
from metarl.envs.reference import ReferenceConfig, TFSReference
from metarl.envs.spine import (
    SPINE_DOFS,
    SpineModelConfig,
    build_spine_model,
    joint_coupling,
    muscle_torque_model,
    select_muscles,
    virtual_jacobian,
)
from metarl.envs.tracking_env import SimulationDiverged, flat_to_tensordict

ACTIVATION = ("muscle", "activation")
MUSCLE_A = ("muscle", "A")
MUSCLE_B = ("muscle", "b")
MARKERS = ("spine", "markers")
LOAD_ON = ("plant", "load_on")
MARKER_SITES = ("C7_marker_r", "C7_marker_l")


def fe_reference(amplitude_deg: float = 50.0, period: float = 1.5) -> ReferenceConfig:
    """Flexion to ``amplitude_deg`` and back every ``period`` s, from upright: x_FE = -A/2 (1 - cos w t)."""
    half = math.radians(amplitude_deg) / 2
    return ReferenceConfig(
        offset=[-half, 0.0, 0.0], cos=[[half], [0.0], [0.0]], sin=[[0.0], [0.0], [0.0]], omega=2 * math.pi / period
    )


@dataclass
class SpineEnvConfig:
    """A batch of uncertain MyoTorso spines, their reference, load and integration settings."""

    model: SpineModelConfig = field(default_factory=SpineModelConfig)
    """the MyoTorso build (muscle set, activation dynamics)"""
    batch_size: int = 1
    """number B of independent spines"""
    uncertainty_pct: float = 0.0
    """body masses, muscle peak forces and passive force scales uniform within +-p % (0 = MyoTorso as shipped)"""
    seed: int = 0
    """seed of the draw"""
    reference: ReferenceConfig = field(default_factory=fe_reference)
    """desired virtual-DoF trajectory (default: flexion to 50 deg and back, 1.5 s period)"""
    hold_after: float | None = None
    """from this time (s) on the reference holds its value there, at rest (P2PREG: reach q_f at T / 2 and stay), and its
    observed TFS coefficients are those of that constant; None = periodic"""
    load_time: float | None = None
    """time (s) the external load is switched on; None = never (the paper's F_FE runs: 8)"""
    load_force: list[float] = field(default_factory=lambda: [0.0, 0.0, -100.0])
    """the load: a force (N, world frame) at the torso's centre of mass"""
    control_dt: float = 0.002
    """control period (s); MuJoCo's timestep is control_dt / substeps"""
    substeps: int = 1
    """physics steps per control period (the activations are held over them)"""
    t_final: float = 12.0
    """episode length (s)"""
    max_angle: float = 3.0
    """|virtual DoF| above this (rad) counts as divergence"""

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0 <= self.uncertainty_pct < 100:
            raise ValueError(f"uncertainty_pct must be in [0, 100), got {self.uncertainty_pct}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        for name in ("control_dt", "t_final", "max_angle"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.load_time is not None and not (math.isfinite(self.load_time) and 0 <= self.load_time < self.t_final):
            raise ValueError(f"load_time must be in [0, t_final = {self.t_final}), got {self.load_time}")
        if self.hold_after is not None and not (math.isfinite(self.hold_after) and self.hold_after >= 0):
            raise ValueError(f"hold_after must be finite and >= 0, got {self.hold_after}")
        if len(self.load_force) != 3 or not all(math.isfinite(f) for f in self.load_force):
            raise ValueError(f"load_force needs 3 finite values (N), got {self.load_force}")


class SpineTables(NamedTuple):
    """What a compiled closed loop takes from a :class:`SpineEnv`."""

    layout: tuple
    """offsets of q, q_dot, the moment arms, the muscle forces and the markers in a read_state row"""
    ref: np.ndarray
    """(T + 1, 3, n) the reference at every control period"""
    coeffs_obs: torch.Tensor
    """(B, n, K) the reference's TFS coefficients (the CGAN's label)"""
    hold_step: int | None
    """P2PREG: the control period from which the reference holds (None: never)"""
    coeffs_hold: torch.Tensor | None
    """the coefficients of the held constant"""


class SpineEnv(EnvBase):
    """B MyoTorso spines, each its own dm-control Physics (its own sampled parameters)."""

    batch_locked = True

    def __init__(self, cfg: SpineEnvConfig):
        from dm_control import mujoco as dm_mujoco

        super().__init__(batch_size=torch.Size([cfg.batch_size]), device="cpu")
        self.cfg = cfg
        base = build_spine_model(cfg.model)
        self.muscles = select_muscles(base, cfg.model.muscles)
        self.J = virtual_jacobian(base)
        self._coupling = joint_coupling(self.J)
        self.dofs = np.array([int(base.joint(name).dofadr[0]) for name in SPINE_DOFS])
        self.qpos_of = np.array([int(base.joint(name).qposadr[0]) for name in SPINE_DOFS])
        if not np.array_equal(self.dofs, self.qpos_of):
            raise ValueError(
                "MyoTorso's virtual DoF have different qpos and qvel addresses; this env assumes hinges only"
            )
        self.sites = [int(base.site(name).id) for name in MARKER_SITES]
        self.torso = int(base.body("torso").id)
        self.n_dof, self.n_muscles = 3, len(self.muscles)
        self.dt = cfg.control_dt
        self.n_steps = round(cfg.t_final / self.dt)
        self.reference = TFSReference(cfg.reference, self.n_dof)
        t_obs = torch.arange(self.n_steps + 1, dtype=torch.float64) * self.dt
        self._ref_table = torch.stack([self.reference(t_obs, r) for r in range(3)], 1)  # (T+1, 3, n)
        if cfg.hold_after is not None:  # hold the value reached at hold_after, at rest
            k0 = min(round(cfg.hold_after / self.dt), self.n_steps)
            self._ref_table[k0:, 0] = self._ref_table[k0, 0].clone()
            self._ref_table[k0:, 1:] = 0.0
        self._load_step = None if cfg.load_time is None else math.ceil(cfg.load_time / self.dt - 1e-6)
        self._base = base
        self._dm = dm_mujoco
        if not np.all(np.diff(self.muscles) > 0):
            raise ValueError("the selected muscles must be sorted actuator indices")
        self._make_spec()
        self._constants()
        self._set_seed(cfg.seed)

    # --- plants -----------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(int(seed) if seed is not None else 0)
        p = self.cfg.uncertainty_pct / 100
        B, base = self.batch_size[0], self._base
        draw = lambda n: 1.0 + p * (2 * self.rng.random((B, n)) - 1)  # noqa: E731
        self.set_factors({"mass": draw(base.nbody), "peak_force": draw(base.nu), "passive": draw(base.nu)})

    def set_factors(self, factors: dict) -> None:
        """Rebuild the plants with the given uncertainty factors (arrays (B, nbody) for "mass", (B, nu) for
        "peak_force" and "passive": multipliers of MyoTorso's values), e.g. one plant of another batch."""
        B, base = self.batch_size[0], self._base
        shapes = {"mass": (B, base.nbody), "peak_force": (B, base.nu), "passive": (B, base.nu)}
        if set(factors) != set(shapes):
            raise ValueError(f"factors need the keys {sorted(shapes)}, got {sorted(factors)}")
        factors = {k: np.asarray(v, dtype=float) for k, v in factors.items()}
        for k, shape in shapes.items():
            if factors[k].shape != shape or not (np.isfinite(factors[k]).all() and (factors[k] > 0).all()):
                raise ValueError(
                    f"factors[{k!r}] must be finite, positive and of shape {shape}, got {factors[k].shape}"
                )
        self.factors = factors
        self.physics = []
        for i in range(B):
            physics = self._dm.Physics.from_model(
                self._dm.wrapper.MjModel(copy.deepcopy(self._base))
            )  # a copy of the model, not a rebuild from XML
            m = physics.model.ptr
            m.body_mass[:] *= self.factors["mass"][i]
            m.body_inertia[:] *= self.factors["mass"][i][:, None]
            m.actuator_gainprm[:, 2] *= self.factors["peak_force"][i]
            m.actuator_biasprm[:, 2] *= self.factors["peak_force"][i]
            m.actuator_gainprm[:, 7] *= self.factors["passive"][i]
            m.actuator_biasprm[:, 7] *= self.factors["passive"][i]
            m.opt.timestep = self.dt / self.cfg.substeps
            mujoco.mj_setConst(m, physics.data.ptr)
            self.physics.append(physics)
        self._raw = [(ph.model.ptr, ph.data.ptr) for ph in self.physics]
        self._set_clock(0, False)

    # --- specs ------------------------------------------------------------------------------
    def _make_spec(self) -> None:
        B, n, m = self.batch_size[0], self.n_dof, self.n_muscles
        f64 = torch.float64
        vec = lambda *s: Unbounded((B, *s), dtype=f64)  # noqa: E731
        self.observation_spec = Composite(
            {
                keys.TIME: vec(1),
                keys.POS: vec(n),
                keys.VEL: vec(n),
                "ref": Composite(
                    {
                        "x": vec(n),
                        "x_dot": vec(n),
                        "x_ddot": vec(n),
                        "coeffs": vec(*self.reference.coeffs.shape),
                        "omega": vec(1),
                    },
                    shape=(B,),
                ),
                "muscle": Composite({"A": vec(n, m), "b": vec(n)}, shape=(B,)),
                "spine": Composite({"markers": vec(len(MARKER_SITES), 3)}, shape=(B,)),
                "plant": Composite({"load_on": Categorical(2, (B, 1), dtype=torch.bool)}, shape=(B,)),
            },
            shape=(B,),
        )
        self.full_action_spec = Composite(
            {"muscle": Composite({"activation": Bounded(0.0, 1.0, (B, m), dtype=f64)}, shape=(B,))}, shape=(B,)
        )
        self.reward_spec = Bounded(0.0, 1.0, (B, 1), dtype=f64)
        flag = lambda: Categorical(2, (B, 1), dtype=torch.bool)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(B,))

    # --- dynamics ---------------------------------------------------------------------------
    def _set_clock(self, k: int, load_on: bool) -> None:
        """The step index and the load flag, set past nn.Module.__setattr__ (its bookkeeping costs more than the
        assignment)."""
        object.__setattr__(self, "_k", k)
        object.__setattr__(self, "_load_on", load_on)

    def _constants(self) -> None:
        """Tensors that are the same at every step (returned as they are: no step writes into them)."""
        B, n, m = self.batch_size[0], self.n_dof, self.n_muscles
        self._t_obs = (torch.arange(self.n_steps + 1, dtype=torch.float64) * self.dt)[:, None, None].expand(-1, B, 1)
        self._coeffs_obs = self.reference.coeffs.expand(B, -1, -1).clone()
        self._hold_step, self._coeffs_hold = None, None
        if (
            self.cfg.hold_after is not None
        ):  # from the hold on, the reference is the constant posture: its TFS is the offset alone
            self._hold_step = min(round(self.cfg.hold_after / self.dt), self.n_steps)
            self._coeffs_hold = torch.zeros_like(self._coeffs_obs)
            self._coeffs_hold[..., 0] = 2 * self._ref_table[self._hold_step, 0]
        self._omega_obs = torch.full((B, 1), self.reference.omega, dtype=torch.float64)
        flags = lambda: {v: torch.full((B, 1), v, dtype=torch.bool) for v in (False, True)}  # noqa: E731
        self._flags, self._flags2, self._load_flags = (
            flags(),
            flags(),
            flags(),
        )  # done, truncated, load_on: distinct tensors
        # one buffer row per plant per step: q (n), q_dot (n), A (n m), b (n), markers (2 x 3)
        self._layout = tuple(int(v) for v in np.cumsum([0, n, n, n * m, n, 3 * len(MARKER_SITES)]))
        self._sizes = tuple(b - a for a, b in zip(self._layout[:-1], self._layout[1:]))
        self._ref_obs = self._ref_table[:, :, None].expand(-1, -1, B, -1)  # (T+1, 3, B, n): views per step, no copies
        self._load_force, self._no_force = np.asarray(self.cfg.load_force, dtype=float), np.zeros(3)

    def _observation(self, done: bool = False) -> dict:
        """The observation as a flat dict keyed like the spec (nested keys as tuples), with the
        flags done = truncated = ``done`` and terminated = False."""
        B, k, n, m = self.batch_size[0], self._k, self.n_dof, self.n_muscles
        q, q_dot, A, b, markers = torch.from_numpy(self.read_state()).split(self._sizes, dim=1)
        ref = self._ref_obs[k]
        return {
            keys.TIME: self._t_obs[k],
            keys.POS: q,
            keys.VEL: q_dot,
            keys.REF_POS: ref[0],
            keys.REF_VEL: ref[1],
            keys.REF_ACC: ref[2],
            keys.REF_COEFFS: self._coeffs_obs if self._hold_step is None or k < self._hold_step else self._coeffs_hold,
            keys.REF_OMEGA: self._omega_obs,
            MUSCLE_A: A.view(B, n, m),
            MUSCLE_B: b,
            MARKERS: markers.view(B, len(MARKER_SITES), 3),
            LOAD_ON: self._load_flags[self._load_on],
            "done": self._flags[done],
            "terminated": self._flags[False],
            "truncated": self._flags2[done],
        }

    def kernel_tables(self) -> SpineTables:
        return SpineTables(
            self._layout,
            np.ascontiguousarray(self._ref_table.numpy()),
            self._coeffs_obs,
            self._hold_step,
            self._coeffs_hold,
        )

    def read_state(self, buf: np.ndarray | None = None) -> np.ndarray:
        """Every plant's current q, q_dot, torque model A (3 x m, row-major), b and the two markers' positions,
        one row (B, W) per plant (the observation's layout, ``self._layout``), into ``buf`` if given."""
        n, m, o = self.n_dof, self.n_muscles, self._layout
        buf = np.empty((self.batch_size[0], o[-1])) if buf is None else buf
        for i, (mm, d) in enumerate(self._raw):
            row = buf[i]
            row[o[0] : o[1]] = d.qpos[self.qpos_of]
            row[o[1] : o[2]] = d.qvel[self.dofs]
            muscle_torque_model(
                mm,
                d,
                self.muscles,
                self.J,
                restore=False,
                out=(row[o[2] : o[3]].reshape(n, m), row[o[3] : o[4]]),
                coupling=self._coupling,
            )
            row[o[4] : o[5]] = d.site_xpos[self.sites].ravel()
        return buf

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys() and not bool(tensordict.get("_reset").all()):
            raise NotImplementedError("the spine env resets all plants together")
        for m, d in self._raw:
            mujoco.mj_resetData(m, d)
            d.qpos[:] = self.J @ self._ref_table[0, 0].numpy()  # start on the reference, coupled joints consistent
            mujoco.mj_forward(m, d)
        self._set_clock(0, False)
        return flat_to_tensordict(self._observation(), self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return flat_to_tensordict(self.advance(tensordict.get(ACTIVATION)), self.batch_size)

    def advance(self, act: torch.Tensor) -> dict:
        """One control period under the activations (B, m); the next observation, reward and
        done flags as a flat dict. Raises :class:`SimulationDiverged` naming the time and the state."""
        if act.shape != (self.batch_size[0], self.n_muscles):
            raise ValueError(
                f"activations must have shape ({self.batch_size[0]}, {self.n_muscles}), got {tuple(act.shape)}"
            )
        self.physics_step(act.detach().to(torch.float64).numpy())
        obs = self._observation(done=self._k >= self.n_steps)
        q = obs[keys.POS]
        self.check_state(q.numpy())
        obs["reward"] = torch.exp(-(q - obs[keys.REF_POS]).abs().sum(-1, keepdim=True))  # eq3.19 with Q = 1, R = 0
        return obs

    def physics_step(self, act: np.ndarray) -> None:
        """One control period under the activations (B, m) (clamped to [0, 1]) and the load if it is on;
        the clock advances."""
        a = np.clip(act, 0.0, 1.0)
        if self._load_step is not None and not self._load_on and self._k >= self._load_step:
            self._set_clock(self._k, True)
        force = self._load_force if self._load_on else self._no_force
        for i, (m, d) in enumerate(self._raw):
            d.ctrl[:] = 0.0
            d.ctrl[self.muscles] = a[i]
            d.xfrc_applied[self.torso, :3] = force
            for _ in range(self.cfg.substeps):
                mujoco.mj_step2(m, d)  # integrate (mj_step1 of this state ran before)
                mujoco.mj_step1(m, d)  # the new state's positions, velocities, muscle lengths
        self._set_clock(self._k + 1, self._load_on)

    def check_state(self, q: np.ndarray) -> None:
        """Raise SimulationDiverged naming the time and the plants if q (B, 3) left |q| <= max_angle (NaN fails)."""
        if not (np.abs(q) <= self.cfg.max_angle).all():
            bad = np.flatnonzero(~(np.abs(q) <= self.cfg.max_angle).all(-1))[:4].tolist() or [0]
            raise SimulationDiverged(
                f"simulation diverged at t = {self._k * self.dt:.4f} s: the spine state left |q| <= "
                f"{self.cfg.max_angle} rad "
                f"(plants {bad}); state {{'x': {q[bad].tolist()}}}",
                self._k * self.dt,
                {"x": q[bad].tolist()},
            )
