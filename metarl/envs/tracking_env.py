"""A TorchRL env of B independent uncertain plants tracking a TFS reference."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from metarl import keys
from metarl.envs.backends import BACKENDS, make_backend
from metarl.envs.events import Events, EventsConfig
from metarl.envs.faults import Fault, FaultConfig
from metarl.envs.friction import FrictionConfig
from metarl.envs.plant import EulerLagrangePlant
from metarl.envs.reference import ReferenceConfig, TFSReference, TrackedReferenceConfig
from metarl.envs.registry import make_plant
from metarl.envs.sampled_reference import sampled_reference
from metarl.envs.sensing import Actuator, ActuatorConfig, Sensor, SensorConfig
from metarl.fourier import tfs_kernel


class SimulationDiverged(RuntimeError):
    """The plant state became non-finite or left the allowed box; names the time and the state."""

    def __init__(self, message: str, t: float, state: dict):
        super().__init__(message)
        self.t = t
        self.state = state
        self.log = None  # the runner attaches what it logged before the failure

    def __reduce__(self):  # intact across processes (a pool re-raises it in the parent): message, time, state and log
        return type(self), (str(self), self.t, self.state), {"log": self.log}


@dataclass
class TrackingEnvConfig:
    """A batch of plants, their uncertainty, reference, events and integration settings."""

    plant: str = "manipulator2dof"
    """registered plant name (see metarl.envs.PLANTS)"""
    backend: str = "mujoco"
    """physics: mujoco (dm-control, the reference), torch (the analytic model, fast for large batches) or compiled (the
    analytic model stepped per plant by its compiled_accel, fast for a few)"""
    batch_size: int = 1
    """number B of independent plants stepped together"""
    params: dict[str, float] = field(default_factory=dict)
    """overrides of the plant's nominal parameters, e.g. {g: 9.81, m2: 5}"""
    uncertainty_pct: float = 50.0
    """each uncertain parameter is drawn uniformly within +-p % of nominal; 0 = the nominal plant"""
    uncertain: list[str] | None = None
    """which parameters are uncertain; None = the plant's default (all 8 of the manipulator)"""
    seed: int = 0
    """seed of the parameter draw"""
    population: int = 0
    """plants drawn from seed (0: batch_size); the batch holds plants first_plant .. first_plant + batch_size - 1 of
    that draw (a population split into batches: each plant the same whatever batch it runs in)"""
    first_plant: int = 0
    """the batch's first plant in that draw"""
    nominal_first: bool = False
    """plant 0 keeps the nominal parameters and plants 1..B-1 are the draw of B-1 plants (a single run riding in a
    population's batch)"""
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    """joint friction law"""
    reference: TrackedReferenceConfig = field(default_factory=TrackedReferenceConfig)
    """desired trajectory x_d(t): designed, or known only as samples (a file, a recording), and whether the controllers
    read its TFS description or encode it online"""
    plant_references: list[ReferenceConfig] | None = None
    """one desired trajectory per plant (batch_size of them, on one omega), in place of ``reference``; None: every
    plant tracks ``reference``"""
    events: EventsConfig = field(default_factory=EventsConfig)
    """payload step and disturbance"""
    fault: FaultConfig = field(default_factory=FaultConfig)
    """a fault injected during the run (payload, friction, actuator, sensor bias; none by default)"""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """what the controllers measure: encoder noise, quantisation, the velocity estimate (off: the true state)"""
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    """what the plant receives: torque saturation and input delay (off: the command, at once)"""
    control_dt: float = 1e-3
    """control period (s)"""
    substeps: int = 1
    """physics steps per control period"""
    t_final: float = 40.0
    """episode length (s); the env truncates there"""
    x0: list[float] | None = None
    """initial joint positions (rad); None = zeros (the paper)"""
    x0_on_reference: bool = False
    """start each plant on its reference, x(0) = x_d(0) at rest (in place of x0)"""
    reward_q: float = 1.0
    """Q of the reward r = exp(-(Q |x_tilde|_1 + R |u|_1)) (eq3.19)"""
    reward_r: float = 0.0
    """R of the reward"""
    max_position: float = 100.0
    """|x| above this (rad) counts as divergence"""
    max_velocity: float = 1e4
    """|x_dot| above this (rad/s) counts as divergence"""
    on_divergence: str = "raise"
    """a plant leaving the box: raise (SimulationDiverged, the run stops) or hold (that plant is held at its last
    state inside the box, at rest, its controls ignored; env.diverged_at marks it and the others run on)"""


