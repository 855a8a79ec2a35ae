import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.envs import EventsConfig, TrackingEnv, TrackingEnvConfig
from metarl.envs.faults import FaultConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop


@pytest.mark.parametrize("backend", ["torch", "mujoco", "compiled"])
@pytest.mark.parametrize("batch", [1, 4])
def test_check_env_specs(backend, batch):
    env = TrackingEnv(TrackingEnvConfig(backend=backend, batch_size=batch, t_final=1.0))
    check_env_specs(env)


@pytest.mark.parametrize("backend", ["torch", "mujoco"])
def test_check_env_specs_with_controller_state(backend):
    env = TrackingEnv(TrackingEnvConfig(backend=backend, batch_size=2, t_final=1.0))
    closed_loop, _ = make_closed_loop("baseline", env, GainsConfig())
    check_env_specs(closed_loop)


def test_parameter_draw_is_seeded_and_within_range():
    a = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=256, seed=7))
    b = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=256, seed=7))
    c = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=256, seed=8))
    assert torch.equal(a.base_params, b.base_params)
    assert not torch.equal(a.base_params, c.base_params)
    ratio = a.base_params / a.nominal
    names = a.plant.param_names
    for i, name in enumerate(names):
        if name not in a.plant.uncertain:  # g and the links' shape (com, gyr): the nominal's, in every plant
            assert torch.all(a.base_params[:, i] == a.nominal[i])
        else:
            assert ratio[:, i].min() >= 0.5 and ratio[:, i].max() <= 1.5
            assert ratio[:, i].min() < 0.6 and ratio[:, i].max() > 1.4  # the whole range is used


def test_observations_do_not_share_memory():
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2))
    td0 = env.reset()
    td0.set("action", torch.ones(2, 2, dtype=torch.float64))
    td1 = env.step(td0)["next"]
    for key in [keys.POS, keys.VEL, keys.REF_POS, keys.PLANT_PARAMS]:
        assert td0.get(key).data_ptr() != td1.get(key).data_ptr()


def test_reference_and_disturbance_follow_the_paper():
    env = TrackingEnv(TrackingEnvConfig(backend="torch", events=EventsConfig(disturbance=True)))
    td = env.reset()
    for _ in range(250):
        td.set("action", torch.zeros(1, 2, dtype=torch.float64))
        td = env.step(td)["next"]
    t = float(td[keys.TIME])
    assert t == pytest.approx(0.25)
    assert td[keys.REF_POS][0].tolist() == pytest.approx(
        [math.pi / 4 + 0.2 * math.cos(2 * math.pi * t), math.sin(2 * math.pi * t)]
    )
    assert td[keys.REF_ACC][0].tolist() == pytest.approx(
        [-0.2 * (2 * math.pi) ** 2 * math.cos(2 * math.pi * t), -((2 * math.pi) ** 2) * math.sin(2 * math.pi * t)]
    )
    assert td[keys.PLANT_DISTURBANCE][0].tolist() == pytest.approx([-80 * math.sin(10 * t), 30 * math.cos(10 * t)])


@pytest.mark.parametrize("backend", ["torch", "mujoco", "compiled"])
def test_payload_step_changes_m2_at_load_time(backend):
    env = TrackingEnv(
        TrackingEnvConfig(
            backend=backend, uncertainty_pct=0, t_final=0.2, events=EventsConfig(load_time=0.1, load_frac=0.25)
        )
    )
    closed_loop, policy = make_closed_loop("rise", env, GainsConfig())
    ro = closed_loop.rollout(200, policy, break_when_any_done=False)
    m2 = ro["next", "plant", "params"][0, :, env.plant.param_names.index("m2")]
    t = ro["next", "t"][0, :, 0]
    assert torch.all(m2[t <= 0.1 - 1e-9] == 4.0) and torch.all(m2[t > 0.1 + 1e-9] == 5.0)
    # the physics really changed: the MuJoCo model's mass, the torch model's parameters
    if backend == "mujoco":
        assert env.backend.physics[0].model.body_mass[-1] == pytest.approx(5.0)
    else:
        assert float(env.backend.params[0, 1]) == 5.0
    env.reset()  # reset undoes the payload
    assert float(env.params[0, 1]) == 4.0


