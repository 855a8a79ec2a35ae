"""The direct (Meta-RL) approach: critic, continuous TD, concurrent-learning replay, adaptor."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.data.replay import ConcurrentLearningBuffer
from metarl.losses.td import ContinuousTDLoss
from metarl.modules.cgan import CGAN, CGANConfig
from metarl.modules.critic import Critic, glorot_uniform
from metarl.modules.meta_rl import AdaptorUpdate, CriticUpdate, DirectPaperConfig, LatentFromAdaptor


def test_td_loss_against_hand_computation():
    # one plant, l_c = 2: delta = r + (a_dot - gamma a)^T v by hand, and -dL/dv = sum_i delta_i a_i
    a = torch.tensor([[0.5, -0.25], [0.1, 0.2]], dtype=torch.float64)
    a_dot = torch.tensor([[1.0, 2.0], [0.0, -1.0]], dtype=torch.float64)
    r = torch.tensor([[0.3], [0.9]], dtype=torch.float64)
    v = torch.tensor([[2.0, -1.0], [2.0, -1.0]], dtype=torch.float64, requires_grad=True)
    gamma = 0.5
    out = ContinuousTDLoss(gamma)(
        TensorDict({keys.CRITIC_FEATURES: a, ("critic", "a_dot"): a_dot, keys.CRITIC_REWARD: r, keys.CRITIC_V: v}, [2])
    )
    d0 = 0.3 + (1.0 - 0.25) * 2.0 + (2.0 + 0.125) * -1.0  # = 0.3 + 1.5 - 2.125
    d1 = 0.9 + (0.0 - 0.05) * 2.0 + (-1.0 - 0.1) * -1.0  # = 0.9 - 0.1 + 1.1
    assert out["td_error"].squeeze(-1).tolist() == pytest.approx([d0, d1])
    out["loss_td"].backward()
    expected = -(d0 * a[0] + d1 * a[1])
    assert v.grad.sum(0).tolist() == pytest.approx(expected.tolist())


def test_critic_has_a_glorot_gamma_and_the_features_of_eq3_9():
    scale = torch.ones(10, dtype=torch.float64)
    critic = Critic(2, 16, scale, seed=3)
    G = critic.gamma_matrix
    bound = math.sqrt(6 / (16 + 10))
    assert G.shape == (16, 10) and float(G.abs().max()) <= bound and float(G.abs().max()) > 0.8 * bound
    torch.testing.assert_close(G, glorot_uniform(16, 10, 3))
    B = 3
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            k: torch.randn(B, 2, generator=g, dtype=torch.float64)
            for k in (keys.POS, keys.VEL, keys.REF_POS, keys.REF_VEL, keys.ACTION)
        },
        [B],
    )
    td[keys.CRITIC_V] = torch.randn(B, 16, generator=g, dtype=torch.float64)
    value, features = critic(
        *(td[k] for k in (keys.POS, keys.VEL, keys.REF_POS, keys.REF_VEL, keys.ACTION, keys.CRITIC_V))
    )
    X = torch.cat(
        [
            td[keys.POS] - td[keys.REF_POS],
            td[keys.VEL] - td[keys.REF_VEL],
            td[keys.REF_POS],
            td[keys.REF_VEL],
            td[keys.ACTION],
        ],
        -1,
    )
    a = np.tanh(X.numpy() @ G.numpy().T)
    np.testing.assert_allclose(features.numpy(), a)
    np.testing.assert_allclose(value.squeeze(-1).numpy(), (a * td[keys.CRITIC_V].numpy()).sum(-1))


def test_replay_sums_and_rank_condition():
    g = torch.Generator().manual_seed(1)
    buf = ConcurrentLearningBuffer(size=4, gamma=0.7)
    pts = [
        (
            torch.randn(2, 3, generator=g, dtype=torch.float64),
            torch.randn(2, 3, generator=g, dtype=torch.float64),
            torch.rand(2, 1, generator=g, dtype=torch.float64),
        )
        for _ in range(6)
    ]
    for i, (a, ad, r) in enumerate(pts):
        buf.record(a, ad, r, torch.full((2, 1), float(i)), torch.ones(2, 1, dtype=torch.bool))
    b, M, lam, count = buf.sums(2, 3)
    kept = pts[2:]  # FIFO: the 4 most recent
    for p in range(2):
        A = np.stack([k[0][p].numpy() for k in kept])  # (4, 3)
        Ad = np.stack([k[1][p].numpy() for k in kept])
        R = np.array([float(k[2][p]) for k in kept])
        np.testing.assert_allclose(b[p].numpy(), A.T @ R)
        np.testing.assert_allclose(M[p].numpy(), A.T @ (Ad - 0.7 * A))
        assert float(lam[p]) == pytest.approx(np.linalg.eigvalsh(A.T @ A).min())
        assert float(count[p]) == 4
    assert sorted(float(t) for t in buf.points()["t"][:, 0, 0]) == [2.0, 3.0, 4.0, 5.0]
    buf.invalidate(torch.tensor([True, False]))
    b, M, lam, count = buf.sums(2, 3)
    assert float(count[0]) == 0 and float(b[0].abs().sum()) == 0 and float(count[1]) == 4


def test_critic_update_is_the_td_loss_descent():
    # the closed-form step of eq4.10 in the loop equals -eta_v dt dL/dv of the LossModule over
    # the current point and the recorded ones
    cfg = DirectPaperConfig(
        critic_hidden=8, gamma=0.8, eta_v=3.0, replay_size=5, record_every=7, replay_gradient="semi"
    )
    dt = 1e-3
    upd = CriticUpdate(cfg, 2, dt)
    g = torch.Generator().manual_seed(2)
    B = 2
    rnd = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    for k in range(3):  # fill the replay with three recorded points
        a = rnd(B, 8).tanh()
        upd.replay.record(
            a, rnd(B, 8), rnd(B, 1).abs(), torch.full((B, 1), 1.0 + k), torch.ones(B, 1, dtype=torch.bool)
        )
    b, M, lam, count = upd.replay.sums(B, 8)
    x, xd, xr, xdr, u, v, a_prev = (
        rnd(B, 2),
        rnd(B, 2),
        rnd(B, 2),
        rnd(B, 2),
        30 * rnd(B, 2),
        rnd(B, 8),
        rnd(B, 8).tanh(),
    )
    t = torch.full(
        (B, 1), 0.010, dtype=torch.float64
    )  # step 10: not a recording step (every 7th), so the replay is as filled above
    is_init = torch.zeros(B, 1, dtype=torch.bool)
    value, reward, delta, a, next_v, *_ = upd(t, x, xd, xr, xdr, u, is_init, v, a_prev, b, M, lam, count)
    # the same through the LossModule, with autograd
    pts = upd.replay.points()
    vv = v.clone().requires_grad_(True)
    J = (5 * (x - xr).abs()).sum(-1, keepdim=True) + (0.01 * u.abs()).sum(-1, keepdim=True)  # the default Q and R
    cur = TensorDict(
        {
            keys.CRITIC_FEATURES: a,
            ("critic", "a_dot"): (a - a_prev) / dt,
            keys.CRITIC_FEATURES_PREV: a_prev,
            keys.CRITIC_REWARD: torch.exp(-J),
            keys.CRITIC_V: vv,
        },
        [B],
    )
    rep = TensorDict(
        {
            keys.CRITIC_FEATURES: pts["a"],
            ("critic", "a_dot"): pts["a_dot"],
            keys.CRITIC_FEATURES_PREV: pts["a_grad"],
            keys.CRITIC_REWARD: pts["reward"],
            keys.CRITIC_V: vv.expand(pts["a"].shape[0], B, 8),
        },
        [pts["a"].shape[0], B],
    )
    loss = ContinuousTDLoss(0.8)
    total = loss(cur)["loss_td"] + loss(rep)["loss_td"]
    total.backward()
    torch.testing.assert_close(next_v, v - dt * 3.0 * vv.grad)
    torch.testing.assert_close(reward, torch.exp(-J))
    # the residual replay: -phi_i delta_i / (1 + |phi_i|^2), phi_i = a_dot_i - gamma a_i, by hand
    upd.replay.gradient = "residual"
    b, M, lam, count = upd.replay.sums(B, 8)
    phi = pts["a_dot"] - 0.8 * pts["a"]
    delta = pts["reward"] + (phi * v).sum(-1, keepdim=True)
    by_hand = -(phi * delta / (1 + (phi * phi).sum(-1, keepdim=True))).sum(0)
    torch.testing.assert_close(b + (M @ v.unsqueeze(-1)).squeeze(-1), by_hand)


def test_rank_monitor_is_sampled_every_monitor_every_points():
    # lambda_min(Pi) is computed at every monitor_every-th recorded point and held in between;
    # where computed it is numpy's smallest eigenvalue of sum a_i a_i^T
    cfg = DirectPaperConfig(critic_hidden=3, replay_size=4, record_every=2, monitor_every=3)
    dt = 1e-3
    upd = CriticUpdate(cfg, 1, dt)
    upd.critic.gamma_matrix.copy_(torch.randn(3, 5, generator=torch.Generator().manual_seed(5), dtype=torch.float64))
    g = torch.Generator().manual_seed(6)
    B, lc = 1, 3
    v, a_prev = torch.zeros(B, lc, dtype=torch.float64), torch.zeros(B, lc, dtype=torch.float64)
    b, M, lam, count = (
        torch.zeros(B, lc, dtype=torch.float64),
        torch.zeros(B, lc, lc, dtype=torch.float64),
        torch.zeros(B, 1, dtype=torch.float64),
        torch.zeros(B, 1, dtype=torch.float64),
    )
    lams, recorded = [], []
    for k in range(14):
        x = [torch.randn(B, 1, generator=g, dtype=torch.float64) for _ in range(5)]
        t = torch.full((B, 1), k * dt, dtype=torch.float64)
        _, _, _, a, v, a_prev, b, M, lam, count = upd(t, *x, torch.full((B, 1), k == 0), v, a_prev, b, M, lam, count)
        if k % 2 == 0:
            recorded.append(a[0].numpy().copy())
        lams.append(float(lam[0]))
    for k in range(14):
        if k % 6 == 0:  # a monitor step: points 0, 3, 6 (steps 0, 6, 12)
            A = np.stack(recorded[max(0, k // 2 - 3) : k // 2 + 1])
            assert lams[k] == pytest.approx(np.linalg.eigvalsh(A.T @ A).min(), abs=1e-12)
        else:
            assert lams[k] == lams[k - 1]
    assert lams[6] != lams[5] and lams[12] != lams[11]


def test_adaptor_laws_by_hand():
    cfg = DirectPaperConfig(critic_hidden=4, eta_w=2.0)
    upd = CriticUpdate(cfg, 2, 1e-3)
    adapt = AdaptorUpdate(upd.critic, cfg, 1e-3)
    g = torch.Generator().manual_seed(4)
    a, v = torch.rand(1, 4, generator=g, dtype=torch.float64), torch.randn(1, 4, generator=g, dtype=torch.float64)
    du_dz = torch.randn(1, 2, 3, generator=g, dtype=torch.float64)  # n = 2, l_z = 3
    e, w, integral = (
        torch.randn(1, 2, generator=g, dtype=torch.float64),
        torch.randn(1, 3, 2, generator=g, dtype=torch.float64),
        torch.zeros(1, 3, dtype=torch.float64),
    )
    v_lambda, next_w, next_int = adapt(a, v, du_dz, e, w, integral)
    # dV/du by autograd through the critic's features, then eta_w dV/du du/dz_j
    u = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    Gu = upd.critic.action_columns
    pre = torch.atanh(a)  # a = tanh(pre); moving u moves pre by Gu u
    V = (v * torch.tanh(pre + u @ Gu.T)).sum()
    (dVdu,) = torch.autograd.grad(V, u)
    expected = 2.0 * (dVdu.unsqueeze(-1) * du_dz).sum(-2)
    torch.testing.assert_close(v_lambda, expected)
    torch.testing.assert_close(next_w, w + 1e-3 * expected.unsqueeze(-1) * e.unsqueeze(-2))
    torch.testing.assert_close(next_int, 1e-3 * expected * (e * e).sum())
    # eq4.14: z = z0 + w^T e - integral
    lat = LatentFromAdaptor(torch.tensor([[0.5, 0.0, -0.5]], dtype=torch.float64), "eq4.14")
    z, integral, _ = lat(
        e, torch.zeros(1, 1, dtype=torch.bool), next_w, next_int, torch.zeros(1, 2, dtype=torch.float64)
    )
    torch.testing.assert_close(
        z, torch.tensor([[0.5, 0.0, -0.5]], dtype=torch.float64) + (next_w * e.unsqueeze(-2)).sum(-1) - next_int
    )
    assert torch.equal(integral, next_int)  # no bound: the integral passes through


def test_latent_projection_clips_and_reanchors_the_integral():
    z0 = torch.tensor([[0.5, 0.0, -0.5]], dtype=torch.float64)
    w = torch.tensor([[[4.0, 0.0], [0.0, 1.0], [-6.0, 0.0]]], dtype=torch.float64)  # (1, l_z, n)
    e, no = torch.tensor([[1.0, 0.5]], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.bool)
    integral = torch.tensor([[0.5, 0.0, 0.0]], dtype=torch.float64)
    raw = z0 + (w * e.unsqueeze(-2)).sum(-1) - integral  # [4.0, 0.5, -6.5]
    z, re_anchored, _ = LatentFromAdaptor(z0, "eq4.14", z_bound=2.0)(
        e, no, w, integral, torch.zeros(1, 2, dtype=torch.float64)
    )
    torch.testing.assert_close(z, torch.tensor([[2.0, 0.5, -2.0]], dtype=torch.float64))
    torch.testing.assert_close(re_anchored, integral + raw - z)
    # the re-anchored integral puts eq4.14 exactly on the bound, so the law continues from there
    torch.testing.assert_close(z0 + (w * e.unsqueeze(-2)).sum(-1) - re_anchored, z)
    zg, ig, _ = LatentFromAdaptor(z0, "gradient", z_bound=0.25)(
        e, no, w, integral, torch.zeros(1, 2, dtype=torch.float64)
    )
    torch.testing.assert_close(zg, (z0 + (w * e.unsqueeze(-2)).sum(-1)).clamp(-0.25, 0.25))
    assert torch.equal(ig, integral)
    with pytest.raises(ValueError, match="z_bound"):
        DirectPaperConfig(z_bound=0.0)


def test_generator_jacobian_matches_autograd():
    torch.manual_seed(0)
    cgan = CGAN(CGANConfig(latent_dim=3), 2, 3, 5)
    cgan.target_std.uniform_(0.5, 2.0)
    z = torch.randn(4, 3, dtype=torch.float64)
    x, w = torch.randn(4, 2, 7, dtype=torch.float64), torch.rand(4, dtype=torch.float64) + 5
    C, J = cgan.generate_with_jacobian(z, x, w)
    Jr = torch.func.vmap(torch.func.jacrev(lambda zz, xx, ww: cgan.generate(zz, xx, ww)))(z, x, w)
    torch.testing.assert_close(C, cgan.generate(z, x, w))
    torch.testing.assert_close(J, Jr, atol=1e-6, rtol=1e-4)


def test_compiled_generator_agrees_with_torch_and_autograd():
    from metarl.loop.fused.generator import GENERATOR_BELOW, CompiledCGAN

    torch.manual_seed(1)
    cgan = CGAN(CGANConfig(latent_dim=2, hidden=64), 3, 1, 5)
    cgan.target_std.uniform_(0.5, 2.0)
    cgan.target_mean.uniform_(-1.0, 1.0)
    compiled = CompiledCGAN.of(cgan)
    z = torch.randn(5, 2, dtype=torch.float64)
    x, w = torch.randn(5, 3, 3, dtype=torch.float64), torch.rand(5, dtype=torch.float64) + 4
    assert 5 < GENERATOR_BELOW
    with torch.no_grad():
        C, J = compiled.generate_with_jacobian(z, x, w)  # compiled
        C_t, J_t = cgan.generate_with_jacobian(z, x, w)  # torch
    assert C.shape == C_t.shape == (5, 3, 11) and J.shape == J_t.shape == (5, 3, 11, 2)
    assert float((C - C_t).abs().max()) > 0  # two forms (float32, summed in different orders) ...
    torch.testing.assert_close(C, C_t, rtol=1e-5, atol=1e-5)  # ... equal to float32 rounding
    torch.testing.assert_close(J, J_t, rtol=1e-5, atol=1e-5)
    Jr = torch.func.vmap(torch.func.jacrev(lambda zz, xx, ww: cgan.generate(zz, xx, ww)))(z, x, w)
    torch.testing.assert_close(J, Jr, atol=1e-5, rtol=1e-4)
    with torch.no_grad():  # a frozen copy: the CGAN's later training does not reach it; a new copy has the new weights
        cgan.generator[0].weight.mul_(2.0)
        C_frozen, _ = compiled.generate_with_jacobian(z, x, w)
        torch.testing.assert_close(C_frozen, C, rtol=0, atol=0)
        C2, _ = CompiledCGAN.of(cgan).generate_with_jacobian(z, x, w)
        torch.testing.assert_close(C2, cgan.generate(z, x, w), rtol=1e-5, atol=1e-5)
        assert float((C2 - C).abs().max()) > 1e-3


def test_bad_direct_config():
    for bad in (
        {"gamma": 0.0},
        {"eta_v": -1.0},
        {"z_law": "nope"},
        {"replay_size": -1},
        {"q": [float("nan")]},
        {"input_scale": [1.0]},
    ):
        with pytest.raises(ValueError):
            DirectPaperConfig(**bad)


def test_adaptive_policy_holds_the_generator_to_first_order():
    from metarl.fourier import tfs_kernel
    from metarl.modules.cgan_policy import AdaptiveCGANPolicy

    torch.manual_seed(0)
    cgan = CGAN(CGANConfig(hidden=32), 2, 1, 5)
    pol = AdaptiveCGANPolicy(cgan, dt=1e-3, refresh_every=10)
    x = torch.tensor([[[0.78, 0.2, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    w = torch.full((1, 1), 2 * math.pi, dtype=torch.float64)
    hold = (
        torch.zeros(1, 2, 11, dtype=torch.float64),
        torch.zeros(1, 2, 11, 2, dtype=torch.float64),
        torch.zeros(1, 2, dtype=torch.float64),
    )
    z0 = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    for k in range(15):
        t = torch.full((1, 1), k * 1e-3, dtype=torch.float64)
        z = z0 + 1e-3 * k  # a slowly moving latent
        C, u, du_dz, *hold = pol(t, x, w, z, torch.full((1, 1), k == 0), *hold)
        with torch.no_grad():
            exact = cgan.generate(z, x, w.squeeze(-1))
        if k % 10 == 0:
            torch.testing.assert_close(
                C, exact, rtol=1e-5, atol=1e-5
            )  # refreshed: the generator itself (float32, compiled or torch)
        else:
            err = float((C - exact).abs().max())
            assert err < 1e-3 * float(exact.abs().max())  # first-order hold between refreshes
        phi = tfs_kernel(t.squeeze(-1), w.squeeze(-1), 5)
        torch.testing.assert_close(u, (C * phi.unsqueeze(-2)).sum(-1))
