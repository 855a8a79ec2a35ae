"""RISE, the baseline's laws and the oracle against hand computations, and closed-loop behaviour."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.envs import EventsConfig, TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop, make_policy
from metarl.loop.rollout import run_closed_loop
from metarl.modules.rise import RISEConfig, make_rise_module
from metarl.modules.rise_nn import RISENNConfig, make_nn_feedforward


def rise_by_hand(e_seq, ff_seq, alpha, k, beta0, beta_rate, dt):
    """eq17 with forward-Euler integral, u_new = u - u(0), and beta_hat_dot = rate |e|_1."""
    nu = np.zeros(2)
    beta = beta0
    u0 = None
    out = []
    for e, ff in zip(e_seq, ff_seq):
        u = ff - (k + 1) * e - nu
        if u0 is None:
            u0 = u.copy()
        out.append(u - u0)
        nu = nu + dt * (alpha * (k + 1) * e + beta * np.sign(e))
        beta = beta + dt * beta_rate * np.abs(e).sum()
    return np.array(out), nu, beta


@pytest.mark.parametrize("beta_rate", [0.0, 3.0])
def test_rise_matches_hand_computation(beta_rate):
    rng = np.random.default_rng(0)
    T, dt = 50, 1e-3
    e_seq, ff_seq = rng.normal(size=(T, 2)), rng.normal(size=(T, 2)) * 10
    cfg = RISEConfig(alpha=5.0, k=20.0, beta=0.7, beta_rate=beta_rate)
    module = make_rise_module(cfg, dt, feedforward=True)
    td = TensorDict(
        {
            keys.REG_INTEGRAL: torch.zeros(1, 2, dtype=torch.float64),
            keys.REG_U0: torch.zeros(1, 2, dtype=torch.float64),
            keys.REG_BETA: torch.full((1, 1), 0.7, dtype=torch.float64),
        },
        batch_size=[1],
    )
    actions = []
    for i in range(T):
        td.set(keys.REG_E, torch.from_numpy(e_seq[i : i + 1]))
        td.set(keys.FF_U, torch.from_numpy(ff_seq[i : i + 1]))
        td.set(keys.IS_INIT, torch.tensor([[i == 0]]))
        module(td)
        actions.append(td[keys.ACTION][0].numpy().copy())
        td.set(keys.REG_INTEGRAL, td["next", *keys.REG_INTEGRAL])
        td.set(keys.REG_U0, td["next", *keys.REG_U0])
        if beta_rate > 0:
            td.set(keys.REG_BETA, td["next", *keys.REG_BETA])
    expected, nu, beta = rise_by_hand(e_seq, ff_seq, 5.0, 20.0, 0.7, beta_rate, dt)
    np.testing.assert_allclose(np.array(actions), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(td[keys.REG_INTEGRAL][0].numpy(), nu, rtol=1e-12)
    assert np.allclose(actions[0], 0.0)  # the paper's u_new starts at zero
    if beta_rate > 0:
        assert float(td[keys.REG_BETA]) == pytest.approx(beta, rel=1e-12)


def test_nn_feedforward_law_matches_hand_computation():
    cfg = RISENNConfig(weight_rate=7.0, leakage=0.3)
    module = make_nn_feedforward(cfg, n_dof=2, omega=2.0, dt=1e-3)
    net = module.module
    V = net.V.numpy()
    W = np.random.default_rng(1).normal(size=(1, cfg.n_features, 2))
    xd, xdd, xddd, e = (np.random.default_rng(i).normal(size=(1, 2)) for i in range(2, 6))
    td = TensorDict(
        {
            keys.REF_POS: torch.from_numpy(xd),
            keys.REF_VEL: torch.from_numpy(xdd),
            keys.REF_ACC: torch.from_numpy(xddd),
            keys.REG_E: torch.from_numpy(e),
            keys.NN_WEIGHTS: torch.from_numpy(W),
        },
        batch_size=[1],
    )
    module(td)
    s = np.concatenate([[1.0], xd[0], xdd[0] / 2.0, xddd[0] / 4.0])
    phi = np.concatenate([[1.0], np.tanh(s @ V)])
    np.testing.assert_allclose(td[keys.FF_U][0].numpy(), phi @ W[0], rtol=1e-12)
    W_next = W[0] - 1e-3 * 7.0 * (np.outer(phi, e[0]) + 0.3 * np.linalg.norm(e[0]) * W[0])
    np.testing.assert_allclose(td["next", *keys.NN_WEIGHTS][0].numpy(), W_next, rtol=1e-12)


def test_baseline_has_31_tunable_parameters():
    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    closed_loop, _ = make_closed_loop("baseline", env, GainsConfig())
    td = closed_loop.reset()
    assert td[keys.NN_WEIGHTS][0].numel() + td[keys.REG_BETA][0].numel() == 31  # Table 3's N_p


def test_oracle_feedforward_is_the_inverse_dynamics_of_the_true_plant():
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, events=EventsConfig(disturbance=True)))
    policy, _ = make_policy("oracle", env, GainsConfig())
    td = env.reset()
    td.set(keys.IS_INIT, torch.ones(3, 1, dtype=torch.bool))
    td.update(
        {keys.REG_INTEGRAL: torch.zeros(3, 2, dtype=torch.float64), keys.REG_U0: torch.zeros(3, 2, dtype=torch.float64)}
    )
    policy(td)
    p = env.plant.prepare(env.base_params)
    u = env.plant.inverse_dynamics(td[keys.REF_POS], td[keys.REF_VEL], td[keys.REF_ACC], p) + td[keys.PLANT_DISTURBANCE]
    np.testing.assert_allclose(td[keys.FF_U].numpy(), u.numpy(), rtol=1e-12)


@pytest.mark.parametrize(
    "overrides", [dict(alpha=0.0), dict(k=-1.0), dict(beta=-0.1), dict(k=float("nan")), dict(beta_rate=-1.0)]
)
def test_impossible_gains_are_rejected(overrides):
    with pytest.raises(ValueError, match="gain"):
        RISEConfig(**overrides)


def test_wrong_gain_shapes_are_rejected():
    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    with pytest.raises(ValueError, match="lambda0"):
        make_policy("rise", env, GainsConfig(rise=RISEConfig(lambda0=[4.0, 2.0, 1.0], lambda1=[1.0, 1.0, 1.0])))
    with pytest.raises(ValueError, match="Hurwitz"):
        make_policy("rise", env, GainsConfig(rise=RISEConfig(lambda0=[4.0, -2.0])))
    with pytest.raises(ValueError, match="unknown controller"):
        make_policy("pid", env, GainsConfig())


def test_exact_feedforward_drives_the_error_to_zero():
    """With the plant's exact inverse dynamics the error dynamics are linear and stable, so the
    tracking error must vanish; RISE alone keeps a large periodic error."""
    env = TrackingEnv(TrackingEnvConfig(backend="torch", uncertainty_pct=0, t_final=12.0))
    errs = {}
    for name in ("oracle", "rise"):
        closed_loop, policy = make_closed_loop(name, env, GainsConfig())
        log = run_closed_loop(closed_loop, policy, progress=False)
        errs[name] = float((log[keys.POS] - log[keys.REF_POS])[:, -1000:].abs().max())
    assert errs["oracle"] < 0.01
    assert errs["rise"] > 0.3
