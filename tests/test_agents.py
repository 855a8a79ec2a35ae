"""The RL agents' environment, training and controller (metarl.agents): specs, the residual's bound against the family's
steady-state control, the reward against the recipe's metrics on the same closed loop, a checkpoint's round trip, the
agent as a controller acting as in training, and short SAC and PPO runs improving on a fixed seed."""

import dataclasses

import pytest
import torch
from recipe_config import recipe_module
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from metarl import keys
from metarl.agents.ppo import PPOConfig, make_ppo_agent_env, train_ppo
from metarl.agents.residual_env import ResidualEnvConfig, ResidualRISEEnv
from metarl.agents.sac import SACConfig, make_networks, train_sac
from metarl.agents.store import load_agent, save_agent
from metarl.agents.training import evaluate
from metarl.analysis.metrics import performance
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.io import BrokenArtefact
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop

SMALL = ResidualEnvConfig(batch_size=3, t_final=0.5, payload_prob=1.0, disturbance_prob=1.0, seed=4)


def test_agent_env_passes_check_env_specs():
    check_env_specs(ResidualRISEEnv(dataclasses.replace(SMALL, batch_size=2)))


def test_ppo_env_passes_check_env_specs_and_its_actor_acts_on_it():
    env, actor, value = make_ppo_agent_env(dataclasses.replace(SMALL, batch_size=2), PPOConfig())
    check_env_specs(env)
    td = env.rollout(
        3, actor, break_when_any_done=False
    )  # the stochastic actor: actions within the spec, their log-probabilities
    assert bool((td["action"].abs() <= 1).all()) and bool(torch.isfinite(td["action_log_prob"]).all())
    assert value(td)["state_value"].shape == (2, 3, 1)


def test_bad_agent_settings_are_errors():
    for bad in (
        dict(action_repeat=0),
        dict(residual_max=[float("nan"), 1.0]),
        dict(residual_max=[]),
        dict(payload_prob=1.5),
        dict(uncertainty_pct=100.0),
    ):
        with pytest.raises(ValueError):
            ResidualEnvConfig(**bad)
    with pytest.raises(ValueError, match="residual_max needs 2"):
        ResidualRISEEnv(dataclasses.replace(SMALL, residual_max=[1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="gamma"):
        SACConfig(gamma=1.0)
    for bad in (dict(gae_lambda=0.0), dict(clip_epsilon=float("inf")), dict(epochs=0), dict(entropy_coef=-1.0)):
        with pytest.raises(ValueError):
            PPOConfig(**bad)


def test_residual_bound_covers_the_family_steady_state_control():
    """The default residual covers |u_ss - u_nom| of the family: on the paper's reference at the family's corners (all 8
    parameters at +50 % and at -50 %), by the plant's inverse dynamics along x_d computed here on a time grid, and on
    fresh plants and references drawn with another seed (eq3.8 evaluated independently by tfs_eval)."""
    import math

    from metarl.data.steady_state import SteadyStateDataConfig, sample_references
    from metarl.fourier import from_offset_cos_sin, tfs_eval

    env = ResidualRISEEnv(dataclasses.replace(SMALL, batch_size=1))
    nominal, bound = env.nominal, env.residual_max
    probe = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=1))  # the family's plant, built on its own
    plant = probe.plant
    torch.testing.assert_close(probe.nominal, nominal)

    def u_along(params, C, omega, t):
        x, xd, xdd = (tfs_eval(C, t, omega, k) for k in range(3))
        return plant.inverse_dynamics(x, xd, xdd, plant.prepare(params.expand(t.shape[0], -1)))

    t = torch.linspace(0, 1, 401, dtype=torch.float64)
    C = from_offset_cos_sin([math.pi / 4, 0.0], [[0.2], [0.0]], [[0.0], [1.0]])
    C = C.expand(t.shape[0], *C.shape)
    u_nom = u_along(nominal, C, 2 * math.pi, t)
    columns = [plant.param_names.index(name) for name in probe.uncertain]
    for corner in (1.5, 0.5):
        params = nominal.clone()
        params[columns] *= corner
        worst = (u_along(params, C, 2 * math.pi, t) - u_nom).abs().amax(0)
        assert bool((worst < bound).all()), (corner, worst, bound)
        if corner == 1.5:
            assert float(worst[0]) > 250  # a wide family: the old bound of 30 N m covered about a tenth of it
    g = torch.Generator().manual_seed(123)
    params = plant.sample_params(256, nominal, probe.uncertain, SMALL.uncertainty_pct, g)
    Cs, omegas = sample_references(
        SteadyStateDataConfig(n_samples=1, trajectories=dataclasses.replace(SMALL.trajectories, default_fraction=0.0)),
        256,
        2,
        g,
    )
    covered = 0
    for i in range(256):
        tt = torch.linspace(0, 2 * math.pi / float(omegas[i]), 97, dtype=torch.float64)
        Ci = Cs[i].expand(tt.shape[0], *Cs[i].shape)
        diff = (u_along(params[i], Ci, float(omegas[i]), tt) - u_along(nominal, Ci, float(omegas[i]), tt)).abs().amax(0)
        covered += bool((diff <= bound).all())
    assert covered == 256