def test_collector_drives_the_env():
    from torchrl.collectors import Collector

    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.05))
    closed_loop, policy = make_closed_loop("rise", env, GainsConfig())
    collector = Collector(closed_loop, policy, frames_per_batch=40, total_frames=120)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 3
    assert batches[0][keys.ACTION].shape == (2, 20, 2)
    # the episode (50 steps) ends at step 50 and the collector resets it
    truncated = torch.cat([b["next", "truncated"][..., 0] for b in batches], 1)
    t = torch.cat([b[keys.TIME][..., 0] for b in batches], 1)
    assert truncated[:, 49].all() and truncated.sum() == 2
    assert torch.all(t[:, 50] == 0) and t[0, 49] == pytest.approx(0.049)
    assert torch.isfinite(batches[-1][keys.POS]).all()


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(plant="pendulum9"), "unknown plant"),
        (dict(backend="bullet"), "unknown backend"),
        (dict(batch_size=0), "batch_size"),
        (dict(control_dt=-1e-3), "control_dt"),
        (dict(t_final=float("nan")), "t_final"),
        (dict(params={"m7": 1.0}), "unknown parameters"),
        (dict(params={"m1": -1.0}), "must be > 0"),
        (dict(params={"fs1": float("inf")}), "finite"),
        (dict(uncertainty_pct=100), "uncertainty_pct"),
        (dict(uncertain=["mass"]), "unknown uncertain"),
        (dict(x0=[0.0]), "x0"),
        (dict(x0=[0.0, float("nan")]), "x0"),
        (dict(events=EventsConfig(load_time=50.0)), "not before t_final"),
        (dict(events=EventsConfig(load_time=1.0, load_param="m9")), "events.load_param 'm9' is not a parameter"),
        (
            dict(events=EventsConfig(load_param="m9")),
            "events.load_param 'm9' is not a parameter",
        ),  # set, its event off: still checked
        (
            dict(events=EventsConfig(disturbance=True, dist_sin=[1.0])),
            "events.dist_sin and events.dist_cos need 2 entries",
        ),
        (dict(events=EventsConfig(dist_cos=[1.0, 2.0, 3.0])), "events.dist_sin and events.dist_cos need 2 entries"),
        (dict(fault=FaultConfig(sensor_bias=[0.1, 0.1, 0.1])), "fault.sensor_bias needs 2 values"),
    ],
)
def test_bad_config_is_rejected(overrides, match):
    with pytest.raises(ValueError, match=match):
        TrackingEnv(TrackingEnvConfig(**{"backend": "torch", **overrides}))


def test_non_finite_action_is_rejected():
    from metarl.envs import SimulationDiverged

    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    td = env.reset()
    td.set("action", torch.tensor([[float("nan"), 0.0]], dtype=torch.float64))
    with pytest.raises(SimulationDiverged, match="action is not finite"):
        env.step(td)


def test_partial_reset_restarts_only_the_selected_plants():
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, t_final=1.0))
    td = env.reset()
    for _ in range(5):
        td.set("action", torch.ones(3, 2, dtype=torch.float64))
        td = env.step(td)["next"]
    moved = td[keys.POS].clone()
    out = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    assert out[keys.TIME][:, 0].tolist() == pytest.approx([0.005, 0.0, 0.005])
    assert torch.equal(out[keys.POS][1], torch.zeros(2, dtype=torch.float64))
    assert torch.equal(out[keys.POS][0], moved[0])
    ref = env.reference(out[keys.TIME][:, 0], 0)
    torch.testing.assert_close(out[keys.REF_POS], ref)
