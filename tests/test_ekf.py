"""The EKF identifier of the indirect approach, and the indirect adaptor's loss."""

import math

import pytest
import torch

from metarl.analysis.metrics import MetricsConfig
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.fourier import tfs_eval
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller
from metarl.losses.tfs import TFSLoss
from metarl.modules.ekf import EKFConfig, EKFIdentifier


def test_ekf_converges_on_a_noise_free_run_without_disturbance():
    # three plants within +-50 %, tracked by RISE + exact feedforward (the oracle) for 8 s on the
    # torch backend; the EKF sees only the positions and the applied torques, and starts from the
    # nominal parameters
    cfg = TrackingEnvConfig(backend="torch", t_final=8.0, uncertainty_pct=50.0, batch_size=3, seed=5)
    env = TrackingEnv(cfg)
    log, _ = run_controller("oracle", cfg, GainsConfig(), MetricsConfig(), progress=False)
    x, u = log["x"], log["action"]
    ekf = EKFIdentifier(env.plant, env.nominal.expand(3, -1), EKFConfig(disturbance="none"), env.dt)
    B, T = x.shape[:2]
    mean, cov, up = (
        torch.zeros(B, 12, dtype=torch.float64),
        torch.zeros(B, 12, 12, dtype=torch.float64),
        torch.zeros(B, 2, dtype=torch.float64),
    )
    start_err = None
    for k in range(T):
        theta, mean, cov = ekf(x[:, k], torch.full((B, 1), k == 0), mean, cov, up)
        up = u[:, k]
        if k == 0:
            start_err = (theta[:, :8] / env.base_params[:, :8] - 1).abs()
    err = (theta[:, :8] / env.base_params[:, :8] - 1).abs()
    inertial = err[:, :4]  # m1, m2, l1, l2
    assert float(start_err[:, :4].max()) > 0.1  # it had something to learn
    assert float(inertial.max()) < 0.03, err
    assert float(err[:, 6:].max()) < 0.1, err  # viscous friction
    assert float((mean[:, :2] - x[:, -1]).abs().max()) < 1e-3


def test_ekf_with_the_oscillator_disturbance_converges_under_eq5_2():
    # the same three plants under the disturbance of eq5.2 (-80 sin 10t, 30 cos 10t), noise free: the EKF
    # whose model carries d as a harmonic oscillator of unknown frequency (starting at 8 rad/s) finds the
    # frequency, the disturbance and the parameters; the EKF without a disturbance state does not
    from metarl.envs.events import EventsConfig

    cfg = TrackingEnvConfig(
        backend="torch", t_final=16.0, uncertainty_pct=50.0, batch_size=3, seed=5, events=EventsConfig(disturbance=True)
    )
    env = TrackingEnv(cfg)
    log, _ = run_controller("oracle", cfg, GainsConfig(), MetricsConfig(rms_windows=[]), progress=False)
    x, u = log["x"], log["action"]
    t = log["t"][0, -1, 0]
    d_true = torch.stack([-80 * torch.sin(10 * t), 30 * torch.cos(10 * t)])
    errors = {}
    for dist in ("none", "oscillator"):
        ekf_cfg = EKFConfig(disturbance=dist)
        ekf = EKFIdentifier(env.plant, env.nominal.expand(3, -1), ekf_cfg, env.dt)
        S = ekf_cfg.state_size(2, 8)
        mean, cov, up = (
            torch.zeros(3, S, dtype=torch.float64),
            torch.zeros(3, S, S, dtype=torch.float64),
            torch.zeros(3, 2, dtype=torch.float64),
        )
        for k in range(x.shape[1]):
            theta, mean, cov = ekf(x[:, k], torch.full((3, 1), k == 0), mean, cov, up)
            up = u[:, k]
        errors[dist] = (theta[:, :4] / env.base_params[:, :4] - 1).abs().max()
        if dist == "oscillator":
            assert float((mean[:, -1].sqrt() - 10.0).abs().max()) < 0.05  # the frequency of eq5.2
            # d-hat predicts d over the last step (the state is d at the next control period)
            torch.testing.assert_close(mean[:, 12:14], d_true.expand(3, -1) + 0 * mean[:, 12:14], rtol=0, atol=3.0)
    assert float(errors["oscillator"]) < 0.03 and float(errors["none"]) > 0.3, errors


