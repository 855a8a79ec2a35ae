"""The agents' actor and critics (TorchRL modules): a tanh-Gaussian actor and twin Q-networks on the
observation of :mod:`metarl.agents.residual_env`."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, LSTMModule, ProbabilisticActor, TanhNormal, ValueOperator

from metarl.agents.observation import OBS_KEY


@dataclass
class NetworkConfig:
    """Sizes of the actor and the critics."""

    hidden: int = 256
    """units per hidden layer"""
    layers: int = 2
    """hidden layers"""
    init_std: float = 0.05
    """the untrained actor's std of the pre-tanh Gaussian (its exploration at the start)"""

    def __post_init__(self):
        if self.hidden < 1 or self.layers < 1 or not self.init_std > 0:
            raise ValueError(
                f"hidden and layers must be >= 1 and init_std > 0, got {self.hidden}, {self.layers}, {self.init_std}"
            )


def _gaussian_head(in_key, in_features: int, n_act: int, cfg: NetworkConfig) -> TensorDictModule:
    """(loc, scale) of the pre-tanh Gaussian; the last layer zero: the untrained residual is 0, the agent starts as RISE
    alone (residual RL's usual start)."""
    mlp = MLP(
        in_features=in_features, out_features=2 * n_act, num_cells=[cfg.hidden] * cfg.layers, activation_class=nn.ReLU
    )
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    net = nn.Sequential(mlp, NormalParamExtractor(scale_mapping=f"biased_softplus_{cfg.init_std}", scale_lb=1e-4))
    return TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"])


def _squashed(module, action_spec) -> ProbabilisticActor:
    """a ~ tanh(N(loc, scale)) in [-1, 1]^n (SAC's squashed Gaussian)."""
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=False,
    )


def make_actor(obs_dim: int, n_act: int, cfg: NetworkConfig, action_spec) -> ProbabilisticActor:
    """a ~ tanh(N(mu(o), sigma(o))) in [-1, 1]^n."""
    return _squashed(_gaussian_head(OBS_KEY, obs_dim, n_act, cfg), action_spec)


def make_qvalue(obs_dim: int, n_act: int, cfg: NetworkConfig) -> ValueOperator:
    """Q(o, a)."""
    net = MLP(
        in_features=obs_dim + n_act, out_features=1, num_cells=[cfg.hidden] * cfg.layers, activation_class=nn.ReLU
    )
    return ValueOperator(net, in_keys=[OBS_KEY, "action"])


def init_lazy(modules, env) -> None:
    """Run each module once on a reset of ``env`` (materialises shapes; no learning)."""
    td = env.fake_tensordict()
    for m in modules:
        m(td.clone())


@dataclass
class RecurrentConfig:
    """The history-conditioned (RL²-style) agent's recurrence."""

    lstm_hidden: int = 64
    """LSTM state size (the actor and the critics each have one)"""
    slice_len: int = 32
    """training sequences (agent steps) sampled from the stored episodes; SAC's batch_size must be a multiple"""

    def __post_init__(self):
        if self.lstm_hidden < 1 or self.slice_len < 2:
            raise ValueError(f"lstm_hidden must be >= 1 and slice_len >= 2, got {self.lstm_hidden}, {self.slice_len}")


ACTOR_STATE = ("actor_h", "actor_c")  # the recurrent actor's LSTM state keys
CRITIC_STATE = ("critic_h", "critic_c")  # the recurrent critics'


def make_recurrent_actor(
    obs_dim: int, n_act: int, cfg: NetworkConfig, rec: RecurrentConfig, action_spec
) -> tuple[ProbabilisticActor, LSTMModule]:
    """The history-conditioned actor (RL²-style, Duan et al. 2016; Wang et al. 2016): an LSTM over the observations
    of the episode so far (reset where is_init), its output into the tanh-Gaussian head. Returns the actor and its LSTM
    (whose ``make_tensordict_primer()`` the env needs)."""
    lstm = LSTMModule(
        input_size=obs_dim,
        hidden_size=rec.lstm_hidden,
        in_keys=[OBS_KEY, *ACTOR_STATE],
        out_keys=["actor_embed", *(("next", k) for k in ACTOR_STATE)],
    )
    head = _gaussian_head("actor_embed", rec.lstm_hidden, n_act, cfg)
    return _squashed(TensorDictSequential(lstm, head), action_spec), lstm


def make_recurrent_qvalue(
    obs_dim: int, n_act: int, cfg: NetworkConfig, rec: RecurrentConfig
) -> tuple[TensorDictSequential, LSTMModule]:
    """Q(h_t, a_t): an LSTM of its own over the observations, then an MLP of its output and the action."""
    lstm = LSTMModule(
        input_size=obs_dim,
        hidden_size=rec.lstm_hidden,
        in_keys=[OBS_KEY, *CRITIC_STATE],
        out_keys=["critic_embed", *(("next", k) for k in CRITIC_STATE)],
    )
    net = MLP(
        in_features=rec.lstm_hidden + n_act,
        out_features=1,
        num_cells=[cfg.hidden] * cfg.layers,
        activation_class=nn.ReLU,
    )
    return TensorDictSequential(lstm, ValueOperator(net, in_keys=["critic_embed", "action"])), lstm


def make_ppo_actor(obs_dim: int, n_act: int, cfg: NetworkConfig, action_spec) -> ProbabilisticActor:
    """PPO's actor (after TorchRL's sota-implementations/ppo, mujoco): a ~ tanh(N(mu(o), sigma)) in [-1, 1]^n with a
    state-independent, learned sigma starting at ``init_std``, and the log-probability of the sampled action kept for
    ClipPPOLoss's ratio. mu's last layer zero: the untrained agent is nominal_id (the residual's mode 0)."""
    mlp = MLP(in_features=obs_dim, out_features=n_act, num_cells=[cfg.hidden] * cfg.layers, activation_class=nn.Tanh)
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    net = nn.Sequential(mlp, AddStateIndependentNormalScale(n_act, scale_lb=1e-6, init_value=math.log(cfg.init_std)))
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[OBS_KEY], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
        return_log_prob=True,
    )


def make_value(obs_dim: int, cfg: NetworkConfig) -> ValueOperator:
    """PPO's state value V(o)."""
    net = MLP(in_features=obs_dim, out_features=1, num_cells=[cfg.hidden] * cfg.layers, activation_class=nn.Tanh)
    return ValueOperator(net, in_keys=[OBS_KEY])
