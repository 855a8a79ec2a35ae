"""The windowed latent adaptation of the direct controller (metarl.modules.latent_window)."""

import dataclasses
import math

import pytest
import torch

from metarl import keys
from metarl.analysis.metrics import MetricsConfig
from metarl.data.steady_state import pad_harmonics
from metarl.envs import TrackingEnvConfig
from metarl.fourier import tfs_fit, tfs_kernel
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller, simulation_env_config
from metarl.modules.latent_window import LatentAdaptationConfig, WindowedLatentUpdate, latent_state
from metarl.training.cgan import load_cgan

DT, OMEGA = 0.01, 2 * math.pi
BLOCK = 10  # control periods per block of the tests' laws: a period of 100 control periods in 10 blocks
C_XD = torch.tensor([[[1.5708, 0.2, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)  # the paper's x_d, (1, n, 3)


def drive(update: WindowedLatentUpdate, signals, steps: int, z0: torch.Tensor):
    """Step the update module over ``steps`` control periods; ``signals(t, z)`` -> (x, u, u_ff) for (B, 1) times."""
    cgan = update.cgan
    B = z0.shape[0]
    state = {k: torch.zeros(s.shape, dtype=torch.float64) for k, (s, _) in latent_state(cgan, B).items()}
    z = z0.clone()
    zs = []
    for k in range(steps):
        t = torch.full((B, 1), k * DT, dtype=torch.float64)
        x, u, u_ff = signals(t, z)
        out = update(
            t,
            x,
            x,
            u,
            u_ff,
            C_XD.expand(B, -1, -1),
            torch.full((B, 1), OMEGA, dtype=torch.float64),
            torch.full((B, 1), k == 0),
            z,
            *(state[k_] for k_ in list(state)[1:]),
        )
        z = out[0]
        state = dict(zip(state, out))
        zs.append(z.clone())
    return torch.stack(zs, 1), state


def periodic(cgan, z_true, label=C_XD, x_coeffs=C_XD):
    """x along ``x_coeffs`` and u = Phi^T Gen(z_true | label): a plant whose steady-state control the generator
    holds."""
    B = z_true.shape[0]
    lab = pad_harmonics(label, cgan.n_x).expand(B, -1, -1)
    om = torch.full((B,), OMEGA, dtype=torch.float64)
    with torch.no_grad():
        C_true = cgan.generate(z_true, lab, om)

    def signals(t, z):
        phi_x = tfs_kernel(t.squeeze(-1), OMEGA, (x_coeffs.shape[-1] - 1) // 2)
        x = (x_coeffs * phi_x[:, None]).sum(-1).expand(t.shape[0], -1)
        phi = tfs_kernel(t.squeeze(-1), OMEGA, cgan.n_u)
        with torch.no_grad():
            C_ff = cgan.generate(z, lab[:1].expand(z.shape[0], -1, -1), om[:1].expand(z.shape[0]))
        return x, (C_true * phi[:, None]).sum(-1), (C_ff * phi[:, None]).sum(-1)

    return signals, C_true


@pytest.mark.parametrize("law", ["realized", "fel"])
def test_one_step_equals_a_gauss_newton_step_computed_by_lstsq_and_autograd(checkpoint, law):
    """After one full window the module's step equals a damped Gauss-Newton step on the time-domain
    fit error computed independently: the label by torch.linalg.lstsq on the samples, the Jacobian by
    autograd, the sums over the samples."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(
        law=law, blocks_per_period=10, window_periods=1.0, rate=0.7, damping=1e-2, start=0.0, z_bound=10.0, trust=100.0
    )
    update = WindowedLatentUpdate(cfg, cgan, DT, OMEGA)
    z_true, z0 = torch.tensor([[0.6, -0.4]], dtype=torch.float64), torch.tensor([[0.1, 0.2]], dtype=torch.float64)
    x_coeffs = torch.tensor(
        [[[1.5, 0.15, 0.05], [0.1, 0.03, 0.9]]], dtype=torch.float64
    )  # the realized trajectory differs from x_d
    signals, _ = periodic(cgan, z_true, label=x_coeffs, x_coeffs=x_coeffs)
    assert update.block == BLOCK
    n_steps = BLOCK * cfg.window
    zs, _ = drive(update, signals, n_steps, z0)
    assert torch.equal(zs[:, n_steps - 2], z0)  # nothing moves before the window is full
    # the independent computation
    t = torch.arange(n_steps, dtype=torch.float64) * DT
    x, u, u_ff = signals(t[:, None], z0.expand(n_steps, -1))
    om = torch.tensor([OMEGA], dtype=torch.float64)
    phi = tfs_kernel(t, OMEGA, cgan.n_u)  # (T, K)
    if law == "realized":
        C_x = tfs_fit(t, x, OMEGA, 1)[None]  # (1, n, 3)
        target = u  # the applied u, fitted by Gen(z | C_x)
    else:
        C_x = pad_harmonics(C_XD, cgan.n_x)
        target = u - u_ff + (cgan.generate(z0, C_x, om)[0] @ phi.T).T.detach()  # FEL: u_fb around Gen(z0)

    def predicted(z):
        return (cgan.generate(z, C_x, om)[0] @ phi.T).T  # (T, n)

    J = torch.autograd.functional.jacobian(lambda z: predicted(z[None]), z0[0])  # (T, n, l_z)
    resid = target - predicted(z0).detach()
    H = torch.einsum("tnz,tny->zy", J, J) * DT
    g = torch.einsum("tnz,tn->z", J, resid) * DT
    dz = torch.linalg.solve(H + cfg.damping * H.diagonal().mean() * torch.eye(2, dtype=torch.float64), g)
    torch.testing.assert_close(zs[0, n_steps - 1], z0[0] + cfg.rate * dz, rtol=2e-3, atol=2e-4)


@pytest.mark.parametrize("law", ["realized", "fel", "composite"])
def test_fixed_point_is_the_latent_of_the_plants_steady_state_control(checkpoint, law):
    """With u = Phi^T Gen(z*) along x = x_d, both laws converge to z* (the wrong sign would leave it).
    FEL's residual holds the feedforward of the z's of the whole window (a delayed integrator), so it
    needs a step below ~1 / window; the realized law identifies z from (x, u) whatever z made them."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(
        law=law, blocks_per_period=10, window_periods=1.0, rate=0.05 if law == "fel" else 0.5, start=0.0
    )
    z_true = torch.tensor(
        [[0.2, -0.15], [-0.15, 0.1]], dtype=torch.float64
    )  # near z = 0: the tiny test CGAN is nearly flat in z, not globally invertible
    signals, _ = periodic(cgan, z_true)
    zs, state = drive(WindowedLatentUpdate(cfg, cgan, DT, OMEGA), signals, 3000, torch.zeros(2, 2, dtype=torch.float64))
    err0 = (z_true - 0).norm(dim=-1)
    assert ((zs[:, -1] - z_true).norm(dim=-1) < 0.02 * err0).all(), zs[:, -1]
    assert (state[keys.ADAPT_LAMBDA_MIN] > 0).all()  # the excitation matrix is positive definite


def test_advantage_law_descends_the_block_cost(checkpoint):
    """The dithered compatible-advantage law moves z towards the latent whose feedforward cancels the
    steady-state control (the block cost is |u_fb|, minimal at z*), from the dither alone."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(
        law="advantage",
        blocks_per_period=10,
        window_periods=4.0,
        horizon=1,
        rate=0.3,
        start=0.0,
        dither=0.1,
        cost_q=1e-9,
        cost_r=1.0,
    )
    z_true = torch.tensor([[0.8, -0.5]], dtype=torch.float64)
    signals, _ = periodic(cgan, z_true)

    def with_dither(t, z):  # the applied latent is z-hat + eps: the module's state carries eps
        return signals(t, z + with_dither.eps)

    with_dither.eps = torch.zeros(1, 2, dtype=torch.float64)
    update = WindowedLatentUpdate(cfg, cgan, DT, OMEGA)
    B = 1
    state = {k: torch.zeros(s.shape, dtype=torch.float64) for k, (s, _) in latent_state(cgan, B).items()}
    z = torch.zeros(1, 2, dtype=torch.float64)
    for k in range(8000):
        t = torch.full((B, 1), k * DT, dtype=torch.float64)
        with_dither.eps = state[("adapt", "dither")]
        x, u, u_ff = with_dither(t, z)
        out = update(
            t,
            x,
            x,
            u,
            u_ff,
            C_XD,
            torch.full((B, 1), OMEGA, dtype=torch.float64),
            torch.full((B, 1), k == 0),
            z,
            *(state[k_] for k_ in list(state)[1:]),
        )
        z = out[0]
        state = dict(zip(state, out))
    assert (z - z_true).norm() < 0.3 * z_true.norm(), z


def test_bad_config_is_refused():
    for kw, msg in [
        ({"law": "magic"}, "law must be one of"),
        ({"rate": 0.0}, "rate must be finite"),
        ({"blocks_per_period": 0}, "must be >= 1"),
        ({"law": "advantage", "horizon": 20, "window_periods": 2.0}, "horizon"),
        ({"start": float("nan")}, "start"),
        ({"window_periods": 0.01}, "window_periods"),
        ({"z_init": "best"}, "z_init"),
        ({"trust": 0.0}, "trust"),
        ({"memory_periods": math.inf}, "memory_periods"),
        ({"observation": "sample"}, "observation"),
    ]:
        with pytest.raises(ValueError, match=msg):
            LatentAdaptationConfig(**kw)


@pytest.mark.parametrize("law", ["realized", "composite"])
def test_two_plants_in_one_batch_adapt_as_each_alone(checkpoint, law):
    """The closed loop of two different plants in one batch gives each plant's z(t) and metrics as its own run."""
    gains = GainsConfig(
        cgan_checkpoint=str(checkpoint),
        direct=LatentAdaptationConfig(law=law, blocks_per_period=20, window_periods=0.5, start=0.5, rate=0.2),
    )
    cfg = simulation_env_config(
        "sim1",
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=40.0, seed=3, t_final=2.0),
        load_time=1.2,
    )
    log2, m2 = run_controller("direct", cfg, gains, MetricsConfig(rms_windows=[]), progress=False)
    z2 = log2.get(keys.LATENT_Z)
    assert not torch.equal(z2[0, -1], z2[1, -1]) and not torch.equal(
        z2[0, -1], z2[0, 0]
    )  # the plants adapt, differently
    from metarl.envs import TrackingEnv

    params = TrackingEnv(cfg).base_params
    for i in range(2):
        one = dataclasses.replace(
            cfg,
            batch_size=1,
            uncertainty_pct=0.0,
            params={name: float(params[i, j]) for j, name in enumerate(TrackingEnv(cfg).plant.param_names)},
        )
        log1, m1 = run_controller("direct", one, gains, MetricsConfig(rms_windows=[]), progress=False)
        torch.testing.assert_close(log1.get(keys.LATENT_Z)[0], z2[i], rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(
            m1["IAE"][0], m2["IAE"][i], rtol=1e-7, atol=1e-9
        )  # batched linear algebra rounds differently


def test_cgan_ideal_switches_to_the_loaded_plants_best_latent(checkpoint):
    """The cgan_ideal bound holds the best z until the payload and then a z that fits the loaded plant's
    steady-state control (computed from the plant's inverse dynamics) better than the unloaded best z."""
    from metarl.analysis.adaptation_metrics import true_coefficients
    from metarl.envs import TrackingEnv

    gains = GainsConfig(cgan_checkpoint=str(checkpoint))
    cfg = simulation_env_config(
        "sim1",
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=30.0, seed=2, t_final=0.4),
        load_time=0.2,
    )
    log, _ = run_controller("cgan_ideal", cfg, gains, MetricsConfig(rms_windows=[]), progress=False)
    z, t = log.get(keys.LATENT_Z), log.get(keys.TIME)[0, :, 0]
    before, after = z[:, (t > 0) & (t < 0.2 - 1e-9)], z[:, t >= 0.2 - 1e-9]
    assert (
        (before == before[:, :1]).all() and (after == after[:, :1]).all() and not torch.equal(before[:, 0], after[:, 0])
    )
    env = TrackingEnv(cfg)
    cgan, _ = load_cgan(checkpoint)
    target = true_coefficients(env, env.events.loaded(env.base_params), cgan.n_u)
    label = pad_harmonics(env.reference.coeffs, cgan.n_x).expand(2, -1, -1)
    om = torch.full((2,), env.reference.omega, dtype=torch.float64)
    err = {
        k: (cgan.generate(zz, label, om) - target).flatten(1).norm(dim=-1)
        for k, zz in (("before", before[:, 0]), ("after", after[:, 0]))
    }
    assert (err["after"] < err["before"]).all(), err


def test_line_search_takes_the_candidate_with_the_smallest_time_domain_fit_error(checkpoint):
    """With line_search the step is the one of z0 + 2^-j dz (and z0) whose Gen(z | C_x) fits the applied u
    best over the window, the fit error summed over the samples (independent of the module's projections)."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(
        law="realized",
        blocks_per_period=10,
        window_periods=1.0,
        rate=1.0,
        damping=1e-2,
        start=0.0,
        z_bound=10.0,
        line_search=4,
        trust=100.0,
    )
    z_true, z0 = torch.tensor([[1.4, -1.1]], dtype=torch.float64), torch.tensor([[-0.3, 0.5]], dtype=torch.float64)
    x_coeffs = torch.tensor([[[1.5, 0.15, 0.05], [0.1, 0.03, 0.9]]], dtype=torch.float64)
    signals, _ = periodic(cgan, z_true, label=x_coeffs, x_coeffs=x_coeffs)
    n_steps = BLOCK * cfg.window
    zs, _ = drive(WindowedLatentUpdate(cfg, cgan, DT, OMEGA), signals, n_steps, z0)
    plain, _ = drive(
        WindowedLatentUpdate(dataclasses.replace(cfg, line_search=0), cgan, DT, OMEGA), signals, n_steps, z0
    )
    dz = plain[0, n_steps - 1] - z0[0]  # the full damped Gauss-Newton step (rate 1; tested above)
    t = torch.arange(n_steps, dtype=torch.float64) * DT
    x, u, _ = signals(t[:, None], z0.expand(n_steps, -1))
    C_x, om, phi = (
        tfs_fit(t, x, OMEGA, 1)[None],
        torch.tensor([OMEGA], dtype=torch.float64),
        tfs_kernel(t, OMEGA, cgan.n_u),
    )
    cands = [z0[0]] + [z0[0] + 0.5**j * dz for j in range(cfg.line_search)]
    with torch.no_grad():
        errors = [float(((u - (cgan.generate(c[None], C_x, om)[0] @ phi.T).T) ** 2).sum() * DT) for c in cands]
    best = min(range(len(cands)), key=errors.__getitem__)
    assert sorted(errors)[0] < 0.99 * sorted(errors)[1]  # a clear winner
    torch.testing.assert_close(zs[0, n_steps - 1], cands[best], rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("observation", ["block", "window"])
def test_composite_step_equals_a_kalman_step_computed_by_hand(checkpoint, observation):
    """The composite law's first two updates against an extended Kalman step in covariance form on the samples
    observed (the block's, or the window's with its noise counted once per block it spans: R = blocks x I / dt;
    unit intensity otherwise, R = I / dt): the label by lstsq on the window's samples, the Jacobian by autograd, the
    gain K = P Y^T (Y P Y^T + R)^-1 (not the module's information form). The first update's prior is the
    information's steady state: P0^-1 = lambda / (1 - lambda) Y^T R^-1 Y; the second's is the first's posterior
    covariance inflated by 1 / lambda (the forgetting)."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(
        law="composite",
        observation=observation,
        blocks_per_period=10,
        window_periods=1.0,
        memory_periods=0.25,
        damping=1e-9,
        start=0.0,
        z_bound=10.0,
        trust=100.0,
    )
    update = WindowedLatentUpdate(cfg, cgan, DT, OMEGA)
    z_true, z0 = torch.tensor([[0.6, -0.4]], dtype=torch.float64), torch.tensor([[0.1, 0.2]], dtype=torch.float64)
    x_coeffs = torch.tensor([[[1.5, 0.15, 0.05], [0.1, 0.03, 0.9]]], dtype=torch.float64)
    signals, _ = periodic(cgan, z_true, label=x_coeffs, x_coeffs=x_coeffs)
    n1 = BLOCK * cfg.window  # the first update, at the end of the 10th block
    zs, state = drive(update, signals, n1 + BLOCK, z0)
    z1, z2 = zs[0, n1 - 1], zs[0, n1 + BLOCK - 1]
    assert torch.equal(zs[0, n1 - 2], z0[0]) and not torch.equal(z1, z0[0]) and torch.equal(zs[0, n1 + BLOCK - 2], z1)
    om = torch.tensor([OMEGA], dtype=torch.float64)
    lam = math.exp(-BLOCK * DT / (cfg.memory_periods * 2 * math.pi / OMEGA))

    def observed(window_start, block_start, z):
        """Y (samples n, l_z) and the residual of the samples observed at the update ending the block at block_start."""
        t_w = torch.arange(window_start, block_start + BLOCK, dtype=torch.float64) * DT
        x_w, _, _ = signals(t_w[:, None], z.expand(len(t_w), -1))
        C_x = tfs_fit(t_w, x_w, OMEGA, 1)[None]  # the realized label over the window, by lstsq on the samples
        t_o = t_w if observation == "window" else t_w[-BLOCK:]
        _, u_o, _ = signals(t_o[:, None], z.expand(len(t_o), -1))
        phi = tfs_kernel(t_o, OMEGA, cgan.n_u)

        def predicted(zz):
            return ((cgan.generate(zz[None], C_x, om)[0] @ phi.T).T).reshape(-1)  # (T n,)

        Y = torch.autograd.functional.jacobian(predicted, z)
        r = u_o.reshape(-1) - predicted(z).detach()
        R = torch.eye(len(r), dtype=torch.float64) / DT * (cfg.window if observation == "window" else 1)
        return Y, r, R

    def kalman(z, P, Y, r, R):
        K = P @ Y.T @ torch.linalg.inv(Y @ P @ Y.T + R)
        return z + K @ r, (torch.eye(len(z), dtype=torch.float64) - K @ Y) @ P

    Y1, r1, R1 = observed(0, n1 - BLOCK, z0[0])
    P0 = torch.linalg.inv(lam / (1 - lam) * Y1.T @ torch.linalg.solve(R1, Y1))
    z1_hand, P1 = kalman(z0[0], P0, Y1, r1, R1)
    torch.testing.assert_close(z1, z1_hand, rtol=2e-3, atol=2e-4)
    Y2, r2, R2 = observed(BLOCK, n1, z1)  # the next update, linearised at the module's z1
    z2_hand, P2 = kalman(z1, P1 / lam, Y2, r2, R2)
    torch.testing.assert_close(z2, z2_hand, rtol=2e-3, atol=2e-4)
    torch.testing.assert_close(state[keys.ADAPT_INFO][0], torch.linalg.inv(P2), rtol=1e-3, atol=1e-8)


def test_composite_converges_within_22_blocks_when_u_lies_in_the_generators_range(checkpoint):
    """On a synthetic plant whose u is Gen(z* | C_x) Phi, the composite law brings z within 2 % of z* in 22 updates
    (blocks): from the information's steady state each update takes 1 - lambda of the Gauss-Newton step, so a
    linear model's error contracts by lambda = exp(-block dt / memory) = 0.82 per block (0.82^22 = 1.2 %); both
    plants of the batch, from z = 0. Half as many updates are not enough (the rate is the forgetting's, not faster)."""
    cgan, _ = load_cgan(checkpoint)
    cfg = LatentAdaptationConfig(law="composite", blocks_per_period=10, window_periods=1.0, start=0.0)
    z_true = torch.tensor([[0.2, -0.15], [-0.15, 0.1]], dtype=torch.float64)
    signals, _ = periodic(cgan, z_true)
    n1 = BLOCK * cfg.window
    zs, state = drive(
        WindowedLatentUpdate(cfg, cgan, DT, OMEGA), signals, n1 + 21 * BLOCK, torch.zeros(2, 2, dtype=torch.float64)
    )
    err = (zs[:, -1] - z_true).norm(dim=-1) / z_true.norm(dim=-1)
    assert (err < 0.02).all(), (zs[:, -1], err)
    half = (zs[:, n1 + 10 * BLOCK - 1] - z_true).norm(dim=-1) / z_true.norm(dim=-1)
    assert (half > 0.05).all(), half
    assert torch.equal(state[keys.ADAPT_UPDATES][:, 0], torch.full((2,), 22.0, dtype=torch.float64))


def test_trust_region_bounds_every_step_and_counts_the_cut_ones(checkpoint):
    """With a trust radius far below the first step, every update moves z by exactly that radius towards z*
    and is counted in adapt/bound_hits; the box projection holds z inside |z_j| <= z_bound."""
    cgan, _ = load_cgan(checkpoint)
    z_true = torch.tensor([[0.6, -0.4]], dtype=torch.float64)
    signals, _ = periodic(cgan, z_true)
    cfg = LatentAdaptationConfig(law="composite", blocks_per_period=10, window_periods=1.0, start=0.0, trust=0.02)
    n1 = BLOCK * cfg.window
    zs, state = drive(
        WindowedLatentUpdate(cfg, cgan, DT, OMEGA), signals, n1 + 2 * BLOCK, torch.zeros(1, 2, dtype=torch.float64)
    )
    steps = torch.stack([zs[0, n1 - 1], zs[0, n1 + BLOCK - 1], zs[0, -1]]) - torch.cat(
        [torch.zeros(1, 2, dtype=torch.float64), zs[0, [n1 - 1, n1 + BLOCK - 1]]]
    )
    torch.testing.assert_close(steps.norm(dim=-1), torch.full((3,), 0.02, dtype=torch.float64))
    assert ((steps @ z_true[0]) > 0).all()  # towards z*
    assert state[keys.ADAPT_BOUND_HITS][0, 0] == 3 and state[keys.ADAPT_UPDATES][0, 0] == 3
    boxed = LatentAdaptationConfig(
        law="composite", blocks_per_period=10, window_periods=1.0, start=0.0, z_bound=0.1, trust=10.0
    )
    zs, state = drive(
        WindowedLatentUpdate(boxed, cgan, DT, OMEGA), signals, n1 + 2 * BLOCK, torch.zeros(1, 2, dtype=torch.float64)
    )
    assert zs.abs().max() <= 0.1 and state[keys.ADAPT_BOUND_HITS][0, 0] >= 1


def test_block_and_window_follow_the_references_period():
    """A block is T / blocks_per_period and the window window_periods x T whatever the period: the paper's 1 s reference
    at 1 ms gives the blocks of 100 control periods and the 20-block window, an 8 s reference blocks of 800."""
    cfg = LatentAdaptationConfig()
    assert cfg.block_steps(1.0, 1e-3) == 100 and cfg.window == 20
    assert cfg.block_steps(8.0, 1e-3) == 800 and cfg.block_steps(1.5, 2e-3) == 75
    cgan_free = LatentAdaptationConfig(blocks_per_period=4, window_periods=1.5)
    assert cgan_free.window == 6 and cgan_free.block_steps(2.0, 0.01) == 50


def test_settle_time_is_when_gen_z_stays_near_the_loaded_best(checkpoint):
    """latent_settle_time on a log whose z is far from the loaded best z until t_s and at it from then on (with one
    brief return to the far z before t_s): t_s - load_time; a z that never gets there: inf."""
    from tensordict import TensorDict

    from metarl.analysis.adaptation_metrics import LatentTargets, latent_settle_time
    from metarl.envs import TrackingEnv

    cgan, _ = load_cgan(checkpoint)
    cfg = simulation_env_config(
        "sim1",
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=30.0, seed=2, t_final=2.0),
        load_time=1.0,
    )
    targets = LatentTargets(TrackingEnv(cfg), cgan)
    z_best = targets.best[1][0]
    z_far = torch.full_like(z_best, 3.0)
    ratio = targets.error(z_far, 1.5) / targets.best_error(1.5)
    assert (ratio > 1.05).all(), ratio  # the far latent is measurably worse than the best
    factor = float((1 + ratio.min()) / 2)
    t = torch.arange(0, 2.0, 0.1, dtype=torch.float64)
    z = torch.where(
        (t < 1.4 - 1e-9)[None, :, None], z_far[:, None], z_best[:, None]
    ).clone()  # (B, T, l_z): settles at 1.4 s
    z[:, 12] = z_best  # at 1.2 s at the best for one entry, then away again: not yet settled
    z[1, :] = z_far[1]  # plant 1 never settles
    log = TensorDict({keys.TIME: t.expand(2, -1)[..., None].clone(), keys.LATENT_Z: z}, batch_size=[2, len(t)])
    settle = latent_settle_time(log, targets, factor)
    torch.testing.assert_close(settle[0], torch.tensor(0.4, dtype=torch.float64), rtol=0, atol=1e-9)
    assert settle[1] == math.inf


def test_a_latent_that_keeps_hitting_its_bound_is_reported(checkpoint, caplog):
    """With a trust radius no step fits in, every update is cut: bound_hit_frac is 1 for each plant and the run's log
    names the plants; with bounds no step reaches on the same run, none is cut and no plant is named."""
    import logging

    cfg = simulation_env_config(
        "sim1",
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=40.0, seed=3, t_final=2.0),
        load_time=1.2,
    )
    tight = GainsConfig(
        cgan_checkpoint=str(checkpoint),
        direct=LatentAdaptationConfig(
            law="realized", blocks_per_period=20, window_periods=0.5, start=0.5, rate=0.5, trust=1e-9
        ),
    )
    with caplog.at_level(logging.WARNING, logger="metarl.loop.experiment"):
        _, values = run_controller("direct", cfg, tight, MetricsConfig(rms_windows=[]), progress=False, tag="t")
    assert torch.equal(values["bound_hit_frac"], torch.ones(2, dtype=torch.float64))
    assert "t_direct: the latent's updates hit the trust region or the box on plant(s) [0, 1]" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="metarl.loop.experiment"):
        _, values = run_controller(
            "direct",
            cfg,
            dataclasses.replace(tight, direct=dataclasses.replace(tight.direct, trust=1e9, z_bound=1e9)),
            MetricsConfig(rms_windows=[]),
            progress=False,
            tag="t",
        )
    assert (
        torch.equal(values["bound_hit_frac"], torch.zeros(2, dtype=torch.float64))
        and "hit the trust region" not in caplog.text
    )


