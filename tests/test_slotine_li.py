"""The classical rows: the arm's regressor, nominal_id and the Slotine-Li laws (metarl.modules.slotine_li)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from metarl import keys
from metarl.analysis.metrics import MetricsConfig
from metarl.envs import TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.envs.friction import FrictionConfig
from metarl.envs.manipulator import Manipulator2DoF
from metarl.envs.presets import preset_params
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller
from metarl.modules.slotine_li import SlotineLiConfig, SlotineLiFeedforward, base_parameter_box


@pytest.mark.parametrize("preset", ["table2", "corke_twolink", "spong_acrobot"])
@pytest.mark.parametrize("law", ["coulomb_viscous", "tanh", "stribeck"])
def test_regressor_times_base_parameters_is_the_inverse_dynamics(preset, law):
    plant = Manipulator2DoF(FrictionConfig(law=law))
    g = torch.Generator().manual_seed(3)
    params = plant.sample_params(32, plant.nominal_params(1, **preset_params(preset))[0], plant.uncertain, 50.0, g)
    q, qd, qdd = (2 * torch.randn(32, 2, generator=g, dtype=torch.float64) for _ in range(3))
    p, pi = plant.prepare(params), plant.base_params(params).unsqueeze(-1)
    tau = plant.inverse_dynamics(q, qd, qdd, p)
    assert torch.allclose((plant.regressor(q, qd, qd, qdd) @ pi).squeeze(-1), tau, rtol=0, atol=1e-12 * tau.abs().max())
    M = plant.mass_matrix(q, p)
    _, M_dot = torch.func.jvp(lambda x: plant.mass_matrix(x, p), (q,), (qd,))  # dM/dt along q_dot, by forward-mode AD
    momentum = (M @ qd.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(
        (plant.momentum_regressor(q, qd) @ pi).squeeze(-1), momentum, rtol=0, atol=1e-12 * momentum.abs().max()
    )
    remainder = (
        tau - (M @ qdd.unsqueeze(-1)).squeeze(-1) - (M_dot @ qd.unsqueeze(-1)).squeeze(-1)
    )  # u = d/dt(M q_dot) + Y_r pi
    assert torch.allclose(
        (plant.remainder_regressor(q, qd) @ pi).squeeze(-1), remainder, rtol=0, atol=1e-12 * tau.abs().max()
    )


def _tau_of_pi(pi, q, qd, v, a):
    """M(q) a + C(q, q_dot) v + G(q) + friction(v) of the 2-DoF arm written in its base parameters, by hand
    (coulomb_viscous)."""
    fs1, fs2, fv1, fv2, e1, e2, e3, g1, g12 = pi
    c2, s2 = torch.cos(q[1]), torch.sin(q[1])
    m11, m12, m22 = e1 + e2 + 2 * e3 * c2, e2 + e3 * c2, e2
    cv1 = e3 * s2 * (-qd[1] * v[0] - (qd[0] + qd[1]) * v[1])
    cv2 = e3 * s2 * qd[0] * v[0]
    t1 = (
        m11 * a[0]
        + m12 * a[1]
        + cv1
        + g1 * torch.cos(q[0])
        + g12 * torch.cos(q[0] + q[1])
        + fs1 * torch.sign(v[0])
        + fv1 * v[0]
    )
    t2 = m12 * a[0] + m22 * a[1] + cv2 + g12 * torch.cos(q[0] + q[1]) + fs2 * torch.sign(v[1]) + fv2 * v[1]
    return torch.stack([t1, t2])


def test_gradient_law_matches_a_hand_computed_step():
    plant = Manipulator2DoF()
    nominal = plant.nominal_params(1)[0]
    lo, hi = base_parameter_box(plant, nominal, plant.uncertain, 50.0)
    cfg = SlotineLiConfig(gamma=0.7)
    module = SlotineLiFeedforward(plant, nominal, lo, hi, [4.0, 2.0], [1.0, 1.0], cfg, 1e-3)
    x, x_dot = torch.tensor([[0.3, -0.2]], dtype=torch.float64), torch.tensor([[0.5, 0.1]], dtype=torch.float64)
    x_d, x_d_dot, x_d_ddot = (
        torch.tensor([[0.25, -0.1]], dtype=torch.float64),
        torch.tensor([[0.4, 0.3]], dtype=torch.float64),
        torch.tensor([[-1.0, 2.0]], dtype=torch.float64),
    )
    e = 1.0 * (x_dot - x_d_dot) + torch.tensor([4.0, 2.0], dtype=torch.float64) * (x - x_d)
    delta = torch.full((1, 9), 0.1, dtype=torch.float64)
    u_ff, theta, delta_next = module(x, x_dot, x_d, x_d_dot, x_d_ddot, e, delta)
    # by hand: v, a of the reference; pi-hat = pi_nom + h delta; Y^T e = d(e^T tau(pi))/d pi (tau linear in pi)
    v = x_d_dot[0] - torch.tensor([4.0, 2.0], dtype=torch.float64) * (x[0] - x_d[0])
    a = x_d_ddot[0] - torch.tensor([4.0, 2.0], dtype=torch.float64) * (x_dot[0] - x_d_dot[0])
    h = (hi - lo) / 2
    pi_hat = (plant.base_params(nominal[None])[0] + h * 0.1).requires_grad_(True)
    tau = _tau_of_pi(pi_hat, x[0], x_dot[0], v, a)
    (grad,) = torch.autograd.grad((e[0] * tau).sum(), pi_hat)
    expected = torch.clamp(
        0.1 - 1e-3 * 0.7 * h * grad,
        (lo - plant.base_params(nominal[None])[0]) / h,
        (hi - plant.base_params(nominal[None])[0]) / h,
    )
    assert torch.allclose(u_ff[0], tau.detach(), rtol=0, atol=1e-12)
    assert torch.allclose(theta[0], pi_hat.detach(), rtol=0, atol=1e-14)
    assert torch.allclose(delta_next[0], expected, rtol=0, atol=1e-14)


def test_box_is_the_base_parameters_at_the_corners_of_the_family():
    plant = Manipulator2DoF()
    nominal = plant.nominal_params(1)[0]
    lo, hi = base_parameter_box(plant, nominal, plant.uncertain, 50.0)
    low = plant.nominal_params(1, **{k: 0.5 * plant.nominal[k] for k in plant.uncertain})
    high = plant.nominal_params(1, **{k: 1.5 * plant.nominal[k] for k in plant.uncertain})
    # every base parameter of the arm grows with every uncertain one: the all-low and all-high corners bound it
    assert torch.allclose(lo, plant.base_params(low)[0]) and torch.allclose(hi, plant.base_params(high)[0])


ENV = TrackingEnvConfig(
    backend="torch", batch_size=3, t_final=1.0, uncertainty_pct=50.0, seed=1, events=EventsConfig(load_time=0.5)
)


def _run(name, gains, env=ENV, engine="modules"):
    log, _ = run_controller(name, env, gains, MetricsConfig(), progress=False, engine=engine)
    return log


def test_slotine_li_along_the_reference_with_gamma_zero_is_nominal_id():
    gains = GainsConfig()
    nominal = _run("nominal_id", gains)
    frozen = _run(
        "slotine_li", dataclasses.replace(gains, slotine_li=SlotineLiConfig(gamma=0.0, regressor_at="desired"))
    )
    for key in (keys.POS, keys.ACTION, keys.FF_U):
        assert torch.allclose(frozen.get(key), nominal.get(key), rtol=0, atol=1e-9)
    # and the fused loop's nominal_id is the chain's
    fused = _run("nominal_id", gains, engine="fused")
    assert torch.allclose(fused.get(keys.ACTION), nominal.get(keys.ACTION), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", ["slotine_li", "slotine_li_composite"])
def test_two_plants_in_one_batch_act_as_each_alone(name):
    gains = GainsConfig()
    both = _run(name, gains, dataclasses.replace(ENV, batch_size=2, population=2))
    for p in range(2):
        alone = _run(name, gains, dataclasses.replace(ENV, batch_size=1, population=2, first_plant=p))
        for key in (keys.POS, keys.ACTION, keys.SLI_THETA):
            assert torch.allclose(both.get(key)[p], alone.get(key)[0], rtol=0, atol=1e-12), (name, p, key)


def test_the_estimate_adapts_and_stays_in_its_box():
    gains = GainsConfig()
    log = _run("slotine_li_composite", gains)
    theta = log.get(keys.SLI_THETA)
    plant = Manipulator2DoF()
    lo, hi = base_parameter_box(plant, plant.nominal_params(1)[0], plant.uncertain, 50.0)
    assert (theta >= lo - 1e-12).all() and (theta <= hi + 1e-12).all()
    assert (theta[:, -1] - theta[:, 0]).abs().max() > 1e-3  # it moved


@pytest.mark.parametrize(
    "field,value",
    [
        ("gamma", -1.0),
        ("gamma", float("nan")),
        ("filter_bandwidth", 0.0),
        ("box_pct", 100.0),
        ("regressor_at", "nowhere"),
        ("prediction_weight", float("inf")),
    ],
)
def test_impossible_slotine_li_settings_are_refused(field, value):
    from recipe_config import recipe_config

    with pytest.raises(ValueError, match=f"^{field} "):
        SlotineLiConfig(**{field: value})
    text = value if isinstance(value, str) else repr(value)
    with pytest.raises(
        ValueError, match=f"^gains.slotine_li.{field} "
    ):  # from the command line: the setting as it spells it
        recipe_config("manipulator.py", "manipulator", [f"gains.slotine_li.{field}={text}"])


@pytest.mark.parametrize("law", ["coulomb_viscous", "tanh", "stribeck"])
def test_compiled_regressors_equal_the_torch_ones(law):
    """The plant's compiled regressor cfuncs (the fused Slotine-Li loop's) against its torch regressors, 5 random
    states."""
    import numpy as np
    from numba import njit

    from metarl.envs.compiled_step import friction_constants

    plant = Manipulator2DoF(FrictionConfig(law=law))
    regressor, momentum, remainder = (
        plant.compiled_regressor,
        plant.compiled_momentum_regressor,
        plant.compiled_remainder_regressor,
    )

    @njit
    def call_regressor(q, qd, v, a, fr, Y):
        regressor(q, qd, v, a, fr, Y)

    @njit
    def call_momentum(q, qd, Y):
        momentum(q, qd, Y)

    @njit
    def call_remainder(q, qd, fr, Y):
        remainder(q, qd, fr, Y)

    g = torch.Generator().manual_seed(3)
    q, qd, v, a = (torch.randn(5, 2, generator=g, dtype=torch.float64) for _ in range(4))
    qd[0, 1] = v[0, 0] = 0.0  # the dry friction's sign at 0
    fr = friction_constants(plant.friction_cfg)
    Y, Yp, Yr = (
        plant.regressor(q, qd, v, a).numpy(),
        plant.momentum_regressor(q, qd).numpy(),
        plant.remainder_regressor(q, qd).numpy(),
    )
    row = lambda x, b: np.ascontiguousarray(x[b].numpy())  # noqa: E731
    for b in range(5):
        out = np.full((3, 18), np.nan)
        call_regressor(row(q, b), row(qd, b), row(v, b), row(a, b), fr, out[0])
        call_momentum(row(q, b), row(qd, b), out[1])
        call_remainder(row(q, b), row(qd, b), fr, out[2])
        for got, want in zip(out, (Y[b], Yp[b], Yr[b])):
            assert np.allclose(got.reshape(2, 9), want, rtol=0, atol=1e-14), b


SENSED = dataclasses.replace(ENV, batch_size=4)


@pytest.mark.parametrize("name", ["slotine_li", "slotine_li_composite"])
def test_the_fused_loop_is_the_module_chain(name):
    from metarl.envs.sensing import ActuatorConfig, SensorConfig

    gains = GainsConfig()
    for env in (
        SENSED,
        dataclasses.replace(
            SENSED,
            sensor=SensorConfig(noise_std=1e-4, quantum=1e-4, velocity="filtered_difference"),
            actuator=ActuatorConfig(torque_limit=[100.0, 40.0], delay_steps=1),
        ),
    ):
        chain, fused = _run(name, gains, env), _run(name, gains, env, engine="fused")
        for key in (keys.POS, keys.ACTION, keys.FF_U, keys.SLI_THETA):
            assert torch.allclose(fused.get(key), chain.get(key), rtol=0, atol=1e-9), (name, key)
        assert (
            chain.get(keys.SLI_THETA)[:, -1] - chain.get(keys.SLI_THETA)[:, 0]
        ).abs().max() > 1e-3  # the estimate moved


def test_feedforward_error_of_nominal_id_is_the_parseval_rms_of_the_model_error():
    """feedforward_errors' level (a time-domain RMS over the period ending at t) against Parseval's theorem on the TFS
    coefficients of the nominal and the true steady-state control
    (metarl.analysis.adaptation_metrics.true_coefficients, an
    FFT of one period): RMS^2 = (c_0 / 2)^2 + (1/2) sum (a_k^2 + b_k^2) per joint (column 0 is twice the mean,
    eq3.13)."""

    from metarl.analysis.adaptation_metrics import feedforward_errors, true_coefficients
    from metarl.envs import TrackingEnv

    cfg = TrackingEnvConfig(backend="torch", batch_size=3, t_final=8.0, uncertainty_pct=50.0, seed=1)
    log, _ = run_controller(
        "nominal_id", cfg, GainsConfig(), MetricsConfig(rms_windows=[]), progress=False, engine="fused"
    )
    env = TrackingEnv(cfg)
    got = feedforward_errors(log, env, times=(7.5,))["ff_err_7.5"]
    c_true = true_coefficients(env, env.base_params, 12, 256)
    c_nom = true_coefficients(env, env.nominal.expand(3, -1), 12, 256)

    def power(c):  # (B, n, 2 m + 1): twice the mean, then the cosines' and sines' amplitudes
        return ((c[..., 0] / 2) ** 2 + 0.5 * (c[..., 1:] ** 2).sum(-1)).sum(-1)

    want = (power(c_nom - c_true) / power(c_true)).sqrt()
    torch.testing.assert_close(got, want, rtol=2e-3, atol=0)


def test_an_estimate_settles_when_its_implied_steady_state_control_is_near_the_latents_floor(checkpoint):
    """estimate_errors on a log whose pi-hat is 3x the loaded plant's base parameters until t_s and exactly them from
    then on: the implied control Y(x_d, ...) pi-hat, fitted over a period, equals C_uss of the plant's inverse
    dynamics (true_coefficients) to 1e-9 at the end, the error before t_s is 2 (|3 C - C| / |C|), and settle_s = t_s
    - load_time."""
    import math

    from tensordict import TensorDict

    from metarl.analysis.adaptation_metrics import LatentTargets, estimate_errors
    from metarl.envs import TrackingEnv
    from metarl.training.cgan import load_cgan

    cfg = TrackingEnvConfig(
        backend="torch", batch_size=2, t_final=3.0, uncertainty_pct=30.0, seed=2, events=EventsConfig(load_time=1.0)
    )
    env = TrackingEnv(cfg)
    targets = LatentTargets(env, load_cgan(checkpoint)[0])
    assert (targets.best_error(1.5) < 1.3).all()  # the far estimate lies outside 1.5 x the floor
    pi_loaded = env.plant.base_params(env.events.loaded(env.base_params))
    t = torch.arange(0, 3.0, 0.1, dtype=torch.float64)
    theta = torch.where((t < 1.6 - 1e-9)[None, :, None], 3 * pi_loaded[:, None], pi_loaded[:, None])
    log = TensorDict({keys.TIME: t.expand(2, -1)[..., None].clone(), keys.SLI_THETA: theta}, batch_size=[2, len(t)])
    out = estimate_errors(log, env, targets, times=(1.2, 2.9))
    torch.testing.assert_close(out["model_err_2.9"], torch.zeros(2, dtype=torch.float64), rtol=0, atol=1e-9)
    torch.testing.assert_close(out["model_err_1.2"], torch.full((2,), 2.0, dtype=torch.float64), rtol=1e-9, atol=0)
    torch.testing.assert_close(out["settle_s"], torch.full((2,), 0.6, dtype=torch.float64), rtol=0, atol=1e-9)
    assert not math.isnan(float(out["settle_s"][0]))