def _episode_env(env: ResidualRISEEnv):
    """The TrackingEnv of the env's next episode (its plants, reference and events), built independently."""
    cfg = env.draw_episode()
    env.set_seed(SMALL.seed)  # the env's own reset draws the same episode
    return TrackingEnv(dataclasses.replace(cfg, t_final=SMALL.t_final))


def test_return_with_no_residual_is_minus_jp_of_nominal_id():
    """Zero actions for one episode: the env's return per plant equals -J_p (eq5.1) that the recipe's metrics give for
    nominal_id (the recipe's own closed loop) on the same plants, reference, payload step and disturbance."""
    env = ResidualRISEEnv(SMALL)
    rise_env = _episode_env(env)
    td = env.rollout(50, lambda td: td.set("action", torch.zeros(3, 2)), break_when_any_done=False)
    returns = td["next", "reward"].sum(-2).squeeze(-1).to(torch.float64)
    assert bool(td["next", "done"][:, -1].all())
    loop, policy = make_closed_loop("nominal_id", rise_env, GainsConfig(rise=SMALL.rise), progress=False)
    log = run_closed_loop(loop, policy, progress=False)
    jp = performance(log, rise_env.dt, SMALL.metrics)["J_p"]
    torch.testing.assert_close(returns, -jp, rtol=1e-5, atol=1e-5)  # the reward is float32
    assert float(jp.min()) > 0.1
    # and the recipe-loop return of the learning curves' reference lines equals the untrained agent's evaluation
    untrained = make_ppo_agent_env(SMALL, PPOConfig())[1]
    controller_return = recipe_module("train_agent.py").controller_return  # the recipe's (where it is used)
    assert controller_return("nominal_id", SMALL, seed=5) == pytest.approx(evaluate(untrained, SMALL, seed=5), rel=1e-5)
    assert controller_return("oracle_nod", SMALL, seed=5) != pytest.approx(
        controller_return("nominal_id", SMALL, seed=5), rel=1e-3
    )


def test_checkpoint_round_trip_and_the_agent_as_a_controller(tmp_path):
    """A (briefly) trained agent saved and loaded gives the same actions; as the recipe's controller 'sac' on an
    episode's plants it applies what the training env applies: the same return (-J_p) to float32."""
    cfg = SACConfig(
        total_frames=3 * 50 * 2,
        init_random_frames=150,
        frames_per_batch=150,
        updates_per_batch=3,
        batch_size=32,
        seed=1,
    )
    agent = train_sac(SMALL, cfg, progress=False)
    path = tmp_path / "agent.pt"
    save_agent(agent, path)
    loaded = load_agent(path)
    obs = torch.randn(7, agent.actor.module[0].module[0][0].in_features)
    from tensordict import TensorDict

    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a1 = agent.actor(TensorDict({"observation": obs}, [7]))["action"]
        a2 = loaded.actor(TensorDict({"observation": obs}, [7]))["action"]
    assert torch.equal(a1, a2) and float(a1.abs().max()) > 0
    # the training env's deterministic episode against the recipe's closed loop with controller sac
    env = ResidualRISEEnv(SMALL)
    episode = _episode_env(env)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(50, loaded.actor, break_when_any_done=False)
    returns = td["next", "reward"].sum(-2).squeeze(-1).to(torch.float64)
    loop, policy = make_closed_loop("sac", episode, GainsConfig(sac_checkpoint=str(path)), progress=False)
    log = run_closed_loop(loop, policy, progress=False)
    torch.testing.assert_close(returns, -performance(log, episode.dt, SMALL.metrics)["J_p"], rtol=1e-5, atol=1e-5)
    assert float(log.get(keys.FF_U).abs().max()) > 0  # the residual acted
    # a broken checkpoint is named
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(BrokenArtefact, match="agent.pt"):
        load_agent(path)


def test_ppo_checkpoint_as_the_controller_ppo(tmp_path):
    """A briefly trained PPO agent, saved and loaded, is controller 'ppo': its deterministic episode in the training env
    and the recipe's closed loop on that episode's plants give the same return to float32; a sac checkpoint is not a
    ppo's."""
    agent = train_ppo(
        SMALL,
        PPOConfig(total_frames=300, frames_per_batch=150, minibatch_size=50, epochs=2, eval_every=0, seed=3),
        progress=False,
    )
    path = tmp_path / "ppo.pt"
    save_agent(agent, path)
    loaded = load_agent(path)
    assert loaded.kind == "ppo" and isinstance(loaded.train_cfg, PPOConfig)
    env = ResidualRISEEnv(SMALL)
    episode = _episode_env(env)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(50, loaded.actor, break_when_any_done=False)
    assert float(td["action"].abs().max()) > 0  # it learned something to apply
    returns = td["next", "reward"].sum(-2).squeeze(-1).to(torch.float64)
    loop, policy = make_closed_loop("ppo", episode, GainsConfig(ppo_checkpoint=str(path)), progress=False)
    log = run_closed_loop(loop, policy, progress=False)
    torch.testing.assert_close(returns, -performance(log, episode.dt, SMALL.metrics)["J_p"], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="not controller 'sac'"):
        make_closed_loop("sac", episode, GainsConfig(sac_checkpoint=str(path)), progress=False)
    other = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=1, params={"m1": 9.0}))  # another family's centre
    with pytest.raises(ValueError, match="trained on the family around"):
        make_closed_loop("ppo", other, GainsConfig(ppo_checkpoint=str(path)), progress=False)


