import pytest
import torch

from metarl import keys
from metarl.analysis.metrics import MetricsConfig
from metarl.envs import EventsConfig, SimulationDiverged, TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.experiment import run_controller
from metarl.loop.rollout import run_closed_loop
from metarl.modules.rise import RISEConfig


@pytest.mark.parametrize("name", ["rise", "oracle", "baseline"])
def test_fast_runner_equals_torchrl_rollout(name):
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, events=EventsConfig(load_time=0.1)))
    closed_loop, policy = make_closed_loop(name, env, GainsConfig())
    lean = run_closed_loop(closed_loop, policy, progress=False)
    reference = closed_loop.rollout(300, policy, break_when_any_done=False)
    for key in (keys.POS, keys.ACTION, keys.REG_E):
        torch.testing.assert_close(lean[key], reference[key], rtol=0, atol=0)


def test_generic_path_with_other_transforms_equals_fast_path():
    from torchrl.envs import RewardSum

    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.2))
    closed_loop, policy = make_closed_loop("baseline", env, GainsConfig())
    fast = run_closed_loop(closed_loop, policy, progress=False)
    closed_loop.append_transform(RewardSum())
    generic = run_closed_loop(closed_loop, policy, progress=False)
    for key in (keys.POS, keys.ACTION, keys.FF_U):
        torch.testing.assert_close(fast[key], generic[key], rtol=0, atol=0)


@pytest.mark.parametrize("backend", ["torch", "mujoco"])
def test_same_seed_same_metrics(backend):
    cfg = TrackingEnvConfig(backend=backend, batch_size=2, seed=4, t_final=0.5, events=EventsConfig(load_time=0.25))
    runs = [run_controller("baseline", cfg, GainsConfig(), MetricsConfig(), progress=False)[1] for _ in range(2)]
    other = run_controller(
        "baseline", TrackingEnvConfig(**{**cfg.__dict__, "seed": 5}), GainsConfig(), MetricsConfig(), progress=False
    )[1]
    for m in ("IAE", "CE", "IAR", "J_p"):
        assert torch.equal(runs[0][m], runs[1][m])
        assert not torch.equal(runs[0][m], other[m])


def test_divergence_names_time_and_state_and_keeps_the_log(tmp_path):
    # k = 1e5 makes the explicit 1 ms step unstable: the state explodes within a few steps
    env = TrackingEnv(TrackingEnvConfig(backend="torch", t_final=1.0))
    closed_loop, policy = make_closed_loop("rise", env, GainsConfig(rise=RISEConfig(k=1e5, zero_initial_control=False)))
    path = tmp_path / "partial.pt"
    with pytest.raises(SimulationDiverged, match=r"diverged at t = 0\.\d+ s.*x_dot") as info:
        run_closed_loop(closed_loop, policy, progress=False, partial_log_path=path)
    err = info.value
    assert 0 < err.t < 1.0 and "x" in err.state
    n = err.log.shape[1]
    assert 0 < n < 1000 and n == round(err.t / 1e-3)
    saved = torch.load(path, weights_only=True)
    assert saved["action"].shape == (1, n, 2)
    assert not list(tmp_path.glob(".*tmp*"))  # nothing half-written left behind


def test_chunked_metrics_and_decimated_log_match_the_full_log():
    from metarl.analysis.metrics import MetricsConfig, PerformanceAccumulator, performance, recovery_time

    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, t_final=1.0, events=EventsConfig(load_time=0.4)))
    closed_loop, policy = make_closed_loop("baseline", env, GainsConfig())
    full = run_closed_loop(closed_loop, policy, progress=False)
    cfg = MetricsConfig(recovery_tol=0.5, recovery_hold=0.1)
    acc = PerformanceAccumulator(cfg, env.dt, 0.4)
    decimated = run_closed_loop(closed_loop, policy, progress=False, log_every=7, on_chunk=acc.update, chunk=123)
    chunked = acc.result()
    whole = performance(full, env.dt, cfg)
    for m in ("IAE", "CE", "IAR", "J_p"):
        torch.testing.assert_close(chunked[m], whole[m], rtol=1e-12, atol=0)
    torch.testing.assert_close(chunked["recovery_s"], recovery_time(full, 0.4, 0.5, 0.1), rtol=0, atol=1e-12)
    torch.testing.assert_close(decimated[keys.POS], full[keys.POS][:, ::7], rtol=0, atol=0)
    assert decimated.shape == (3, len(range(0, 1000, 7)))
