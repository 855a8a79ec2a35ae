"""The discriminator's fault detector and the injected faults."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.analysis.fault_study import wilson_interval
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.faults import FaultConfig
from metarl.fourier import windowed_tfs
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import LOG_KEYS, run_closed_loop
from metarl.modules.fault_detector import FaultDetectorConfig, alarm_times
from metarl.modules.rise import RISEConfig

ROOT = Path(__file__).resolve().parents[1]
TRACKING_RISE = RISEConfig(k=100.0, beta=100.0)  # the fault recipe's loop: tracks to ~0.05 rad


def detector_loop(checkpoint, det, batch=2, t_final=2.5, fault=None, seed=0, params=None):
    env = TrackingEnv(
        TrackingEnvConfig(
            backend="torch",
            batch_size=batch,
            t_final=t_final,
            uncertainty_pct=30.0,
            seed=seed,
            fault=fault or FaultConfig(),
        )
    )
    if params is not None:
        env.set_params(params)
    return make_closed_loop("rise", env, GainsConfig(cgan_checkpoint=str(checkpoint), rise=TRACKING_RISE), det)


def test_moving_window_coefficients_equal_the_offline_fft(checkpoint):
    loop, policy = detector_loop(checkpoint, FaultDetectorConfig(arm_time=1.0, score_every=7))
    check_env_specs(loop)
    log = run_closed_loop(loop, policy, log_keys=(*LOG_KEYS, keys.FAULT_COEFFS), progress=False)
    u, C = log[keys.ACTION], log[keys.FAULT_COEFFS]
    _, C_fft = windowed_tfs(u, 1e-3, 2 * math.pi, 5, hop=1)  # window j: samples j .. j + N - 1
    N = 1000
    scored = [k for k in range(N - 1, u.shape[1]) if k % 7 == 0]  # the verdict instants
    assert scored[0] == 1001
    for k in scored:
        torch.testing.assert_close(C[:, k], C_fft[:, k - N + 1], rtol=0, atol=1e-9 * float(u.abs().max()))
        torch.testing.assert_close(
            C[:, k + 1 : k + 7], C[:, k : k + 1].expand_as(C[:, k + 1 : k + 7])
        )  # held in between
    assert float(C_fft[..., 1:].abs().max()) > 1.0  # the control is not trivially constant


def test_filter_and_alarm_follow_their_definitions(checkpoint):
    # the low-pass against a numpy recursion of the logged verdicts, and the online alarm against
    # the offline rule (alarm_times) on the logged filtered verdict, for both centre modes
    fired = 0
    for det in (
        FaultDetectorConfig(
            arm_time=1.2, center="learned", band=[0.495, 0.505], hold=0.05, filter_tau=0.2, score_every=5
        ),
        FaultDetectorConfig(arm_time=1.2, band=[0.3, 0.7], hold=0.1),
        FaultDetectorConfig(arm_time=1.2, band=[0.0, 1.0]),
    ):
        loop, policy = detector_loop(
            checkpoint, det, t_final=2.5, fault=FaultConfig(kind="payload", time=1.5, payload_frac=1.0)
        )
        log = run_closed_loop(loop, policy, progress=False)
        score, filtered, t = (
            log[keys.FAULT_SCORE][..., 0].numpy(),
            log[keys.FAULT_FILTERED][..., 0].numpy(),
            log[keys.TIME][0, :, 0],
        )
        every = det.score_every
        a = 1 - math.exp(-every * 1e-3 / det.filter_tau)
        y = np.full_like(score, 0.5 * (det.band[0] + det.band[1]))
        first = -(-999 // every) * every  # the first verdict instant with a full window
        for k in range(first, score.shape[1]):
            if k == first:
                y[:, k] = score[:, k]
            elif k % every == 0:
                y[:, k] = y[:, k - 1] + a * (score[:, k] - y[:, k - 1])
            else:
                y[:, k] = y[:, k - 1]
        np.testing.assert_allclose(filtered, y, rtol=0, atol=1e-12)
        offline = alarm_times(log[keys.FAULT_FILTERED][..., 0], t, det, 1e-3, 2 * math.pi)
        online = log[keys.FAULT_TIME][:, -1, 0]
        torch.testing.assert_close(online, offline)
        every_10 = alarm_times(
            log[keys.FAULT_FILTERED][:, ::5, 0], t[::5], det, 1e-3, 2 * math.pi
        )  # a decimated log holding every verdict
        torch.testing.assert_close(every_10, offline)
        assert bool((log[keys.FAULT_ALARM][:, -1, 0] == torch.isfinite(online)).all())
        fired += int(torch.isfinite(online).sum())
        if det.band == [0.0, 1.0]:
            assert not torch.isfinite(online).any()
    assert fired > 0


def test_two_plants_in_a_batch_are_watched_as_each_alone(checkpoint):
    det = FaultDetectorConfig(arm_time=1.0, center="learned", band=[0.49, 0.51], hold=0.05)
    loop, policy = detector_loop(checkpoint, det, batch=2, t_final=1.6)
    both = run_closed_loop(loop, policy, progress=False)
    env = loop.base_env
    for i in range(2):
        alone_loop, alone_policy = detector_loop(
            checkpoint, det, batch=1, t_final=1.6, params=env.base_params[i : i + 1]
        )
        alone = run_closed_loop(alone_loop, alone_policy, progress=False)
        for key in (keys.FAULT_FILTERED, keys.FAULT_TIME):
            torch.testing.assert_close(both[key][i : i + 1], alone[key], rtol=1e-6, atol=1e-7)


def _run_open_loop(fault, u_of_step, steps=400):
    env = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, t_final=steps * 1e-3, uncertainty_pct=20.0, fault=fault)
    )
    env.reset()
    out = []
    for k in range(steps):
        obs = env.advance(u_of_step(k))
        out.append((obs[keys.POS], obs[keys.VEL], obs[keys.PLANT_PARAMS]))
    return [torch.stack(x, 1) for x in zip(*out)], env


def test_injected_faults_act_as_specified():
    u = lambda k: torch.tensor([[40.0 + 0.1 * k, 10.0], [30.0, -5.0]], dtype=torch.float64)
    (x0, v0, p0), env = _run_open_loop(FaultConfig(), u)
    names = env.plant.param_names
    # payload: m2 x 1.6 from the fault step on
    (x, v, p), _ = _run_open_loop(FaultConfig(kind="payload", time=0.2, payload_frac=0.6), u)
    m2 = names.index("m2")
    torch.testing.assert_close(p[:, 199, m2], p0[:, 199, m2])
    torch.testing.assert_close(p[:, 200, m2], 1.6 * p0[:, 200, m2])
    assert torch.equal(x[:, :200], x0[:, :200]) and not torch.allclose(x[:, -1], x0[:, -1])
    # friction: every fs_i, fv_i x 3, nothing else
    (_, _, p), _ = _run_open_loop(FaultConfig(kind="friction", time=0.2, friction_factor=3.0), u)
    for i, name in enumerate(names):
        torch.testing.assert_close(p[:, -1, i], p0[:, -1, i] * (3.0 if name[:2] in ("fs", "fv") else 1.0))
    # actuator: the plant behaves as a healthy plant receiving 0.7 u after the fault step
    (x, v, _), _ = _run_open_loop(FaultConfig(kind="actuator", time=0.2, actuator_loss=0.3), u)
    (xs, vs, _), _ = _run_open_loop(FaultConfig(), lambda k: u(k) * (0.7 if k >= 200 else 1.0))
    torch.testing.assert_close(x, xs, rtol=0, atol=1e-12)
    # sensor bias: the measured positions are the true ones plus the bias; velocities untouched
    (x, v, _), _ = _run_open_loop(FaultConfig(kind="sensor_bias", time=0.2, sensor_bias=[0.05, -0.02]), u)
    torch.testing.assert_close(
        x[:, 200:] - x0[:, 200:], torch.tensor([0.05, -0.02], dtype=torch.float64).expand(2, 200, 2), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(v, v0, rtol=0, atol=0)
    torch.testing.assert_close(x[:, :200], x0[:, :200], rtol=0, atol=0)


def test_bad_fault_and_detector_settings_are_rejected(checkpoint):
    for bad, msg in [
        ({"kind": "meteor"}, "unknown fault kind"),
        ({"actuator_loss": 1.0}, "actuator_loss"),
        ({"time": float("nan")}, "^time must"),
        ({"sensor_bias": [float("inf"), 0]}, "sensor_bias"),
    ]:
        with pytest.raises(ValueError, match=msg):
            FaultConfig(**bad)
    with pytest.raises(ValueError, match="not before t_final"):
        TrackingEnv(TrackingEnvConfig(t_final=1.0, fault=FaultConfig(kind="payload", time=2.0)))
    with pytest.raises(ValueError, match="needs 2 values"):
        TrackingEnv(TrackingEnvConfig(fault=FaultConfig(kind="sensor_bias", sensor_bias=[0.1])))
    for bad, msg in [
        ({"band": [0.6, 0.4]}, "band"),
        ({"center": "median"}, "center"),
        ({"filter_tau": 0.0}, "filter_tau"),
        ({"score_every": 0}, "score_every"),
        ({"hold": -1.0}, "hold"),
    ]:
        with pytest.raises(ValueError, match=msg):
            FaultDetectorConfig(**bad)
    with pytest.raises(ValueError, match="shorter than one period"):
        detector_loop(checkpoint, FaultDetectorConfig(arm_time=0.5))
    env = TrackingEnv(TrackingEnvConfig(backend="torch"))
    with pytest.raises(ValueError, match="needs gains.cgan_checkpoint"):
        make_closed_loop("rise", env, GainsConfig(), FaultDetectorConfig())


def test_wilson_interval_against_the_closed_form():
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / (20 + 1.959964**2))  # k = 0: z^2 / (n + z^2)
    lo, hi = wilson_interval(10, 20)
    assert (lo + hi) / 2 == pytest.approx(0.5) and hi - lo == pytest.approx(
        2 * 1.959964 * math.sqrt(0.25 / 20 + 1.959964**2 / 1600) / (1 + 1.959964**2 / 20)
    )


def test_detector_stays_in_band_on_a_healthy_plant_and_leaves_it_far_outside(recipe_cgan):
    # plant 0: the Table 2 plant (inside the CGAN's +-50 % training range); plant 1: both masses x 3
    det = FaultDetectorConfig(arm_time=6.0)
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=10.0, uncertainty_pct=0.0))
    far = env.base_params.clone()
    for name in ("m1", "m2"):
        far[1, env.plant.param_names.index(name)] *= 3.0
    env.set_params(far)
    loop, policy = make_closed_loop("rise", env, GainsConfig(cgan_checkpoint=str(recipe_cgan), rise=TRACKING_RISE), det)
    log = run_closed_loop(loop, policy, progress=False)
    filtered, t = log[keys.FAULT_FILTERED][..., 0], log[keys.TIME][0, :, 0]
    armed = t >= det.arm_time
    assert float(filtered[0, armed].min()) > det.band[0] and float(filtered[0, armed].max()) < det.band[1]
    assert not bool(log[keys.FAULT_ALARM][0, -1, 0])
    assert (
        bool(log[keys.FAULT_ALARM][1, -1, 0]) and float(log[keys.FAULT_TIME][1, -1, 0]) < det.arm_time + det.hold + 0.01
    )
    assert not (det.band[0] <= float(filtered[1, -1]) <= det.band[1])


def test_fault_recipe_writes_tables_and_figures(tmp_path, checkpoint):
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    args = [
        "env.t_final=2.4",
        "env.fault.time=1.8",
        "detector.arm_time=1.2",
        "detector.hold=0.05",
        "study.n_healthy=3",
        "study.n_per_fault=2",
        "study.cases=[payload100,actuator30]",
        "roc_points=5",
        f"gains.cgan_checkpoint={checkpoint}",
        "progress=false",
        "logger.backend=csv",
        f"hydra.run.dir={out}",
    ]
    res = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "fault_detection.py"), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    table = (out / "table_fault.md").read_text()
    assert "| payload100 | 2 |" in table and "| healthy | 3 |" in table and "center=learned" in table
    for fig in ("F_Fault_Curve", "F_Fault_ROC", "F_Fault_Scores"):
        assert (out / f"{fig}.png").stat().st_size > 10_000
    # the logger's per-step discriminator verdict is the logged one, every 100 control periods
    log = torch.load(out / "log_scenario_fault.pt", weights_only=True)
    rows = np.loadtxt(
        out / "csv" / "fault_detection" / "scalars" / "scenario_fault" / "discriminator.csv", delimiter=","
    )
    np.testing.assert_array_equal(rows[:, 0], np.arange(0, 2400, 100))
    np.testing.assert_allclose(
        rows[:, 1], log["fault/score"][0, rows[:, 0].astype(int) // 10, 0].numpy(), rtol=1e-12, atol=1e-15
    )
    result = json.loads((out / "fault.json").read_text())
    assert len(result["study"]["roc"]["band"]["half_width"]) == 5 and set(result["study"]["band"]) == {
        "healthy",
        "payload100",
        "actuator30",
    }
    log = torch.load(out / "log_scenario_fault.pt", weights_only=True)
    assert log["fault/filtered"].shape == (1, 240, 1)
    # bad input fails in the recipe's check, before any work (in this process: the config the same overrides make)
    from recipe_config import recipe_config, recipe_module

    check = recipe_module("fault_detection.py").check
    for overrides, message in [
        (["env.fault.kind=none"], "needs a fault"),
        (["study.cases=[meteor]"], "unknown fault cases"),
        (["detector.band=[0.6,0.4]"], "fault band"),
        (["detector.arm_time=20"], "must come before the fault"),
    ]:
        with pytest.raises(ValueError, match=message):
            check(
                recipe_config(
                    "fault_detection.py", "fault_detection", [*overrides, f"gains.cgan_checkpoint={checkpoint}"]
                )
            )
    # without a checkpoint: bad input still fails before a CGAN is trained
    for overrides, message in [
        (["env.t_final=10"], "not before t_final"),
        (["gains.rise.lambda0=[1.0]"], "rise.lambda0 and rise.lambda1 need one entry per joint"),
    ]:
        with pytest.raises(ValueError, match=message):
            check(
                recipe_config("fault_detection.py", "fault_detection", [*overrides, f"cgan.cache={tmp_path / 'cache'}"])
            )
        assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").iterdir())
