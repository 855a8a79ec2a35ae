"""A trained agent as a controller of the recipes: its residual, held for ``action_repeat`` periods, over nominal_id's
u_nom(x_d) is RISE's feedforward (the same loop it trained in, :mod:`metarl.agents.residual_env`), its actor's mode
applied.

:func:`agent_part` builds controller ``sac`` (the residual SAC of ``gains.sac_checkpoint``), ``ppo`` (the residual PPO
of
``gains.ppo_checkpoint``) and ``rl2`` (the history-conditioned SAC of ``gains.rl2_checkpoint``: the LSTM's state per
plant in
the TensorDict, stepped at the agent's steps, reset at t = 0). They are registered in :mod:`metarl.loop.controllers`,
whose
builders import this module only when an agent is built (the loop does not load SAC, PPO and their collectors)."""

from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metarl import keys
from metarl.agents.networks import ACTOR_STATE
from metarl.agents.observation import OBS_KEY, agent_observation
from metarl.agents.residual_env import CONTROL_DT, ResidualRISEEnv
from metarl.agents.store import load_agent
from metarl.loop.registry import ChainContext, ChainPart
from metarl.modules.oracle import make_nominal_feedforward
from metarl.modules.tensor_module import TensorModule

log = logging.getLogger(__name__)


class _Held(nn.Module):
    """What both held residuals share: the actor, the residual's bound, the hold, and one action of the actor's mode."""

    def __init__(self, actor, residual_max: torch.Tensor, repeat: int):
        super().__init__()
        self.actor, self.repeat = actor, int(repeat)
        self.register_buffer("residual_max", residual_max.to(torch.float64).reshape(1, -1))

    def act(self, td: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        """The residual residual_max pi(o) on ``td`` (the observation under OBS_KEY), and the actor's output."""
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = self.actor(td)
        return td["action"].to(torch.float64).clamp(-1.0, 1.0) * self.residual_max, td


class HeldOutput(NamedTuple):
    """What :class:`HeldResidual` returns each period."""

    u_ff: torch.Tensor
    """(B, n) RISE's feedforward u_nom + the held residual"""
    next_held: torch.Tensor
    """(B, n) the held residual, carried"""
    next_count: torch.Tensor
    """(B, 1) the periods done, carried (int64)"""


class HeldRecurrentOutput(NamedTuple):
    """What :class:`HeldRecurrentResidual` returns each period."""

    u_ff: torch.Tensor
    """(B, n) RISE's feedforward u_nom + the held residual"""
    next_held: torch.Tensor
    """(B, n) the held residual, carried"""
    next_count: torch.Tensor
    """(B, 1) the periods done, carried (int64)"""
    next_h: torch.Tensor
    """(B, 1, H) the actor's LSTM state h, carried"""
    next_c: torch.Tensor
    """(B, 1, H) the actor's LSTM state c, carried"""


class HeldResidual(_Held):
    """u_ff = u_nom(x_d) + residual_max pi(o_k): the actor's mode on the observation o_k at the periods k = 0, R, 2R,
    ... (R = action_repeat), held in between (zero-order hold, as in training), over nominal_id's u_nom of this
    period."""

    def forward(self, x, x_dot, x_d, xd_dot, xd_ddot, t, omega, u_nom, held, count) -> HeldOutput:
        if int(count[0, 0]) % self.repeat == 0:  # the plants of a batch step together
            obs = agent_observation(x, x_dot, x_d, xd_dot, xd_ddot, t, omega)
            held, _ = self.act(TensorDict({OBS_KEY: obs}, batch_size=obs.shape[:1]))
        return HeldOutput(u_nom + held, held, count + 1)


class HeldRecurrentResidual(_Held):
    """HeldResidual for the recurrent actor: its LSTM state (h, c) carried per plant and advanced at the agent's
    steps."""

    def forward(self, x, x_dot, x_d, xd_dot, xd_ddot, t, omega, u_nom, held, count, h, c) -> HeldRecurrentOutput:
        if int(count[0, 0]) % self.repeat == 0:
            obs = agent_observation(x, x_dot, x_d, xd_dot, xd_ddot, t, omega)
            held, td = self.act(
                TensorDict(
                    {OBS_KEY: obs, "is_init": count == 0, ACTOR_STATE[0]: h, ACTOR_STATE[1]: c},
                    batch_size=obs.shape[:1],
                )
            )
            h, c = td["next", ACTOR_STATE[0]], td["next", ACTOR_STATE[1]]
        return HeldRecurrentOutput(u_nom + held, held, count + 1, h, c)


# FF_U in: nominal_id's u_nom of this period, written by the feedforward before it (make_nominal_feedforward)
HELD_IN = {
    "x": keys.POS,
    "x_dot": keys.VEL,
    "x_d": keys.REF_POS,
    "xd_dot": keys.REF_VEL,
    "xd_ddot": keys.REF_ACC,
    "t": keys.TIME,
    "omega": keys.REF_OMEGA,
    "u_nom": keys.FF_U,
    "held": keys.AGENT_U,
    "count": keys.AGENT_COUNT,
}
HELD_OUT = {"u_ff": keys.FF_U, "next_held": ("next", *keys.AGENT_U), "next_count": ("next", *keys.AGENT_COUNT)}


def make_held_residual(actor, residual_max: torch.Tensor, repeat: int) -> TensorModule:
    return TensorModule(HeldResidual(actor, residual_max, repeat), in_keys=HELD_IN, out_keys=HELD_OUT)


def make_held_recurrent_residual(actor, residual_max: torch.Tensor, repeat: int) -> TensorModule:
    return TensorModule(
        HeldRecurrentResidual(actor, residual_max, repeat),
        in_keys={**HELD_IN, "h": keys.AGENT_H, "c": keys.AGENT_C},
        out_keys={**HELD_OUT, "next_h": ("next", *keys.AGENT_H), "next_c": ("next", *keys.AGENT_C)},
    )


def held_residual_state(n_dof: int, batch: int, lstm_hidden: int | None = None) -> dict:
    state = {
        keys.AGENT_U: (Unbounded((batch, n_dof), dtype=torch.float64), 0.0),
        keys.AGENT_COUNT: (Unbounded((batch, 1), dtype=torch.int64), 0),
    }
    if lstm_hidden is not None:
        for key in (keys.AGENT_H, keys.AGENT_C):
            state[key] = (Unbounded((batch, 1, lstm_hidden), dtype=torch.float32), 0.0)
    return state


def agent_part(kind: str, ctx: ChainContext) -> ChainPart:
    """The chain part of the agent controller ``kind`` (sac, ppo or rl2) from its checkpoint in ``ctx.gains``."""
    path = getattr(ctx.gains, f"{kind}_checkpoint")
    if path is None:
        raise ValueError(
            f"controller {kind!r} needs gains.{kind}_checkpoint (train one with recipes/train_agent.py kind={kind}; "
            "the manipulator recipe trains and caches it)"
        )
    agent = load_agent(path)
    if agent.kind != kind:
        raise ValueError(f"{path} holds a {agent.kind!r} agent, not controller {kind!r}'s")
    env_cfg = agent.env_cfg
    if abs(ctx.dt - CONTROL_DT) > 1e-12:
        raise ValueError(f"the agent {path} was trained at a control period of {CONTROL_DT} s, the env's is {ctx.dt}")
    trained_in = ResidualRISEEnv(dataclasses.replace(env_cfg, batch_size=1))  # its nominal plant and residual bound
    if trained_in.n_dof != ctx.n_dof:
        raise ValueError(f"the agent {path} was trained on a {trained_in.n_dof}-joint plant, the env's has {ctx.n_dof}")
    if trained_in.nominal.shape != ctx.env.nominal.shape or not torch.allclose(trained_in.nominal, ctx.env.nominal):
        raise ValueError(
            f"the agent {path} was trained on the family around {trained_in.nominal.tolist()}; this run's nominal "
            "plant is "
            f"{ctx.env.nominal.tolist()} (train one on it: recipes/train_agent.py env.params=...)"
        )
    nominal = make_nominal_feedforward(ctx.env.plant, trained_in.nominal)
    if agent.recurrent is None:
        module, state = (
            make_held_residual(agent.actor, trained_in.residual_max, env_cfg.action_repeat),
            held_residual_state(ctx.n_dof, ctx.batch),
        )
    else:
        module = make_held_recurrent_residual(agent.actor, trained_in.residual_max, env_cfg.action_repeat)
        state = held_residual_state(ctx.n_dof, ctx.batch, agent.recurrent.lstm_hidden)
    if (
        ctx.gains.rise != env_cfg.rise
    ):  # the run's regulator, as every controller's (a scenario's, designed for its family)
        log.info("%s: the agent trained under RISE %s; this run's RISE is %s", kind, env_cfg.rise, ctx.gains.rise)
    return ChainPart([nominal, module], state=state)
