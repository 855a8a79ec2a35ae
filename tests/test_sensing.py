"""The sensor and actuator models (metarl.envs.sensing) against hand computations, alone and inside TrackingEnv."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.sensing import Actuator, ActuatorConfig, Sensor, SensorConfig


def test_quantisation_rounds_to_the_encoder_resolution():
    s = Sensor(SensorConfig(quantum=0.01), 2, 1, 1e-3)
    q = torch.tensor([[0.1234, -0.0551]], dtype=torch.float64)
    q_m, _ = s.reset(q, torch.zeros_like(q))
    assert q_m.tolist() == [[pytest.approx(0.12, abs=1e-15), pytest.approx(-0.06, abs=1e-15)]]


def test_filtered_difference_on_a_ramp_is_the_first_order_response():
    """q = c t: every difference is c dt, so v_k = a v_{k-1} + (1 - a) c, i.e. v_k = c (1 - a^k), a = exp(-omega_c
    dt)."""
    dt, wc, c = 1e-3, 100.0, torch.tensor([[0.7, -2.0]], dtype=torch.float64)
    s = Sensor(SensorConfig(velocity="filtered_difference", cutoff=wc), 2, 1, dt)
    s.reset(torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64))
    a = math.exp(-wc * dt)
    for k in range(1, 31):
        _, v = s.measure(c * k * dt, c)
        assert torch.allclose(v, c * (1 - a**k), rtol=1e-12, atol=0)


def test_noise_has_the_stated_std_and_follows_the_seed():
    s = Sensor(SensorConfig(noise_std=2e-3, seed=3), 2, 5000, 1e-3)
    q = torch.zeros(5000, 2, dtype=torch.float64)
    q_m, _ = s.reset(q, q)
    assert (
        abs(float(q_m.std()) - 2e-3) < 2e-3 * 0.03 and abs(float(q_m.mean())) < 2e-3 * 0.03
    )  # 10000 samples: 1 % std error
    again, _ = Sensor(SensorConfig(noise_std=2e-3, seed=3), 2, 5000, 1e-3).reset(q, q)
    assert torch.equal(q_m, again)


def test_actuator_delays_then_saturates():
    act = Actuator(ActuatorConfig(torque_limit=[1.0, 2.0], delay_steps=2), 2, 1)
    u = [
        torch.tensor([[0.5, 3.0]]),
        torch.tensor([[-4.0, 1.0]]),
        torch.tensor([[0.1, -0.2]]),
        torch.tensor([[9.0, 9.0]]),
    ]
    out = [act.applied(x.double()).tolist() for x in u]
    assert out == [[[0.0, 0.0]], [[0.0, 0.0]], [[0.5, 2.0]], [[-1.0, 1.0]]]


@pytest.mark.parametrize(
    "bad", [dict(noise_std=-1.0), dict(quantum=math.nan), dict(velocity="kalman"), dict(cutoff=0.0)]
)
def test_bad_sensor_settings_are_refused(bad):
    with pytest.raises(
        ValueError, match=f"^{next(iter(bad))} must"
    ):  # the field (recipe_config adds its path: tests/test_recipes.py)
        SensorConfig(**bad)


@pytest.mark.parametrize(
    "bad",
    [dict(torque_limit=[1.0, -1.0]), dict(torque_limit=[math.inf, 1.0]), dict(delay_steps=-1), dict(delay_steps=1.5)],
)
def test_bad_actuator_settings_are_refused(bad):
    with pytest.raises(ValueError, match=f"^{next(iter(bad))} must"):
        ActuatorConfig(**bad)


def test_torque_limit_needs_one_value_per_joint():
    with pytest.raises(ValueError, match="one per joint"):
        TrackingEnv(TrackingEnvConfig(backend="torch", actuator=ActuatorConfig(torque_limit=[1.0])))


def _rollout(cfg: TrackingEnvConfig, u_seq: torch.Tensor) -> list[dict]:
    env = TrackingEnv(cfg)
    td = env.reset()
    out = [{k: td.get(k) for k in td.keys(True, True)}]
    for u in u_seq:
        out.append(env.advance(u))
    return out


def _u_seq(B: int, T: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return 40 * torch.randn(T, B, 2, generator=g, dtype=torch.float64)


def test_env_with_delay_is_the_env_fed_the_shifted_commands():
    base = TrackingEnvConfig(backend="torch", batch_size=3, uncertainty_pct=20.0)
    u = _u_seq(3, 40)
    delayed = _rollout(TrackingEnvConfig(**{**base.__dict__, "actuator": ActuatorConfig(delay_steps=1)}), u)
    shifted = _rollout(base, torch.cat([torch.zeros(1, 3, 2, dtype=torch.float64), u[:-1]]))
    for a, b in zip(delayed[1:], shifted[1:]):
        assert torch.equal(a[keys.POS], b[keys.POS]) and torch.equal(a[keys.VEL], b[keys.VEL])


def test_env_with_saturation_is_the_env_fed_the_clipped_commands():
    base = TrackingEnvConfig(backend="torch", batch_size=2)
    u = _u_seq(2, 30)
    limit = torch.tensor([20.0, 5.0], dtype=torch.float64)
    sat = _rollout(TrackingEnvConfig(**{**base.__dict__, "actuator": ActuatorConfig(torque_limit=limit.tolist())}), u)
    clipped = _rollout(base, torch.maximum(torch.minimum(u, limit), -limit))
    assert torch.equal(sat[-1][keys.POS], clipped[-1][keys.POS])


def test_env_measures_quantised_positions_and_keeps_the_true_ones_privileged():
    cfg = TrackingEnvConfig(
        backend="torch", batch_size=2, sensor=SensorConfig(quantum=1e-3, velocity="filtered_difference", cutoff=50.0)
    )
    u = _u_seq(2, 25)
    steps = _rollout(cfg, u)
    truth = _rollout(
        TrackingEnvConfig(backend="torch", batch_size=2), u
    )  # the controller's u is given: the plant moves the same
    a, v = math.exp(-50.0 * 1e-3), torch.zeros(2, 2, dtype=torch.float64)
    for k in range(1, len(steps)):
        q = truth[k][keys.POS]
        assert torch.equal(steps[k][keys.PLANT_POS], q)
        q_m = 1e-3 * torch.round(q / 1e-3)
        assert torch.allclose(steps[k][keys.POS], q_m, atol=1e-15)
        q_prev = 1e-3 * torch.round(truth[k - 1][keys.POS] / 1e-3)
        v = a * v + (1 - a) * (q_m - q_prev) / 1e-3
        assert torch.allclose(steps[k][keys.VEL], v, rtol=1e-10, atol=1e-12)
    check_env_specs(TrackingEnv(cfg))


def test_the_paper_env_has_no_privileged_position():
    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    assert keys.PLANT_POS not in env.reset().keys(True)
