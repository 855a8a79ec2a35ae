"""The controller registry: a controller is a builder of the modules around RISE, registered by name.

Every closed loop is filtered error -> [the controller's modules] -> RISE -> [its modules after
RISE] (-> CMC on the spine). A controller says what goes in the brackets, what state it carries,
and whether it changes RISE's gains. A new controller is one builder and one
``register_controller(Controller(...))``, on the manipulator and (with ``spine=True``) the spine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
from torchrl.data import Composite
from torchrl.envs import TensorDictPrimer

from metarl.modules.rise import RISEConfig


@dataclass
class ChainContext:
    """What a controller's builder gets."""

    env: object
    """the env (a TrackingEnv, or on the spine a SpineEnv)"""
    gains: object
    """the recipe's gains (GainsConfig, or on the spine SpineGainsConfig)"""
    cgan: object | None
    """the loaded CGAN of ``gains.cgan_checkpoint`` for a controller that needs one, else None"""
    z_init: torch.Tensor | None
    """(B, l_z) the latent a CGAN controller starts from (zeros, or the spine's gains.z_init)"""
    cgan_meta: dict | None = None
    """that CGAN's checkpoint metadata (its data settings)"""
    n_dof: int = 0
    """the joints (on the spine: its 3 virtual DoF)"""
    progress: bool = True
    """show a progress bar for work the builder does (training a cached part)"""

    @property
    def batch(self) -> int:
        return self.env.batch_size[0]

    @property
    def dt(self) -> float:
        return self.env.dt


@dataclass
class ChainPart:
    """A controller's part of the chain."""

    before: list = field(default_factory=list)
    """modules between the filtered error and RISE (the feedforward, its latent source)"""
    after: list = field(default_factory=list)
    """modules after RISE (online learning that needs the applied control)"""
    state: dict = field(default_factory=dict)
    """carried state, key -> (spec, initial value)"""
    rise: RISEConfig | None = None
    """RISE's gains when the controller changes them (None: the recipe's)"""
    rise_alone: bool = False
    """RISE alone: no feedforward enters RISE (its u = u_RISE)"""


@dataclass(frozen=True)
class Controller:
    """A registered controller."""

    name: str
    """its name in configs and tables"""
    build: Callable[[ChainContext], ChainPart]
    """its part of the chain"""
    needs_cgan: bool = False
    """it needs gains.cgan_checkpoint"""
    adaptive: bool = False
    """it adapts z online (drawn in F_z)"""
    spine: bool = False
    """it builds on the spine as well (uses nothing of the manipulator's env)"""
    same_without_disturbance: str | None = None
    """the controller whose closed loop this one equals exactly when d = 0 (the recipe runs it once)"""
    tunable: Callable[[ChainContext], int] | None = None
    """N_p of Table 3: the parameters it tunes online (None: 0)"""
    log_keys: tuple = ()
    """keys it adds to the closed loop's log beyond metarl.loop.rollout.LOG_KEYS"""
    prior: Callable[[object], str] | None = None
    """an adaptive controller's prior, said in the run's table and log: gains -> e.g. "z(0) = 0" (None: not adaptive)"""
    fused: str | None = None
    """its fused closed loop as "module:name" (a FusedLoop class, or a function of (env, gains, controller) returning
    one, metarl.loop.fused; an ``unsupported(env, gains, controller)`` on it lists what it cannot run); None: the
    module chain only"""


CONTROLLERS: dict[str, Controller] = {}


def register_controller(controller: Controller) -> Controller:
    """Make ``controller`` available by its name (a name registered twice is an error)."""
    if controller.name in CONTROLLERS:
        raise ValueError(f"a controller named {controller.name!r} is already registered")
    CONTROLLERS[controller.name] = controller
    return controller


def controller(name: str, spine: bool = False) -> Controller:
    """The registered controller ``name`` (on the spine: one registered with spine=True)."""
    allowed = spine_controllers() if spine else tuple(CONTROLLERS)
    if name not in allowed:
        raise ValueError(f"unknown {'spine ' if spine else ''}controller {name!r}; choose one of {allowed}")
    return CONTROLLERS[name]


def spine_controllers() -> tuple[str, ...]:
    return tuple(n for n, c in CONTROLLERS.items() if c.spine)


def adaptive_controllers() -> tuple[str, ...]:
    return tuple(n for n, c in CONTROLLERS.items() if c.adaptive)


def cgan_controllers() -> tuple[str, ...]:
    return tuple(n for n, c in CONTROLLERS.items() if c.needs_cgan)


def state_primer(state: dict, batch: int) -> TensorDictPrimer:
    """The TensorDictPrimer of carried state given as key -> (spec, initial value)."""
    return TensorDictPrimer(
        Composite({k: spec for k, (spec, _) in state.items()}, shape=(batch,)),
        default_value={k: v for k, (_, v) in state.items()},
        reset_key="_reset",
    )