DIVERGENCE_MODES = ("raise", "hold")


def flat_to_tensordict(flat: dict, batch_size: torch.Size) -> TensorDict:
    """A flat dict keyed like a spec (nested keys as 2-tuples) as a TensorDict.

    TensorDict._new_unsafe skips per-entry validation (most of a step at B = 1 otherwise): the envs build
    every entry with the spec's shape and dtype (check_env_specs is tested)."""
    new = TensorDict._new_unsafe
    groups: dict = {}
    top = {}
    for key, value in flat.items():
        if isinstance(key, tuple):
            groups.setdefault(key[0], {})[key[1]] = value
        else:
            top[key] = value
    for name, group in groups.items():
        top[name] = new(group, batch_size=batch_size)
    return new(top, batch_size=batch_size)


@dataclass
class _Clock:
    """Step counters of a TrackingEnv."""

    k: torch.Tensor  # control step of each plant
    n: int = 0  # control steps since the last full reset
    sync: bool = True  # all plants at the same step (no partial reset since the last full one)
    loaded: bool = False  # the parameter step has happened
    faulted: bool = False  # the fault is present


class EnvTables(NamedTuple):
    """What a compiled closed loop takes from a :class:`TrackingEnv`: the episode's tables, precomputed."""

    ref: np.ndarray
    """(T + 1, 3, n) x_d, x_d_dot, x_d_ddot at every control period, shared by the plants ((0, 3, n): one reference per
    plant)"""
    dist: np.ndarray
    """((T + 1) S, n) the disturbance at every substep ((0, n) without one)"""
    load_step: int
    """the first control period with the payload (-1: none)"""
    coeffs: np.ndarray
    """(B, n, K) each plant's reference coefficients (one reference per plant; (0, n, 1) when shared)"""
    phi: np.ndarray
    """(T + 1, 3, K) the TFS kernel and its two derivatives at every control period (one reference per plant; (0, 3, 1)
    when shared)"""


