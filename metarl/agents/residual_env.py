"""The environment an RL agent trains in: a residual torque over ``nominal_id``'s feedforward under RISE, with action
repeat, over a domain-randomised family of arms and references (issues 17, 27).

One agent step holds the action a in [-1, 1]^n for ``action_repeat`` control periods of the 1 kHz plant, and RISE (Table
3's gains, beta = 0 by default) gets the feedforward u_ff = u_nom(x_d(t)) + residual_max * a: u_nom the inverse dynamics
of the family's nominal plant along x_d (controller ``nominal_id``'s feedforward, recomputed every period), the held
residual per joint within residual_max, by default the family's own bound (:func:`family_residual_bound`: the largest
|u_ss - u_nom| over the family's plants and references), so the agent can represent every plant's steady-state control.
Residual RL (Johannink et al. 2019, "Residual reinforcement learning for robot control"; Silver et al. 2018, "Residual
policy learning"), the feedforward in the place the CGAN's u_ss takes in the paper's loop. Each episode draws new plants
(every uncertain parameter within +-uncertainty_pct of the nominal), a random reference within the CGAN data's
trajectory ranges, and at random sim1's payload step (at a random time) and eq5.2's disturbance.

The reward is the negative of the paper's J_p (eq5.1) accrued over the step, so an episode's return is -J_p:
r = -sum over the held periods of (Q |x_tilde|_1 dt + R1 |u|_1 dt + R2 |u - u_prev|_1), with the calibrated
weights of :class:`~metarl.analysis.metrics.MetricsConfig` but R1 = 0 by default (``metrics``: the control's size is
what the feedforward must spend, and under the calibrated R1 the true plant's inverse dynamics return only 2.6 % more
than nominal_id's on the evaluation episodes). A plant that leaves the state box is held at rest
where it left (``on_divergence="hold"``) and keeps paying its error until the episode ends.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from metarl import keys
from metarl.agents.observation import OBS_KEY, agent_observation, observation_dim
from metarl.analysis.metrics import MetricsConfig, metric_weights
from metarl.data.steady_state import SteadyStateDataConfig, TrajectoryRanges, sample_references, steady_state_control
from metarl.envs import BACKENDS, EventsConfig, FrictionConfig, ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.fourier import to_offset_cos_sin
from metarl.loop.registry import state_primer
from metarl.loop.rollout import carry_state, program_calls, run_calls, tensor_program
from metarl.modules.error import make_error_module
from metarl.modules.oracle import InverseDynamicsFeedforward
from metarl.modules.rise import RISEConfig, make_rise_module, rise_state


@dataclass
class ResidualEnvConfig:
    """The agent's training environment."""

    batch_size: int = 16
    """plants stepped together (each episode: B new plants of the family)"""
    action_repeat: int = 10
    """control periods of the 1 kHz plant an action is held (10: the agent acts at 100 Hz)"""
    residual_max: list[float] | None = None
    """|residual| bound per joint (N m) over nominal_id's feedforward: the action in [-1, 1] times this; None: the
    family's
    bound (the largest |u_ss - u_nom| over its plants and references, family_residual_bound)"""
    t_final: float = 5.0
    """episode length (s)"""
    params: dict[str, float] = field(default_factory=dict)
    """overrides of the plant's nominal parameters (the family's centre)"""
    uncertainty_pct: float = 50.0
    """every uncertain parameter uniform within +-p % of nominal, new plants each episode"""
    trajectories: TrajectoryRanges = field(default_factory=TrajectoryRanges)
    """ranges of the random references (the CGAN data's, by default)"""
    payload_prob: float = 0.5
    """chance of sim1's payload step in an episode, at a uniform time in the episode's middle 80 %"""
    payload_frac: float = 0.25
    """its size (fraction of m2)"""
    disturbance_prob: float = 0.5
    """chance of eq5.2's disturbance in an episode"""
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    """joint friction law"""
    rise: RISEConfig = field(default_factory=RISEConfig)
    """the regulator under the residual (Table 3's gains)"""
    metrics: MetricsConfig = field(default_factory=lambda: MetricsConfig(r1=[0.0]))
    """weights of eq5.1 (the reward is -J_p's increment); R1 = 0 by default: the reward is -(Q IAE + R2 IAR), the
    control's size unpriced, since it is the feedforward's job (with the calibrated R1 the oracle's return on the
    evaluation episodes is 2.6 % above nominal_id's, without it 10 %)"""
    backend: str = "torch"
    """physics of the training plants (torch: the analytic model, batched)"""
    seed: int = 0
    """seed of the episodes' draws"""

    def __post_init__(self):
        if self.batch_size < 1 or self.action_repeat < 1:
            raise ValueError(f"batch_size and action_repeat must be >= 1, got {self.batch_size}, {self.action_repeat}")
        if not (math.isfinite(self.t_final) and self.t_final > 0):
            raise ValueError(f"t_final must be finite and > 0, got {self.t_final}")
        if self.residual_max is not None and not (
            self.residual_max and all(math.isfinite(v) and v > 0 for v in self.residual_max)
        ):
            raise ValueError(
                "residual_max must be None (the family's bound) or a list of finite values > 0, got "
                f"{self.residual_max}"
            )
        for name in ("payload_prob", "disturbance_prob"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not (math.isfinite(self.uncertainty_pct) and 0 <= self.uncertainty_pct < 100):
            raise ValueError(f"uncertainty_pct must be in [0, 100), got {self.uncertainty_pct}")


def check_agent_env(cfg: ResidualEnvConfig, n_dof: int, where: str = "agent_env") -> None:
    """The agents' training env ``cfg`` against an ``n_dof``-joint plant, before any training: its backend, its RISE's
    and its residual bound's lengths (``where``: the field's name on the command line)."""
    if cfg.backend not in BACKENDS:
        raise ValueError(f"unknown {where}.backend {cfg.backend!r}; choose one of {BACKENDS}")
    cfg.rise.check_joints(n_dof, f"{where}.rise")
    if cfg.residual_max is not None and len(cfg.residual_max) != n_dof:
        raise ValueError(f"{where}.residual_max needs {n_dof} entries (one per joint), got {len(cfg.residual_max)}")


BOUND_SAMPLES = 4096  # (plant, reference) draws of the family's residual bound, and as many at the family's corners
BOUND_POINTS = 64  # points of u_ss per reference period
BOUND_STEP = 5.0  # the bound rounded up to a multiple of this (N m)


def family_residual_bound(cfg: ResidualEnvConfig, plant, nominal: torch.Tensor, uncertain) -> torch.Tensor:
    """(n,) float64: per joint, the largest |u_ss(theta, x_d) - u_ss(theta_nom, x_d)| (eq3.8 along one period) over
    BOUND_SAMPLES plants of the family (every uncertain parameter within +-uncertainty_pct of ``nominal``) and as many
    corners of its box (each uncertain parameter at -p or +p %), each on a reference of its ranges, drawn with a fixed
    seed, rounded up to a multiple of BOUND_STEP: the residual over nominal_id that covers the family's steady-state
    control (the largest u_ss lie at the corners)."""
    g = torch.Generator().manual_seed(0)
    inside = plant.sample_params(BOUND_SAMPLES, nominal, uncertain, cfg.uncertainty_pct, g)
    columns = [plant.param_names.index(name) for name in uncertain]
    signs = torch.randint(0, 2, (BOUND_SAMPLES, len(columns)), generator=g).to(torch.float64) * 2 - 1
    corners = nominal.expand(BOUND_SAMPLES, -1).clone()
    corners[:, columns] = corners[:, columns] * (1 + cfg.uncertainty_pct / 100.0 * signs)
    params = torch.cat([inside, corners])
    data = SteadyStateDataConfig(
        n_samples=1, trajectories=dataclasses.replace(cfg.trajectories, default_fraction=0.0, perturbed_fraction=0.0)
    )
    C, omega = sample_references(data, 2 * BOUND_SAMPLES, plant.n_dof, g)
    u = steady_state_control(plant, params, C, omega, BOUND_POINTS)[1]
    u_nom = steady_state_control(plant, nominal.expand(2 * BOUND_SAMPLES, -1), C, omega, BOUND_POINTS)[1]
    worst = (u - u_nom).abs().amax(dim=(0, 1))
    return torch.ceil(worst / BOUND_STEP).clamp(min=1.0) * BOUND_STEP


CONTROL_DT = TrackingEnvConfig.control_dt  # the training plants' control period (s): the tracking env's default


def steps_per_episode(cfg: ResidualEnvConfig) -> int:
    """Agent steps in an episode of ``cfg``."""
    return int(round(cfg.t_final / CONTROL_DT / cfg.action_repeat))


class ResidualRISEEnv(EnvBase):
    """B plants under RISE plus the agent's held residual; see the module docstring."""

    batch_locked = True

    def __init__(self, cfg: ResidualEnvConfig):
        self.cfg = cfg
        super().__init__(batch_size=torch.Size([cfg.batch_size]))
        probe = TrackingEnv(self._episode_config(0, ReferenceConfig(), None, False))
        self.n_dof = probe.plant.n_dof
        check_agent_env(cfg, self.n_dof, "env")
        self.nominal = probe.nominal  # the family's centre (P,)
        self.nominal_feedforward = InverseDynamicsFeedforward(
            probe.plant, False, probe.nominal
        )  # nominal_id's u_nom(x_d)
        self.residual_max = (
            family_residual_bound(cfg, probe.plant, probe.nominal, probe.uncertain)
            if cfg.residual_max is None
            else torch.tensor(cfg.residual_max, dtype=torch.float64)
        )
        B, n = cfg.batch_size, self.n_dof
        self.observation_spec = Composite(
            {OBS_KEY: Unbounded((B, observation_dim(n)), dtype=torch.float32)}, shape=(B,)
        )
        self.action_spec = Bounded(-1.0, 1.0, (B, n), dtype=torch.float32)
        self.reward_spec = Unbounded((B, 1), dtype=torch.float32)
        flag = lambda: Categorical(2, (B, 1), dtype=torch.bool)  # noqa: E731
        self.full_done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(B,))
        self._weights = metric_weights(cfg.metrics, n)
        self.rng = torch.Generator().manual_seed(cfg.seed)

    # --- an episode ---------------------------------------------------------------------------
    def _episode_config(self, seed: int, reference: ReferenceConfig, load_time, disturbance: bool) -> TrackingEnvConfig:
        c = self.cfg
        return TrackingEnvConfig(
            backend=c.backend,
            batch_size=c.batch_size,
            params=dict(c.params),
            uncertainty_pct=c.uncertainty_pct,
            seed=seed,
            friction=c.friction,
            reference=reference,
            t_final=c.t_final + 1.0,
            on_divergence="hold",
            events=EventsConfig(load_time=load_time, load_frac=c.payload_frac, disturbance=disturbance),
        )

    def draw_episode(self) -> TrackingEnvConfig:
        """The next episode's plants, reference and events, from the env's generator."""
        c, g = self.cfg, self.rng
        data = SteadyStateDataConfig(
            n_samples=1, trajectories=dataclasses.replace(c.trajectories, default_fraction=0.0)
        )
        C, omega = sample_references(data, 1, self.n_dof, g)
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=g))
        payload = float(torch.rand(1, generator=g)) < c.payload_prob
        load_time = c.t_final * (0.1 + 0.8 * float(torch.rand(1, generator=g))) if payload else None
        disturbance = float(torch.rand(1, generator=g)) < c.disturbance_prob
        return self._episode_config(
            seed, ReferenceConfig(*to_offset_cos_sin(C[0]), omega=float(omega[0])), load_time, disturbance
        )

    def start(self, env_cfg: TrackingEnvConfig) -> None:
        """Begin an episode on ``env_cfg`` (its plants and reference): the closed loop error -> RISE(u_ff)."""
        self.plants = TrackingEnv(env_cfg)
        B, n, dt = self.cfg.batch_size, self.n_dof, self.plants.dt
        chain = [
            make_error_module(self.cfg.rise.lambda0, self.cfg.rise.lambda1),
            make_rise_module(self.cfg.rise, dt, feedforward=True),
        ]
        loop = TransformedEnv(self.plants, Compose(InitTracker(), state_primer(rise_state(self.cfg.rise, n, B), B)))
        modules, self._carried, self._init_keys = tensor_program(loop, TensorDictSequential(*chain))
        self._calls = program_calls(modules)
        td = loop.reset()
        self._state = {key: td.get(key) for key in td.keys(True, True)}
        self._residual = torch.zeros(B, n, dtype=torch.float64)
        self._u_prev = None
        self._periods = 0
        self._n_periods = steps_per_episode(self.cfg) * self.cfg.action_repeat

    def _obs(self) -> torch.Tensor:
        s = self._state
        return agent_observation(
            s[keys.POS], s[keys.VEL], s[keys.REF_POS], s[keys.REF_VEL], s[keys.REF_ACC], s[keys.TIME], s[keys.REF_OMEGA]
        )

    # --- EnvBase ------------------------------------------------------------------------------
    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        self.start(self.draw_episode())
        B = self.cfg.batch_size
        false = torch.zeros(B, 1, dtype=torch.bool)
        return TensorDict(
            {OBS_KEY: self._obs(), "done": false, "terminated": false.clone(), "truncated": false.clone()},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDict) -> TensorDict:
        action = tensordict.get("action")
        if action.shape != (self.cfg.batch_size, self.n_dof) or not bool(torch.isfinite(action).all()):
            raise ValueError(
                f"the action must be finite with shape {(self.cfg.batch_size, self.n_dof)}, got {tuple(action.shape)}"
            )
        self._residual = action.detach().to(torch.float64).clamp(-1.0, 1.0) * self.residual_max
        cost = self.hold(self.cfg.action_repeat)
        B = self.cfg.batch_size
        truncated = torch.full((B, 1), self._periods >= self._n_periods, dtype=torch.bool)
        return TensorDict(
            {
                OBS_KEY: self._obs(),
                "reward": (-cost).to(torch.float32).unsqueeze(-1),
                "done": truncated.clone(),
                "terminated": torch.zeros(B, 1, dtype=torch.bool),
                "truncated": truncated,
            },
            batch_size=self.batch_size,
        )

    def hold(self, periods: int) -> torch.Tensor:
        """Step the closed loop ``periods`` control periods under the held residual (u_ff = u_nom(x_d) + residual, u_nom
        recomputed every period); the J_p accrued (B,) (eq5.1)."""
        q, r1, r2 = self._weights
        dt = self.plants.dt
        state = self._state
        cost = torch.zeros(self.cfg.batch_size, dtype=torch.float64)
        not_init = torch.zeros(self.cfg.batch_size, 1, dtype=torch.bool)
        for _ in range(periods):
            if self._periods >= self._n_periods:
                break
            state[keys.FF_U] = (
                self.nominal_feedforward(state[keys.REF_POS], state[keys.REF_VEL], state[keys.REF_ACC], None, None)
                + self._residual
            )
            run_calls(self._calls, state)
            u = state[keys.ACTION]
            x_tilde = state[keys.REF_POS] - state[keys.POS]
            cost += ((x_tilde.abs() * q).sum(-1) + (u.abs() * r1).sum(-1)) * dt
            if (
                self._u_prev is not None
            ):  # IAR: the total variation of u from the first period on (as the metrics count it)
                cost += ((u - self._u_prev).abs() * r2).sum(-1)
            self._u_prev = u
            nxt = carry_state(state, self.plants.advance(u), self._carried, self._init_keys, not_init)
            state = nxt
            self._periods += 1
        self._state = state
        return cost

    def _set_seed(self, seed: int | None):
        self.rng = torch.Generator().manual_seed(self.cfg.seed if seed is None else int(seed))