def test_covariance_resetting_speeds_the_composite_law_after_a_change_and_is_silent_otherwise(checkpoint):
    """A synthetic plant whose steady-state control switches from Gen(z_a) to Gen(z_b) after 3 s: with reset_ratio the
    composite law (a long memory: 2 periods) is nearer z_b 3 s after the switch than without (by a quarter at least); on
    the plant that does not switch, resetting never fires and z(t) is the same as without it."""
    cgan, _ = load_cgan(checkpoint)
    z_a, z_b = torch.tensor([[0.1, -0.1]], dtype=torch.float64), torch.tensor([[0.3, 0.2]], dtype=torch.float64)
    before, _ = periodic(cgan, z_a)
    after, _ = periodic(cgan, z_b)

    def switching(t, z):
        xa, ua, fa = before(t, z)
        _, ub, _ = after(t, z)
        return xa, torch.where(t >= 3.0, ub, ua), fa

    base = LatentAdaptationConfig(
        law="composite", blocks_per_period=10, window_periods=1.0, start=0.0, memory_periods=2.0
    )
    err = {}
    for ratio in (math.inf, 2.0):
        zs, _ = drive(
            WindowedLatentUpdate(dataclasses.replace(base, reset_ratio=ratio), cgan, DT, OMEGA),
            switching,
            600,
            torch.zeros(1, 2, dtype=torch.float64),
        )
        err[ratio] = float((zs[0, -1] - z_b[0]).norm())  # 3 s after the switch
    assert err[2.0] < 0.75 * err[math.inf], err
    steady = {}
    for ratio in (math.inf, 2.0):
        cfg = dataclasses.replace(base, reset_ratio=ratio)
        steady[ratio], _ = drive(
            WindowedLatentUpdate(cfg, cgan, DT, OMEGA), before, 600, torch.zeros(1, 2, dtype=torch.float64)
        )
    torch.testing.assert_close(steady[2.0], steady[math.inf], rtol=0, atol=0)