class TrackingEnv(EnvBase):
    """B independent plants (each with its own parameters) tracking x_d(t).

    Observation: time, measured x and x_dot, the reference x_d, x_d_dot, x_d_ddot with its TFS
    description (C_xd, omega: the designed trajectory, as a TFS planner outputs it; none when
    ``reference.source`` is the encoder, which the controllers' chain then runs), and under
    ``"plant"`` privileged information (true parameters, the disturbance acting now) meant
    for oracles and analysis only. Action: the joint torques u (float64). The episode is
    truncated at ``t_final``. Plants are drawn once from ``seed`` (``set_seed`` draws anew).
    """

    batch_locked = True

    def __init__(self, cfg: TrackingEnvConfig, plant: EulerLagrangePlant | None = None):
        if cfg.backend not in BACKENDS:
            raise ValueError(f"unknown backend {cfg.backend!r}; choose one of {BACKENDS}")
        if cfg.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {cfg.batch_size}")
        if (
            cfg.first_plant < 0
            or cfg.first_plant + cfg.batch_size > (cfg.population or cfg.batch_size)
            or ((cfg.first_plant or cfg.population) and cfg.nominal_first)
        ):
            raise ValueError(
                f"the batch's plants first_plant .. first_plant + batch_size - 1 = {cfg.first_plant} .. "
                f"{cfg.first_plant + cfg.batch_size - 1} "
                f"must lie in the population of {cfg.population or cfg.batch_size} (and nominal_first takes neither)"
            )
        for name in ("control_dt", "t_final", "max_position", "max_velocity"):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if cfg.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {cfg.substeps}")
        if cfg.on_divergence not in DIVERGENCE_MODES:
            raise ValueError(f"unknown on_divergence {cfg.on_divergence!r}; choose one of {DIVERGENCE_MODES}")
        if not (0 <= cfg.uncertainty_pct < 100):
            raise ValueError(f"uncertainty_pct must be in [0, 100), got {cfg.uncertainty_pct}")
        super().__init__(batch_size=torch.Size([cfg.batch_size]), device="cpu")
        self.cfg = cfg
        self.plant = plant if plant is not None else make_plant(cfg.plant, cfg.friction)
        n = self.plant.n_dof
        self.nominal = self.plant.nominal_params(1, **cfg.params)[0]
        self.uncertain = tuple(cfg.uncertain) if cfg.uncertain is not None else self.plant.uncertain
        bad = set(self.uncertain) - set(self.plant.param_names)
        if bad:
            raise ValueError(f"unknown uncertain parameters {sorted(bad)}; the plant has {self.plant.param_names}")
        ref_cfg = (
            cfg.reference
            if isinstance(cfg.reference, TrackedReferenceConfig)
            else TrackedReferenceConfig(**vars(cfg.reference))
        )
        if ref_cfg.sampled:
            if cfg.plant_references is not None:
                raise ValueError(
                    "a sampled reference (reference.samples or reference.recording) is every plant's: give it or "
                    "plant_references, not both"
                )
            self.reference = sampled_reference(ref_cfg, n, cfg.t_final)
        elif cfg.plant_references is None:
            self.reference = TFSReference(cfg.reference, n)
        else:
            if len(cfg.plant_references) != cfg.batch_size:
                raise ValueError(
                    f"plant_references needs one reference per plant ({cfg.batch_size}), got "
                    f"{len(cfg.plant_references)}"
                )
            self.reference = TFSReference.per_plant(cfg.plant_references, n)
        self.encoded = ref_cfg.encoded  # the controllers encode x_d (FourierEncoder): no (C_xd, omega) published
        self.events = Events(cfg.events, self.plant.param_names, n)
        if cfg.events.load_time is not None and cfg.events.load_time >= cfg.t_final:
            raise ValueError(f"events.load_time = {cfg.events.load_time} s is not before t_final = {cfg.t_final} s")
        x0 = torch.zeros(n, dtype=torch.float64) if cfg.x0 is None else torch.tensor(cfg.x0, dtype=torch.float64)
        if x0.shape != (n,) or not torch.isfinite(x0).all():
            raise ValueError(f"x0 must hold {n} finite values, got {cfg.x0}")
        if cfg.x0_on_reference and cfg.x0 is not None:
            raise ValueError("give x0 or x0_on_reference, not both")
        self.x0 = x0
        self.dt = cfg.control_dt
        self.n_steps = int(round(cfg.t_final / cfg.control_dt))
        # the reference and the disturbance are known functions of time: tabulate them once (per plant: the kernel's
        # table, shared, (T+1, 3, K); a plant's x_d and derivatives are its coefficients times that row)
        t_obs = torch.arange(self.n_steps + 1, dtype=torch.float64) * self.dt
        if self.reference.shared:
            self._ref_table = torch.stack([self.reference(t_obs, r) for r in range(3)], 1)  # (T+1, 3, n)
            self._phi_table = None
        else:
            self._ref_table = None
            self._phi_table = torch.stack(
                [tfs_kernel(t_obs, self.reference.omega, self.reference.n_harmonics, r) for r in range(3)], 1
            )  # (T+1, 3, K)
        h = self.dt / cfg.substeps
        t_sub = torch.arange((self.n_steps + 1) * cfg.substeps, dtype=torch.float64) * h
        self._dist_table = (
            self.events.disturbance(t_sub.unsqueeze(-1), n) if cfg.events.disturbance else None
        )  # ((T+1) S, n)
        self.fault = Fault(cfg.fault, self.plant.param_names, n)
        if self.fault.active_kind and cfg.fault.time >= cfg.t_final:
            raise ValueError(f"fault.time = {cfg.fault.time} s is not before t_final = {cfg.t_final} s")
        self._fault_step = int(math.ceil(cfg.fault.time / self.dt - 1e-6)) if self.fault.active_kind else None
        lt = cfg.events.load_time
        self._load_step = None if lt is None else int(math.ceil(lt / self.dt - 1e-6))  # first step with t >= load_time
        B = cfg.batch_size
        self.sensor = Sensor(cfg.sensor, n, B, self.dt) if cfg.sensor.active else None
        self.actuator = Actuator(cfg.actuator, n, B) if cfg.actuator.active else None
        self._measured = None  # (q_m, v) of the last measurement when a sensor model is on
        self._make_spec()
        self._set_seed(cfg.seed)

    # --- specs ------------------------------------------------------------------------------
    def _make_spec(self) -> None:
        B, n, P = self.batch_size[0], self.plant.n_dof, len(self.plant.param_names)
        f64 = torch.float64
        vec = lambda d: Unbounded((B, d), dtype=f64)  # noqa: E731
        self.observation_spec = Composite(
            {
                keys.TIME: vec(1),
                keys.POS: vec(n),
                keys.VEL: vec(n),
                "ref": Composite(
                    {"x": vec(n), "x_dot": vec(n), "x_ddot": vec(n), **self._description_spec(vec)}, shape=(B,)
                ),
                "plant": Composite(
                    {"params": vec(P), "disturbance": vec(n), **({"x": vec(n)} if self.sensor is not None else {})},
                    shape=(B,),
                ),
            },
            shape=(B,),
        )
        self.action_spec = Unbounded((B, n), dtype=f64)
        self.reward_spec = Bounded(0.0, 1.0, (B, 1), dtype=f64)
        flag = lambda: Categorical(2, (B, 1), dtype=torch.bool)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(B,))

    @property
    def measured(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(q_m, v) of the sensor's last measurement when a sensor model is on, else None (the controllers see the true
        state)."""
        return self._measured

    def _description_spec(self, vec) -> dict:
        """The reference's published TFS description (C_xd, omega), none when the controllers encode it."""
        if self.encoded:
            return {}
        return {
            "coeffs": Unbounded((self.batch_size[0], *self.reference.coeffs.shape[-2:]), dtype=torch.float64),
            "omega": vec(1),
        }

    # --- seeding and plants ------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(int(seed) if seed is not None else 0)
        if self.sensor is not None:  # the noise follows the env's seed and the sensor's own
            self.sensor.rng.manual_seed((int(seed) if seed is not None else 0) * 1_000_003 + self.cfg.sensor.seed)
        B = self.batch_size[0]
        if self.cfg.nominal_first:  # plants 1.. are the same draw as a batch of B - 1 plants
            self.base_params = torch.cat([self.nominal.unsqueeze(0), self.sample_params(B - 1)])
        else:
            drawn = self.sample_params(self.cfg.population or B)
            self.base_params = drawn[self.cfg.first_plant : self.cfg.first_plant + B].clone()
        self.params = self.base_params.clone()
        self.backend = make_backend(self.cfg.backend, self.plant, self.params, self.dt / self.cfg.substeps)
        # the step counters live on a plain object: setting attributes of an EnvBase (an
        # nn.Module) costs ~3 us each, twice a step
        self._clock = _Clock(k=torch.zeros(self.batch_size[0], dtype=torch.long))
        self.diverged_at = torch.full(
            (self.batch_size[0],), math.inf, dtype=torch.float64
        )  # on_divergence="hold": when each plant left the box
        self.divergence: dict[int, dict] = {}  # and, per marked plant, the time, the cause and the state
        self._hold = self.cfg.on_divergence == "hold"

    def sample_params(self, batch: int) -> torch.Tensor:
        """(B, P): every uncertain parameter uniform within +-p % of nominal (seeded)."""
        return self.plant.sample_params(batch, self.nominal, self.uncertain, self.cfg.uncertainty_pct, self.rng)

    def set_params(self, params: torch.Tensor) -> None:
        """Replace the true plants (B, P); takes effect at the next reset."""
        if params.shape != self.base_params.shape:
            raise ValueError(f"params must have shape {tuple(self.base_params.shape)}, got {tuple(params.shape)}")
        self.plant.validate_params(params)
        self.base_params = params.to(torch.float64).clone()

    # --- dynamics ---------------------------------------------------------------------------
    def _observation(self, **extra) -> dict:
        """The observation as a flat dict keyed like the spec (nested keys as tuples)."""
        q_true = self.backend.q
        q, qd = (q_true, self.backend.qd) if self._measured is None else self._measured
        if self._clock.faulted:
            q = self.fault.measured(q)
        B, S = self.batch_size[0], self.cfg.substeps
        if self._clock.sync:  # all plants at step n (the usual case): copy one table row per plant
            n = self._clock.n
            ref = (
                self._ref_table[n].expand(B, -1, -1).clone()
                if self._phi_table is None
                else torch.einsum("bnk,rk->brn", self.reference.coeffs, self._phi_table[n])
            )
            t = torch.full((B, 1), n * self.dt, dtype=torch.float64)
            dist = (
                self._dist_table[n * S].expand(B, -1).clone() if self._dist_table is not None else torch.zeros_like(q)
            )
        else:  # after a partial reset each plant has its own step k
            k = self._clock.k
            ref = (
                self._ref_table[k]
                if self._phi_table is None
                else torch.einsum("bnk,brk->brn", self.reference.coeffs, self._phi_table[k])
            )
            t = (k.to(torch.float64) * self.dt).unsqueeze(-1)
            dist = self._dist_table[k * S] if self._dist_table is not None else torch.zeros_like(q)
        x_d, x_d_dot, x_d_ddot = ref.unbind(1)
        return {
            keys.TIME: t,
            keys.POS: q,
            keys.VEL: qd,
            keys.REF_POS: x_d,
            keys.REF_VEL: x_d_dot,
            keys.REF_ACC: x_d_ddot,
            **(
                {}
                if self.encoded
                else {  # (n, K) shared or (B, n, K) per plant
                    keys.REF_COEFFS: self.reference.coeffs.expand(B, -1, -1).clone(),
                    keys.REF_OMEGA: torch.full((B, 1), self.reference.omega, dtype=torch.float64),
                }
            ),
            keys.PLANT_PARAMS: self.params.clone(),
            keys.PLANT_DISTURBANCE: dist,
            **({keys.PLANT_POS: q_true.clone()} if self.sensor is not None else {}),
            **extra,
        }

    def _ref_at_start(self) -> torch.Tensor:
        """x_d(0) of every plant (B, n)."""
        B = self.batch_size[0]
        return (
            self._ref_table[0, 0].expand(B, -1).clone()
            if self._phi_table is None
            else self.reference.coeffs @ self._phi_table[0, 0]
        )

    def _as_tensordict(self, flat: dict) -> TensorDict:
        return flat_to_tensordict(flat, self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1)
            if bool(mask.all()):
                mask = None
        if mask is None:
            self.diverged_at = torch.full((self.batch_size[0],), math.inf, dtype=torch.float64)
            self.divergence = {}
            self._clock.k.zero_()
            self._clock.n = 0
            self._clock.sync = True
            self._clock.loaded = False
            self._clock.faulted = False
            self.params = self.base_params.clone()
        else:
            if self._clock.loaded or self._clock.faulted:
                raise NotImplementedError(
                    "a partial reset after the parameter step or the fault is not supported; reset all plants"
                )
            self._clock.k[mask] = 0
            self._clock.n = int(self._clock.k.max())
            self._clock.sync = bool((self._clock.k == self._clock.k[0]).all())
        self.backend.set_params(self.params)
        x0 = self._ref_at_start() if self.cfg.x0_on_reference else self.x0.expand(self.batch_size[0], -1)
        self.backend.set_state(x0, torch.zeros_like(x0), mask)
        if self.sensor is not None:
            self._measured = self.sensor.reset(self.backend.q, self.backend.qd, mask)
        if self.actuator is not None:
            self.actuator.reset(mask)
        flag = lambda: torch.zeros(*self.batch_size, 1, dtype=torch.bool)  # noqa: E731
        return self._as_tensordict(self._observation(done=flag(), terminated=flag(), truncated=flag()))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._as_tensordict(self.advance(tensordict.get(keys.ACTION)))

    def kernel_tables(self) -> EnvTables:
        n = self.plant.n_dof
        dist = np.zeros((0, n)) if self._dist_table is None else np.ascontiguousarray(self._dist_table.numpy())
        load_step = -1 if self._load_step is None else self._load_step
        if self._ref_table is None:  # one reference per plant: its coefficients and the kernel's table
            return EnvTables(
                np.zeros((0, 3, n)),
                dist,
                load_step,
                np.ascontiguousarray(self.reference.coeffs.to(torch.float64).numpy()),
                np.ascontiguousarray(self._phi_table.numpy()),
            )
        return EnvTables(
            np.ascontiguousarray(self._ref_table.numpy()), dist, load_step, np.zeros((0, n, 1)), np.zeros((0, 3, 1))
        )

    def advance(self, u: torch.Tensor) -> dict:
        """One control period under the control u (B, n); the next observation, reward and
        done flags as a flat dict (what ``_step`` wraps into a TensorDict). Raises
        :class:`SimulationDiverged` naming the time and the state."""
        if u.dtype != torch.float64:
            u = u.to(torch.float64)
        if not self._clock.loaded and self._load_step is not None and self._clock.n >= self._load_step:
            self.params = self.events.loaded(self.params)  # a new tensor: logged params stay as they were
            self.backend.set_params(self.params)
            self._clock.loaded = True
        if not self._clock.faulted and self._fault_step is not None and self._clock.n >= self._fault_step:
            self.params = self.fault.params(self.params)
            self.backend.set_params(self.params)
            self._clock.faulted = True
        commanded = u
        if self.actuator is not None:
            u = self.actuator.applied(u)  # delayed, then saturated
        if self._clock.faulted:
            u = self.fault.applied(u)
        S, B = self.cfg.substeps, self.batch_size[0]
        hold = self._hold
        if hold:
            held = torch.isfinite(self.diverged_at)  # plants already marked
            q_before, qd_before = self.backend.q.clone(), self.backend.qd.clone()
            if bool(held.any()):
                u = torch.where(held[:, None], 0.0, u)
        for s in range(S):
            if self._dist_table is None:
                d = None
            elif self._clock.sync:
                d = self._dist_table[self._clock.n * S + s].expand(B, -1)
            else:
                d = self._dist_table[self._clock.k * S + s]
            self.backend.step(u, d)
        self._clock.k += 1
        self._clock.n += 1
        q, qd = self.backend.q, self.backend.qd
        if hold:
            q, qd = self._hold_diverged(held, q_before, qd_before, commanded)
        if self.sensor is not None:
            self._measured = self.sensor.measure(q, qd)
        if not (
            float(q.abs().max()) <= self.cfg.max_position and float(qd.abs().max()) <= self.cfg.max_velocity
        ):  # NaN fails too
            if not bool(torch.isfinite(commanded).all()):
                self._diverged("the action is not finite", u=commanded)
            self._diverged("the plant state diverged", x=q, x_dot=qd)
        if self._clock.sync:
            truncated = torch.full((B, 1), self._clock.n >= self.n_steps, dtype=torch.bool)
        else:
            truncated = (self._clock.k >= self.n_steps).unsqueeze(-1)
        obs = self._observation(
            done=truncated, terminated=torch.zeros((B, 1), dtype=torch.bool), truncated=truncated.clone()
        )
        cost = self.cfg.reward_q * (q - obs[keys.REF_POS]).abs().sum(-1, keepdim=True)  # the true q
        if self.cfg.reward_r:
            cost = cost + self.cfg.reward_r * commanded.abs().sum(-1, keepdim=True)
        obs["reward"] = torch.exp(-cost)  # eq3.19
        return obs

    def _hold_diverged(self, held, q_before, qd_before, commanded) -> tuple[torch.Tensor, torch.Tensor]:
        """on_divergence="hold": mark the plants that left the box in this step (time, cause, state) and put every
        marked plant back at its state before the step, at rest. Returns the plants' (q, q_dot) after that."""
        q, qd = self.backend.q, self.backend.qd
        out = ~(
            (q.abs() <= self.cfg.max_position).all(-1) & (qd.abs() <= self.cfg.max_velocity).all(-1)
        )  # NaN counts as out
        new = out & ~held
        if bool(new.any()):
            t = float(self._clock.k[0]) * self.dt
            for p in new.nonzero().flatten().tolist():
                finite = bool(torch.isfinite(commanded[p]).all())
                self.divergence[p] = {
                    "t": t,
                    "what": "the plant state diverged" if finite else "the action is not finite",
                    "x": q[p].tolist(),
                    "x_dot": qd[p].tolist(),
                    "u": commanded[p].tolist(),
                }
            self.diverged_at[new] = t
        frozen = held | new
        if bool(frozen.any()):
            self.backend.set_state(q_before, torch.where(frozen[:, None], 0.0, qd_before), frozen)
            q, qd = self.backend.q, self.backend.qd
        return q, qd

    def _diverged(self, what: str, **state) -> None:
        """Raise SimulationDiverged naming the time, the offending plants and their state."""
        t = float(self._clock.k[0]) * self.dt
        limits = {"x": self.cfg.max_position, "x_dot": self.cfg.max_velocity, "u": math.inf}
        bad = torch.zeros(self.batch_size[0], dtype=torch.bool)
        for name, value in state.items():
            bad |= ~(value.abs() <= limits[name]).all(-1)  # NaN counts as bad
        plants = bad.nonzero().flatten().tolist()[:4] or [0]
        shown = {name: value[plants].tolist() for name, value in state.items()}
        raise SimulationDiverged(
            f"simulation diverged at t = {t:.4f} s: {what} (plants {plants}); state {shown}", t, shown
        )