@pytest.mark.parametrize(
    "dist, law", [("oscillator", "coulomb_viscous"), ("random_walk", "tanh"), ("none", "stribeck")]
)
def test_analytic_ekf_jacobian_matches_central_differences(dist, law):
    # F = ds'/ds of the compiled EKF's analytic path (the plant's Jacobians, the friction and disturbance terms by the
    # chain rule) against central differences of the EKF's model step, the ratio columns through the torch
    # kernel_params of the perturbed estimate; 5 random states of plants within +-50 %
    import numpy as np

    from metarl.envs import FrictionConfig
    from metarl.loop.fused.ekf_kernel import ekf_jacobian, ekf_model_step, jacobian_scratch
    from metarl.loop.fused.indirect_loop import ekf_constants

    cfg = TrackingEnvConfig(
        backend="torch", uncertainty_pct=50.0, batch_size=5, seed=8, friction=FrictionConfig(law=law)
    )
    env = TrackingEnv(cfg)
    plant = env.plant
    ekf = EKFIdentifier(plant, env.nominal.expand(5, -1), EKFConfig(disturbance=dist), env.dt)
    n, P, S = 2, ekf.P, ekf.cfg.state_size(2, ekf.P)
    osc, constants = dist == "oscillator", ekf_constants(ekf)  # the kernel's record: the model's friction, step, cfuncs
    rng = np.random.default_rng(2)
    nominal = ekf.nominal.numpy()
    K = plant.kernel_params(env.nominal.reshape(1, -1)).shape[1]
    for b in range(5):
        m = np.concatenate(
            [rng.uniform(-2, 2, 2), rng.uniform(-3, 3, 2), rng.uniform(0.5, 1.8, P), rng.uniform(-5, 5, S - 2 * n - P)]
        )
        if osc:
            m[-1] = 90.0  # w^2
        u = rng.uniform(-80, 80, 2)

        def pp_of(s):
            return plant.kernel_params(
                ekf.params(torch.from_numpy(s[2 * n : 2 * n + P]).unsqueeze(0), ekf.nominal[b : b + 1])
            )[0]

        def step(s):
            out = np.empty(S)
            ekf_model_step(s, u, pp_of(s), m[n : 2 * n].copy(), constants, out, np.empty(n), np.empty(n))
            return out

        theta = (
            ekf.params(torch.from_numpy(m[2 * n : 2 * n + P]).unsqueeze(0), ekf.nominal[b : b + 1])[0].numpy().copy()
        )
        F = np.empty((S, S))
        ekf_jacobian(m, u, pp_of(m), theta, nominal[b], constants, F, jacobian_scratch(n, K, theta.shape[0]))
        fd = np.empty((S, S))
        for k in range(S):
            h = 1e-6 * (1 + abs(m[k]))
            sp, sm = m.copy(), m.copy()
            sp[k] += h
            sm[k] -= h
            fd[:, k] = (step(sp) - step(sm)) / (2 * h)
        np.testing.assert_allclose(F, fd, rtol=1e-6, atol=1e-8)


def test_bad_ekf_config():
    for bad in (
        {"meas_std": 0.0},
        {"fading": 1.5},
        {"theta_min": 1.2},
        {"param_std": float("nan")},
        {"disturbance": "colored"},
        {"disturbance_std": 0.0},
    ):
        with pytest.raises(ValueError):
            EKFConfig(**bad)


def test_tfs_loss_is_the_period_mean_for_harmonics():
    # for coefficients without offset the P-weighted loss equals (1/T) int |u - u_hat|^2 dt
    g = torch.Generator().manual_seed(0)
    C, C_hat = (
        torch.randn(4, 2, 11, generator=g, dtype=torch.float64),
        torch.randn(4, 2, 11, generator=g, dtype=torch.float64),
    )
    C[..., 0] = C_hat[..., 0] = 0.0
    omega = 2 * torch.pi
    t = torch.arange(4000, dtype=torch.float64) / 4000
    du = tfs_eval(C[:, None].expand(-1, 4000, -1, -1), t, omega) - tfs_eval(
        C_hat[:, None].expand(-1, 4000, -1, -1), t, omega
    )
    mean_sq = du.pow(2).sum(-1).mean(-1).mean()
    assert float(TFSLoss(5)(C_hat, C)) == pytest.approx(float(mean_sq), rel=1e-9)


def test_a_plant_whose_ekf_blew_up_keeps_its_estimate_and_the_others_go_on():
    """A held (diverged) plant's EKF state can become non-finite; its step must not raise nor touch the other plants:
    plant 1 non-finite keeps its mean and covariance, plant 0 steps as it does alone."""
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=30.0, seed=2))
    ekf = EKFIdentifier(env.plant, env.nominal.expand(2, -1), EKFConfig(), env.dt)
    alone = EKFIdentifier(env.plant, env.nominal.expand(1, -1), EKFConfig(), env.dt)
    S = ekf.cfg.state_size(2, 8)
    y = torch.tensor([[0.1, -0.2], [0.3, 0.1]], dtype=torch.float64)
    init = torch.tensor([[True], [True]])
    for form, single in ((ekf, alone),):
        _, mean, cov = form(
            y,
            init,
            torch.zeros(2, S, dtype=torch.float64),
            torch.zeros(2, S, S, dtype=torch.float64),
            torch.zeros(2, 2, dtype=torch.float64),
        )
        mean, cov = mean.clone(), cov.clone()
        mean[1], cov[1] = math.inf, math.nan  # plant 1's model blew up
        step = (
            y + 0.01,
            torch.tensor([[False], [False]]),
            mean,
            cov,
            torch.tensor([[5.0, 1.0], [3.0, 2.0]], dtype=torch.float64),
        )
        _, new_mean, new_cov = form(*step)
        kept = mean[1].clone()
        kept[4:12] = kept[4:12].clamp(
            ekf.cfg.theta_min, ekf.cfg.theta_max
        )  # as it was, its parameter ratios clamped as every step's
        assert torch.equal(new_mean[1], kept) and bool(new_cov[1].isnan().all())
        _, m0, c0 = single(step[0][:1], step[1][:1], mean[:1], cov[:1], step[4][:1])
        torch.testing.assert_close(new_mean[0], m0[0], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(new_cov[0], c0[0], rtol=1e-12, atol=1e-12)
        assert float((new_mean[0] - mean[0]).abs().max()) > 0  # and it did step
