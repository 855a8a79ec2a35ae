"""The tracking laws of the latent (metarl.modules.latent_tracking): the direct law of adaptive control through the
generator's Jacobian, tested as the Slotine-Li law is (tests/test_slotine_li.py)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from metarl import keys
from metarl.analysis.metrics import MetricsConfig
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.fourier import tfs_kernel
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.latent_tracking import TrackingLatentUpdate, tracking_gain
from metarl.modules.latent_window import LatentAdaptationConfig
from metarl.training.cgan import load_cgan

DT, OMEGA = 1e-3, 2 * math.pi
C_XD = torch.tensor([[[1.5708, 0.2, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)  # the paper's x_d, (1, n, 3)


def _label(cgan, B):
    from metarl.data.steady_state import pad_harmonics

    return pad_harmonics(C_XD, cgan.n_x).expand(B, -1, -1), torch.full((B,), OMEGA, dtype=torch.float64)


@pytest.mark.parametrize("scaling", ["box", "jacobian"])
def test_one_step_equals_a_hand_computation_through_autograd(checkpoint, scaling):
    """z_next = proj(z - dt Gamma (d(e^T u_ff)/dz) - dt sigma (z - z0)), the gradient by autograd through the
    generator's torch forward, Gamma (jacobian) from a numerical quadrature of Y_z^T Y_z over the period; e inside the
    dead zone: no step."""
    cgan, _ = load_cgan(checkpoint)
    B = 3
    g = torch.Generator().manual_seed(0)
    z0 = 0.5 * torch.randn(B, cgan.cfg.latent_dim, generator=g, dtype=torch.float64)
    z = z0 + 0.2 * torch.randn(B, cgan.cfg.latent_dim, generator=g, dtype=torch.float64)
    z[2] = torch.tensor([2.999, -2.999])  # a step leaving the box
    e = torch.randn(B, cgan.n_dof, generator=g, dtype=torch.float64)
    e[2] = e[2].sign() * 10.0
    t = torch.full((B, 1), 0.37, dtype=torch.float64)
    x_coeffs, omega = _label(cgan, B)
    cfg = LatentAdaptationConfig(
        law="tracking", tracking_gain=0.7, gain_scaling=scaling, leakage=0.3, dead_zone=0.05, start=0.0
    )
    policy = AdaptiveCGANPolicy(cgan, DT, 1)
    nothing = torch.zeros(B, cgan.n_dof, 2 * cgan.n_u + 1, dtype=torch.float64)
    c0, j0, zk = policy.refresh(
        t,
        x_coeffs,
        omega[:, None],
        z0,
        torch.ones(B, 1, dtype=torch.bool),
        nothing,
        nothing[..., None].expand(-1, -1, -1, 2),
        z0,
    )
    gain0 = tracking_gain(cfg, j0)  # Gamma from dGen/dz at z(0)
    c, j, _ = policy.refresh(t, x_coeffs, omega[:, None], z, torch.ones(B, 1, dtype=torch.bool), c0, j0, zk)
    _, _, du_dz = policy.held_output(t, omega[:, None], c, j, z, z)
    law = TrackingLatentUpdate(cfg, cgan, z0, DT, OMEGA)
    z_next, taken, boxed = law.step(t, z, e, du_dz, gain0)

    # by hand: u_ff(z) = Gen(z) Phi(t) in the torch generator, its gradient along e by autograd
    phi = tfs_kernel(t.squeeze(-1), OMEGA, cgan.n_u)
    zz = z.clone().requires_grad_(True)
    u_ff = (cgan.generate(zz, x_coeffs, omega) * phi[:, None]).sum(-1)
    scale = (1 - 0.05 / e.norm(dim=-1, keepdim=True)).clamp(min=0)
    (grad,) = torch.autograd.grad((e * scale * u_ff).sum(), zz)
    if scaling == "box":
        Gamma = 0.7 * 9.0 * torch.eye(2, dtype=torch.float64).expand(B, 2, 2)
    else:  # M = (1/T) int_T Y^T Y dt by the midpoint rule on 2000 points, Y = Phi(t)^T dGen/dz(z0) by autograd
        ts = (torch.arange(2000, dtype=torch.float64) + 0.5) / 2000
        jac = torch.autograd.functional.jacobian(lambda v: cgan.generate(v, x_coeffs, omega), z0)  # (B, n, K, B, l_z)
        J = torch.stack([jac[b, :, :, b] for b in range(B)])
        Y = torch.einsum("tk,bnkz->btnz", tfs_kernel(ts, OMEGA, cgan.n_u), J)
        M = torch.einsum("btnz,btny->bzy", Y, Y) / 2000
        Gamma = 0.7 * torch.linalg.inv(M)
        torch.testing.assert_close(
            gain0, Gamma, rtol=1e-5, atol=0
        )  # the float32 generator's Jacobian (forward mode vs autograd)
    unclamped = z - DT * (Gamma @ grad.unsqueeze(-1)).squeeze(-1) - DT * 0.3 * (z - z0)
    torch.testing.assert_close(z_next, unclamped.clamp(-3, 3), rtol=1e-5, atol=1e-12)
    assert taken.all() and torch.equal(boxed[:, 0], (unclamped.abs() > 3).any(-1)) and not boxed[:2].any()
    # inside the dead zone only the leakage acts
    small = 0.01 * e / e.norm(dim=-1, keepdim=True)
    z_in, _, _ = law.step(t, z, small, du_dz, gain0)
    torch.testing.assert_close(z_in, (z - DT * 0.3 * (z - z0)).clamp(-3, 3), rtol=0, atol=1e-15)
    # before start: no step
    late = LatentAdaptationConfig(law="tracking", start=1.0)
    z_b, taken_b, _ = TrackingLatentUpdate(late, cgan, z0, DT, OMEGA).step(t, z, e, du_dz, gain0)
    assert torch.equal(z_b, z) and not taken_b.any()


@pytest.mark.parametrize("scaling", ["box", "jacobian"])
def test_lyapunov_function_does_not_rise_and_z_converges_on_a_matched_plant(checkpoint, scaling):
    """A plant whose steady-state control is exactly the feedforward at z*: M q_ddot = u - f(t), f = Phi^T C(z*) - M
    x_d_ddot, with u_ff = Phi^T C(z) affine in z (AdaptiveCGANPolicy's first-order hold, never refreshed) and u = u_ff -
    K e, e = lambda1 (q_dot - x_d_dot) (lambda0 = 0, so v = x_d_dot and u_ff along the reference is Slotine & Li's
    feedforward). V = 1/2 s^T M s + 1/2 z~^T Gamma^-1 z~ (s = e / lambda1, lambda1 = 1) has V_dot = -K |s|^2 in
    continuous time: it does not rise beyond the explicit Euler steps' O(dt^2), and z -> z* (the reference's two
    harmonics excite both directions)."""
    cgan, _ = load_cgan(checkpoint)
    B, n, dt, K = 2, cgan.n_dof, 1e-3, 30.0
    x_coeffs, omega = _label(cgan, B)
    z0 = torch.zeros(B, cgan.cfg.latent_dim, dtype=torch.float64)
    z_star = torch.tensor([[0.8, -0.6], [-1.2, 0.4]], dtype=torch.float64)
    cfg = LatentAdaptationConfig(
        law="tracking", tracking_gain=20.0 if scaling == "box" else 60.0, gain_scaling=scaling, start=0.0
    )
    policy = AdaptiveCGANPolicy(cgan, dt, 10**9)
    nothing = torch.zeros(B, n, 2 * cgan.n_u + 1, dtype=torch.float64)
    t0 = torch.zeros(B, 1, dtype=torch.float64)
    c_hold, j_hold, z_hold = policy.refresh(
        t0,
        x_coeffs,
        omega[:, None],
        z0,
        torch.ones(B, 1, dtype=torch.bool),
        nothing,
        nothing[..., None].expand(-1, -1, -1, 2),
        z0,
    )
    gain = tracking_gain(cfg, j_hold)
    law = TrackingLatentUpdate(cfg, cgan, z0, dt, OMEGA)
    mass = torch.tensor([[2.0, 0.7], [3.5, 1.1]], dtype=torch.float64)  # M = diag, per plant

    def reference(t):  # x_d = C_XD Phi_x(t), its derivatives (one harmonic)
        w = OMEGA * t
        c, s = torch.cos(w), torch.sin(w)
        a, b = C_XD[0, :, 1], C_XD[0, :, 2]
        return (C_XD[0, :, 0] / 2 + a * c + b * s, OMEGA * (-a * s + b * c), OMEGA**2 * (-a * c - b * s))

    def u_ss(t, z):
        C = c_hold + (j_hold * (z - z_hold)[:, None, None, :]).sum(-1)
        return (C * tfs_kernel(t.squeeze(-1), OMEGA, cgan.n_u)[:, None]).sum(-1)

    t = t0.clone()
    q, qd, _ = reference(t)
    q, qd = q + 0.05, qd.clone()  # off the reference at the start
    z = z0.clone()
    Gi = torch.linalg.inv(gain)
    V, zs = [], []
    for k in range(int(4.0 / dt)):
        xd, xd_dot, xd_ddot = reference(t)
        e = qd - xd_dot  # lambda1 = 1, lambda0 = 0
        _, u_ff, du_dz = policy.held_output(t, omega[:, None], c_hold, j_hold, z, z_hold)
        u = u_ff - K * e
        zt = z - z_star
        V.append(0.5 * (mass * e * e).sum(-1) + 0.5 * (zt[:, None, :] @ Gi @ zt[:, :, None]).reshape(B))
        zs.append(z)
        z, _, _ = law.step(t, z, e, du_dz, gain)
        f = u_ss(t, z_star) - mass * xd_ddot
        qdd = (u - f) / mass
        q, qd = q + dt * qd, qd + dt * qdd
        t = t + dt
    V = torch.stack(V, 1)  # (B, steps)
    # a rise only within the explicit Euler steps' error (measured: <= 0.08 dt V(0) per step at dt = 1e-3, 0.001 at
    # 2e-4)
    assert (V.diff(dim=1) <= 0.15 * dt * V[:, :1]).all(), float((V.diff(dim=1) / V[:, :1]).max())
    assert (V[:, -1] < 0.01 * V[:, 0]).all(), V[:, -1] / V[:, 0]
    assert (zs[-1] - z_star).abs().max() < 0.1, (zs[-1], z_star)


def test_composite_rate_is_the_gradient_of_the_windows_fit_error_by_autograd(checkpoint):
    """tracking_composite's held rate after a block: kappa Gamma (-grad_z 1/2 E_W(z)) / |W| with E_W(z) = int_W |u -
    Gen(z | C_x) Phi|^2 dt (up to a constant) by autograd through the torch generator, the label C_x by least squares on
    the window's samples of x; and it moves z over the next block at that rate."""
    from metarl.data.steady_state import pad_harmonics

    cgan, _ = load_cgan(checkpoint)
    B, n, dt = 2, cgan.n_dof, 0.01
    cfg = LatentAdaptationConfig(
        law="tracking_composite", blocks_per_period=10, window_periods=1.0, start=0.0, prediction_weight=0.3
    )
    z0 = torch.zeros(B, cgan.cfg.latent_dim, dtype=torch.float64)
    law = TrackingLatentUpdate(cfg, cgan, z0, dt, OMEGA)
    g = torch.Generator().manual_seed(1)
    C_x = C_XD.expand(B, -1, -1) + 0.05 * torch.randn(
        B, n, 3, generator=g, dtype=torch.float64
    )  # the realized trajectory
    C_u = 30 * torch.randn(B, n, 2 * cgan.n_u + 1, generator=g, dtype=torch.float64)  # the applied control
    state = {
        name: torch.zeros(B, *shape, dtype=torch.float64)
        for name, shape in (
            ("pred", (2,)),
            ("gain", (2, 2)),
            ("excitation", (2, 2)),
            ("acc", (3 * n, 2 * cgan.n_u + 1)),
            ("lam", (1,)),
            ("resid", (1,)),
            ("updates", (1,)),
            ("hits", (1,)),
        )
    }
    j_hold = torch.randn(B, n, 2 * cgan.n_u + 1, 2, generator=g, dtype=torch.float64)
    z, xs, us, ts = z0.clone(), [], [], []
    steps = 100  # one period: a full window at its last step
    for k in range(steps + 1):
        t = torch.full((B, 1), k * dt, dtype=torch.float64)
        x = (C_x * tfs_kernel(t.squeeze(-1), OMEGA, 1)[:, None]).sum(-1)
        u = (C_u * tfs_kernel(t.squeeze(-1), OMEGA, cgan.n_u)[:, None]).sum(-1)
        e = torch.zeros(B, n, dtype=torch.float64)  # no tracking term: only the prediction rate moves z
        du_dz = torch.zeros(B, n, 2, dtype=torch.float64)
        out = law(
            t,
            x,
            x,
            u,
            torch.zeros_like(u),
            torch.full((B, 1), OMEGA, dtype=torch.float64),
            torch.full((B, 1), k == 0),
            z,
            e=e,
            du_dz=du_dz,
            j_hold=j_hold,
            **state,
        )
        if k == steps - 1:
            pred_after_window = out.next_pred.clone()
            z_at_fit = z.clone()
        z = out.next_z_hat
        state = {name: getattr(out, f"next_{name}") for name in state}
        if k < steps:
            xs.append(x), us.append(u), ts.append(t)
    # by hand: the window's samples, the label C_x by lstsq on x (1 harmonic), E_W by the rectangle rule as the module
    # sums
    T, X, U = torch.cat(ts, 1), torch.stack(xs, 1), torch.stack(us, 1)  # (B, steps), (B, steps, n)
    phi_x, phi_u = tfs_kernel(T, OMEGA, 1), tfs_kernel(T, OMEGA, cgan.n_u)
    label = torch.linalg.lstsq(phi_x, X).solution.mT  # (B, n, 3)
    zz = z_at_fit.clone().requires_grad_(True)
    C = cgan.generate(zz, pad_harmonics(label, cgan.n_x), torch.full((B,), OMEGA, dtype=torch.float64))
    u_hat = torch.einsum("bnk,btk->btn", C, phi_u)
    E = dt * ((U - u_hat) ** 2).sum((1, 2))
    (grad,) = torch.autograd.grad(-0.5 * E.sum(), zz)
    gamma = tracking_gain(cfg, j_hold)
    expected = 0.3 * (gamma @ (grad / (steps * dt)).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(pred_after_window, expected, rtol=1e-4, atol=1e-8)
    torch.testing.assert_close(
        z, z_at_fit + dt * pred_after_window, rtol=0, atol=1e-12
    )  # the next step moves z at that rate


ENV = TrackingEnvConfig(
    backend="torch", batch_size=3, t_final=1.0, uncertainty_pct=50.0, seed=1, events=EventsConfig(load_time=0.5)
)


def _gains(checkpoint, **kw):
    direct = LatentAdaptationConfig(**{"law": "tracking", "start": 0.2, "window_periods": 0.5, **kw})
    return GainsConfig(cgan_checkpoint=str(checkpoint), direct=direct, generator_refresh=7)


def _run(gains, env=ENV, engine="modules"):
    log, _ = run_controller("direct", env, gains, MetricsConfig(), progress=False, engine=engine)
    return log


@pytest.mark.parametrize("law", ["tracking", "tracking_composite"])
@pytest.mark.parametrize("engine", ["modules", "fused"])
def test_two_plants_in_one_batch_adapt_as_each_alone(checkpoint, law, engine):
    """The fused loop's generator is the compiled per-plant pass below 32 plants: a plant's numbers are the same to
    rounding in a batch and alone. The module chain's is torch's float32 GEMM, which sums a batch of 2 and of 1 in other
    orders: equal to that rounding, carried through the closed loop (measured: 4e-6 of the torque's scale)."""
    gains = _gains(checkpoint, law=law)
    both = _run(gains, dataclasses.replace(ENV, batch_size=2, population=2), engine)
    for p in range(2):
        alone = _run(gains, dataclasses.replace(ENV, batch_size=1, population=2, first_plant=p), engine)
        for key in (keys.POS, keys.ACTION, keys.LATENT_Z):
            x, y = both.get(key)[p], alone.get(key)[0]
            tol = 1e-12 if engine == "fused" else 2e-5 * float(x.abs().max())
            torch.testing.assert_close(y, x, rtol=0, atol=tol, msg=lambda m: f"{law} {p} {key}: {m}")
    z = both.get(keys.LATENT_Z)
    assert float((z[0, -1] - z[1, -1]).abs().max()) > 1e-4  # and the plants adapt differently


SENSED = dataclasses.replace(ENV, batch_size=4)


@pytest.mark.parametrize("law", ["tracking", "tracking_composite"])
def test_the_fused_loop_is_the_module_chain(checkpoint, law):
    """The kernel's per-step law, the refreshes (7, not dividing the block of 100) and the blocks' updates in torch,
    against the module chain (its generator the fused loop's, tests/generator_forms.py), with and without a sensor and
    an actuator; leakage and a dead zone on."""
    from generator_forms import with_fused_generator

    from metarl.envs.sensing import ActuatorConfig, SensorConfig
    from metarl.loop.controllers import make_closed_loop
    from metarl.loop.fused.tracking_loop import FusedTrackingLoop
    from metarl.loop.rollout import run_closed_loop

    gains = _gains(checkpoint, law=law, leakage=0.2, dead_zone=0.01, prediction_weight=0.01)
    for env in (
        SENSED,
        dataclasses.replace(
            SENSED,
            sensor=SensorConfig(noise_std=1e-4, quantum=1e-4, velocity="filtered_difference"),
            actuator=ActuatorConfig(torque_limit=[100.0, 40.0], delay_steps=1),
        ),
    ):
        loop, policy = make_closed_loop("direct", TrackingEnv(env), gains)
        chain = run_closed_loop(loop, with_fused_generator(policy), progress=False, log_every=3, chunk=64)
        fused = FusedTrackingLoop(TrackingEnv(env), gains).run(progress=False, log_every=3, chunk=64)
        assert set(chain.keys(True, True)) == set(fused.keys(True, True))
        for key in chain.keys(True, True):
            torch.testing.assert_close(
                fused.get(key), chain.get(key), rtol=1e-9, atol=1e-9, msg=lambda m: f"{key}: {m}"
            )
        z = chain.get(keys.LATENT_Z)
        assert float((z[:, -1] - z[:, 0]).abs().max()) > 1e-3  # z moved
        assert float(chain.get(keys.ADAPT_UPDATES)[:, -1].min()) > 500


def test_the_engine_choice_routes_a_tracking_law_to_its_fused_loop(checkpoint):
    from metarl.loop.fused import fused_loop
    from metarl.loop.fused.latent_loop import FusedLatentLoop
    from metarl.loop.fused.tracking_loop import FusedTrackingLoop

    env = TrackingEnv(dataclasses.replace(ENV, batch_size=1))
    assert isinstance(fused_loop(env, _gains(checkpoint), "direct"), FusedTrackingLoop)
    assert isinstance(fused_loop(env, _gains(checkpoint, law="realized"), "direct"), FusedLatentLoop)
    with pytest.raises(ValueError, match="windowed laws"):
        FusedLatentLoop(env, _gains(checkpoint))


@pytest.mark.parametrize(
    "field,value",
    [
        ("tracking_gain", -1.0),
        ("tracking_gain", float("nan")),
        ("leakage", -0.1),
        ("dead_zone", float("inf")),
        ("gain_scaling", "none"),
        ("prediction_weight", -1.0),
    ],
)
def test_impossible_tracking_settings_are_refused(field, value):
    from recipe_config import recipe_config

    with pytest.raises(ValueError, match=f"^{field} "):
        LatentAdaptationConfig(**{field: value})
    text = value if isinstance(value, str) else repr(value)
    with pytest.raises(ValueError, match=f"^gains.direct.{field} "):
        recipe_config("manipulator.py", "manipulator", [f"gains.direct.{field}={text}"])