@pytest.mark.slow
def test_short_sac_run_improves_the_return_on_a_fixed_seed():
    """25 s of SAC (16 plants, 1 s episodes) on a narrow residual (30 N m over nominal_id): the actor's mode does better
    on held-out episodes than the untrained actor (nominal_id), by at least 2 % (measured: -4.411 -> -4.124). On the
    default, full-range residual a run of twice the steps first falls (-4.411 -> -11.08): SAC's actor follows its young
    critic far from the data, as the 20-min learning curve shows before it recovers (docs/agents.md)."""
    env_cfg = ResidualEnvConfig(batch_size=16, t_final=1.0, residual_max=[30.0, 30.0])
    cfg = SACConfig(total_frames=16_000, frames_per_batch=800, updates_per_batch=40, eval_every=0, seed=0)
    untrained, _ = make_networks(env_cfg, cfg)
    before = evaluate(untrained, env_cfg, seed=77)
    after = evaluate(train_sac(env_cfg, cfg, progress=False).actor, env_cfg, seed=77)
    assert after > before + 0.02 * abs(before), (before, after)


@pytest.mark.slow
def test_short_ppo_run_improves_the_return_on_a_fixed_seed():
    """50 s of PPO (16 plants, 1 s episodes, the default full-range residual): the actor's mode does better on held-out
    episodes than the untrained actor (nominal_id), by at least 0.3 % (measured: -4.411 -> -4.383; the oracle's headroom
    on such episodes is about 10 %)."""
    env_cfg = ResidualEnvConfig(batch_size=16, t_final=1.0)
    cfg = PPOConfig(total_frames=48_000, frames_per_batch=1600, minibatch_size=400, eval_every=0, seed=0)
    before = evaluate(make_ppo_agent_env(env_cfg, cfg)[1], env_cfg, seed=77)
    after = evaluate(train_ppo(env_cfg, cfg, progress=False).actor, env_cfg, seed=77)
    assert after > before + 0.003 * abs(before), (before, after)


def test_untrained_actors_are_nominal_id():
    env = ResidualRISEEnv(SMALL)
    for actor in (make_networks(SMALL, SACConfig())[0], make_ppo_agent_env(SMALL, PPOConfig())[1]):
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = env.rollout(5, actor, break_when_any_done=False)
        assert torch.equal(td["action"], torch.zeros_like(td["action"]))


def test_recurrent_agent_state_is_per_plant_and_survives_a_reload(tmp_path):
    """rl2 (LSTM actor and critics): briefly trained, saved and loaded, it acts the same; as the recipe's controller its
    LSTM state is per plant: two plants in one batch get the residuals each gets alone."""
    from metarl.agents.networks import RecurrentConfig
    from metarl.envs import TrackingEnvConfig

    rec = RecurrentConfig(lstm_hidden=16, slice_len=8)
    env_cfg = dataclasses.replace(SMALL, batch_size=2, t_final=0.3)
    cfg = SACConfig(
        total_frames=2 * 30 * 3, frames_per_batch=60, updates_per_batch=3, batch_size=32, eval_every=0, seed=2
    )
    agent = train_sac(env_cfg, cfg, progress=False, recurrent=rec)
    path = tmp_path / "rl2.pt"
    save_agent(agent, path)
    loaded = load_agent(path)
    assert loaded.recurrent == rec
    for a, b in zip(agent.actor.state_dict().values(), loaded.actor.state_dict().values()):
        assert torch.equal(a, b)
    gains = GainsConfig(rl2_checkpoint=str(path))
    both = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, seed=9, t_final=0.3))
    loop, policy = make_closed_loop("rl2", both, gains, progress=False)
    u_both = run_closed_loop(loop, policy, progress=False).get(keys.FF_U)
    assert float(u_both.abs().max()) > 0 and not torch.allclose(u_both[0], u_both[1])  # it acted, differently per plant
    for i in range(2):
        alone = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=1, seed=9, t_final=0.3))
        alone.set_params(both.base_params[i : i + 1])
        loop, policy = make_closed_loop("rl2", alone, gains, progress=False)
        torch.testing.assert_close(
            run_closed_loop(loop, policy, progress=False).get(keys.FF_U)[0], u_both[i], rtol=1e-5, atol=1e-5
        )
    with pytest.raises(ValueError, match="not controller 'sac'"):
        make_closed_loop("sac", both, GainsConfig(sac_checkpoint=str(path)), progress=False)
