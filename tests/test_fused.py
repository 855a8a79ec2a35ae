"""The fused (compiled) closed loop of the direct controller against the TorchRL module chain."""

import dataclasses

import pytest
import torch
from generator_forms import with_fused_generator

from metarl.envs import SimulationDiverged, TrackingEnv, TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.envs.faults import FaultConfig
from metarl.envs.friction import FrictionConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.fused import FusedFeedforwardLoop, resolve_engine
from metarl.loop.rollout import run_closed_loop
from metarl.modules.meta_rl import CriticUpdate, DirectPaperConfig


def gains(path, **direct):
    return GainsConfig(
        cgan_checkpoint=str(path), direct_paper=DirectPaperConfig(record_every=5, monitor_every=3, **direct)
    )


def env_config(batch=2, steps=400, **kw):
    return TrackingEnvConfig(
        backend="torch", batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0, seed=3, **kw
    )


def assert_logs_equal(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.shape == y.shape, key
        # lambda_min(Pi) is ~1e-8 of lambda_max (up to ~1e3: p points of features in [-1, 1]): its rounding, n eps
        # lambda_max
        atol = 1e-12 if key == ("critic", "lambda_min") else 1e-9
        torch.testing.assert_close(y, x, rtol=1e-9, atol=atol, msg=lambda m: f"{key}: {m}")


def torch_chain(name, env, g):
    """The module chain of torch modules with the fused loop's generator (tests/generator_forms.py)."""
    loop, policy = make_closed_loop(name, env, g)
    return loop, with_fused_generator(policy)


CASES = {
    "payload step, residual replay": (dict(events=EventsConfig(load_time=0.2)), {}),
    "disturbance, 2 substeps, tanh friction, semi replay, bounded z": (
        dict(events=EventsConfig(disturbance=True), substeps=2, friction=FrictionConfig(law="tanh")),
        dict(replay_gradient="semi", z_bound=0.05),
    ),
    "stribeck friction, gradient law, no replay": (
        dict(friction=FrictionConfig(law="stribeck")),
        dict(z_law="gradient", replay_size=0),
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fused_loop_equals_the_module_chain(checkpoint, case):
    env_kw, direct = CASES[case]
    cfg, g = env_config(**env_kw), gains(checkpoint, **direct)
    chain = run_closed_loop(*torch_chain("direct_paper", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert chain.shape == fused.shape == (2, 134)
    assert float(fused.get(("latent", "z")).abs().max()) > 0  # z adapted
    if direct.get("replay_size", 50):
        assert float(fused.get(("critic", "lambda_min")).abs().max()) > 0  # the monitor ran
    assert_logs_equal(chain, fused)


def test_fused_loop_equals_the_module_chain_at_a_large_batch(checkpoint):
    # 130 plants: the module chain of torch modules against the compiled loop, at a batch where both refresh the
    # generator with torch's GEMMs (GENERATOR_BELOW)
    from metarl.loop.fused.generator import GENERATOR_BELOW

    cfg, g = env_config(batch=130, steps=150, events=EventsConfig(load_time=0.08)), gains(checkpoint, replay_size=4)
    assert cfg.batch_size >= GENERATOR_BELOW
    chain = run_closed_loop(
        *make_closed_loop("direct_paper", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64
    )
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert float(fused.get(("latent", "z")).abs().max()) > 0
    assert_logs_equal(chain, fused)


@pytest.mark.parametrize("batch", [2, 130])
def test_fused_rise_equals_the_module_chain(batch):
    cfg = env_config(batch=batch, steps=300, events=EventsConfig(load_time=0.1), friction=FrictionConfig(law="tanh"))
    chain = run_closed_loop(
        *make_closed_loop("rise", TrackingEnv(cfg), GainsConfig()), progress=False, log_every=3, chunk=64
    )
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), GainsConfig(), "rise").run(progress=False, log_every=3, chunk=64)
    assert float((fused["x"] - fused[("ref", "x")]).abs().max()) > 1e-3  # a transient to follow
    assert_logs_equal(chain, fused)


@pytest.mark.parametrize("name,batch", [("cgan_z0", 2), ("cgan_nominal", 2), ("cgan_z0", 40)])
def test_fused_fixed_latent_equals_the_module_chain(checkpoint, name, batch):
    cfg, g = env_config(batch=batch, steps=300, events=EventsConfig(load_time=0.1, disturbance=True)), gains(checkpoint)
    chain = run_closed_loop(*make_closed_loop(name, TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), g, name).run(progress=False, log_every=3, chunk=64)
    assert float(fused.get(("ff", "u")).abs().max()) > 1.0  # a feedforward
    assert_logs_equal(chain, fused)


@pytest.mark.parametrize("name,batch", [("baseline", 2), ("oracle", 2), ("oracle_nod", 2), ("baseline", 130)])
def test_fused_baseline_and_oracle_equal_the_module_chain(name, batch):
    """The RISE-NN baseline (its weights' law and adaptive beta in the kernel) and the oracle (the chunk's inverse
    dynamics in torch, the payload's parameters from the step after the plant's, the disturbance) against the chain."""
    cfg = env_config(
        batch=batch,
        steps=300,
        events=EventsConfig(load_time=0.1, disturbance=True),
        friction=FrictionConfig(law="tanh"),
    )
    g = GainsConfig()
    chain = run_closed_loop(*make_closed_loop(name, TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), g, name).run(progress=False, log_every=3, chunk=64)
    assert float(fused.get(("ff", "u")).abs().max()) > 1.0
    if name == "baseline":
        beta = fused.get(("reg", "beta"))
        assert float(beta[:, -1].min()) > float(beta[:, 0].max())  # beta-hat grew
    assert_logs_equal(chain, fused)


def test_packed_mlp_is_the_torch_mlp_to_float32_rounding():
    import numpy as np

    from metarl.loop.fused.generator_kernel import generator_with_tangents
    from metarl.loop.fused.indirect_loop import pack_mlp
    from metarl.modules.cgan import mlp

    torch.manual_seed(0)
    net = mlp(15, 2, 64, 2)
    x = torch.randn(9, 15)
    out, _ = generator_with_tangents(x.numpy(), 0, pack_mlp(net))
    np.testing.assert_allclose(out, net(x).detach().double().numpy(), rtol=0, atol=1e-6 * float(net(x).abs().max()))
    with pytest.raises(ValueError, match="Linear, LeakyReLU"):
        pack_mlp(torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Tanh(), torch.nn.Linear(3, 1)))


@pytest.mark.parametrize("batch", [2, 40])
def test_fused_indirect_equals_the_module_chain(checkpoint, batch):
    """The EKF, psi_w, the held generator and RISE compiled in one loop against the module chain (its EKF the torch
    module's, F by forward differences where the kernel takes the plant's analytic Jacobian; its generator the fused
    loop's below GENERATOR_BELOW plants, torch's above): equal to the float32 rounding of psi_w's MLP and (at 40 plants)
    of the generator, whose torch GEMMs sum in another order than the kernel's per-plant passes
    (tests/test_direct.py)."""
    from metarl.loop.fused import FusedIndirectLoop

    cfg, g = env_config(batch=batch, steps=300, events=EventsConfig(load_time=0.1, disturbance=True)), gains(checkpoint)
    loop, policy = make_closed_loop("indirect", TrackingEnv(cfg), g)
    chain = run_closed_loop(loop, with_fused_generator(policy), progress=False, log_every=3, chunk=64)
    fused = FusedIndirectLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    theta = fused.get(("ekf", "theta"))
    assert float((theta[:, -1] - theta[:, 0]).abs().max()) > 1e-2  # the EKF moved its estimate
    assert_close_to_float32_rounding(chain, fused)


def assert_close_to_float32_rounding(chain, fused):
    """Every logged quantity of the two within 2e-5 of its scale (the indirect loop's float32 MLPs summed in other
    orders)."""
    assert set(chain.keys(True, True)) == set(fused.keys(True, True))
    for key in chain.keys(True, True):
        x, y = chain.get(key), fused.get(key)
        torch.testing.assert_close(y, x, rtol=0, atol=2e-5 * float(x.abs().max()) + 1e-12, msg=lambda m: f"{key}: {m}")


def batch_and_each_alone(loop, cfg, g):
    """(plant i, its log in the batch's run, its log run alone) of ``loop`` (a fused loop class) on each plant of
    ``cfg``."""
    both = loop(TrackingEnv(cfg), g).run(progress=False)
    params = TrackingEnv(cfg).base_params
    for i in range(cfg.batch_size):
        env = TrackingEnv(dataclasses.replace(cfg, batch_size=1))
        env.set_params(params[i : i + 1])
        yield i, both, loop(env, g).run(progress=False)


def test_fused_indirect_plants_as_each_alone(checkpoint):
    from metarl.loop.fused import FusedIndirectLoop

    cfg, g = env_config(batch=2, steps=200, events=EventsConfig(load_time=0.1)), gains(checkpoint)
    for i, both, alone in batch_and_each_alone(FusedIndirectLoop, cfg, g):
        for key in (("latent", "z"), "action", "x", ("ekf", "theta")):
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=0, atol=0)


def instruments_env(batch, quantum=1e-4, **kw):
    """Every env feature between the controller and the plant at once: a reference per plant, encoder noise and
    quantisation with the filtered-difference velocity, a torque limit and one period of input delay."""
    from metarl.envs.reference import ReferenceConfig
    from metarl.envs.sensing import ActuatorConfig, SensorConfig

    refs = [
        ReferenceConfig(offset=[0.7 + 0.05 * i, -0.1 * i], cos=[[0.8 - 0.1 * i], [0.5]], sin=[[0.1 * i], [-0.2]])
        for i in range(batch)
    ]
    return env_config(
        batch=batch,
        steps=300,
        plant_references=refs,
        events=EventsConfig(load_time=0.1, disturbance=True),
        sensor=SensorConfig(noise_std=2e-4, quantum=quantum, velocity="filtered_difference", cutoff=200.0, seed=5),
        actuator=ActuatorConfig(torque_limit=[60.0, 25.0], delay_steps=1),
        **kw,
    )


@pytest.mark.parametrize(
    "name,batch",
    [("rise", 2), ("cgan_z0", 2), ("direct_paper", 2), ("direct_paper", 40), ("baseline", 2), ("oracle", 2)],
)
def test_fused_loop_with_sensor_actuator_and_a_reference_per_plant_equals_the_chain(checkpoint, name, batch):
    cfg, g = instruments_env(batch), gains(checkpoint)
    build = torch_chain if batch < 32 else make_closed_loop
    chain = run_closed_loop(*build(name, TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedFeedforwardLoop(TrackingEnv(cfg), g, name).run(progress=False, log_every=3, chunk=64)
    assert float(fused["action"].abs().max()) > 25.0  # the command passes the limit: the saturation acts
    measured, true = fused["x"], fused[("plant", "x")]
    assert 0 < float((measured - true).abs().max()) < 2e-3  # the controller sees the noisy, quantised positions
    assert float((fused[("ref", "x")][0] - fused[("ref", "x")][1]).abs().max()) > 0.01  # each plant its own reference
    assert_logs_equal(chain, fused)


def test_fused_indirect_with_sensor_actuator_and_a_reference_per_plant_equals_the_chain(checkpoint):
    from metarl.loop.fused import FusedIndirectLoop

    cfg, g = (
        instruments_env(2, quantum=0.0),
        gains(checkpoint),
    )  # no rounding: psi_w's float32 differences would flip a quantum
    loop, policy = make_closed_loop("indirect", TrackingEnv(cfg), g)
    chain = run_closed_loop(loop, with_fused_generator(policy), progress=False, log_every=3, chunk=64)
    fused = FusedIndirectLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert ("plant", "x") in fused.keys(True, True)
    assert_close_to_float32_rounding(chain, fused)


def test_fused_plants_adapt_as_each_alone(checkpoint):
    cfg, g = env_config(batch=2, steps=300, events=EventsConfig(load_time=0.1)), gains(checkpoint)
    for i, both, alone in batch_and_each_alone(FusedFeedforwardLoop, cfg, g):
        for key in (("latent", "z"), "action", "x", ("critic", "td_error")):
            # equal to the bit: below GENERATOR_BELOW plants each plant's refresh is its own compiled pass, in the
            # kernel
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=0, atol=0)
        assert float((both["x"][1 - i] - alone["x"][0]).abs().max()) > 1e-3  # and the plants do differ


def test_fused_metrics_match_the_chain_through_run_controller(checkpoint):
    from metarl.analysis.metrics import MetricsConfig
    from metarl.loop.experiment import run_controller

    cfg, g = env_config(steps=300, events=EventsConfig(load_time=0.1)), gains(checkpoint)
    _, chain = run_controller("direct_paper", cfg, g, MetricsConfig(), progress=False, engine="modules")
    _, fused = run_controller("direct_paper", cfg, g, MetricsConfig(), progress=False, engine="auto")
    assert set(chain) == set(fused)
    for m in chain:
        torch.testing.assert_close(
            fused[m], chain[m], rtol=1e-6, atol=1e-9
        )  # the generator's two forms: float32 rounding


@pytest.mark.parametrize("batch", [1, 2])
def test_fused_replay_history_equals_the_module_chains(checkpoint, batch):
    """What direct_paper's replay was offered and held (ReplayHistory), kept by the module chain's buffer and read from
    the fused kernel's slots: the FIFO turns several times (p = 4 points of every 5th step over 400 steps), the
    monitor every 3rd point, a payload step on the way."""
    from metarl.data.replay import ReplayHistory

    cfg, g = env_config(batch=batch, events=EventsConfig(load_time=0.2)), gains(checkpoint, replay_size=4)
    chain_loop, policy = torch_chain("direct_paper", TrackingEnv(cfg), g)
    critic = next(m for m in policy.modules() if isinstance(m, CriticUpdate))
    critic.replay.history = ReplayHistory()
    run_closed_loop(chain_loop, policy, progress=False, chunk=64)
    fused = ReplayHistory()
    FusedFeedforwardLoop(TrackingEnv(cfg), g).run(progress=False, chunk=64, replay_history=fused)
    a, b = critic.replay.history.as_dict(), fused.as_dict()
    assert set(a) == set(b) and a["offered/t"].shape == (80, batch) and a["monitor/held_t"].shape == (27, 4, batch)
    assert (
        bool(torch.isnan(a["monitor/held_t"][0, 1:]).all()) and float(a["monitor/count"][-1, 0]) == 4
    )  # filling, then full
    for key in a:
        atol = 1e-12 if key == "monitor/lambda_min" else 1e-9  # as assert_logs_equal
        torch.testing.assert_close(b[key], a[key], rtol=1e-9, atol=atol, equal_nan=True, msg=lambda m: f"{key}: {m}")


def test_fused_divergence_names_the_same_time_and_keeps_the_log(checkpoint, tmp_path):
    cfg, g = env_config(steps=2000, max_velocity=4.0), gains(checkpoint)
    errors = []
    for run in (
        lambda env: run_closed_loop(*torch_chain("direct_paper", env, g), progress=False),
        lambda env: FusedFeedforwardLoop(env, g).run(progress=False, partial_log_path=tmp_path / "partial.pt"),
    ):
        with pytest.raises(SimulationDiverged) as info:
            run(TrackingEnv(cfg))
        errors.append(info.value)
    chain, fused = errors
    assert (
        fused.t == chain.t and str(fused).split("; state")[0] == str(chain).split("; state")[0]
    )  # the time, the cause, the plants
    assert str(fused).startswith("simulation diverged at t = ")
    assert fused.log.shape == chain.log.shape and fused.log.shape[1] == round(fused.t / 1e-3)
    assert_logs_equal(chain.log, fused.log)
    saved = torch.load(tmp_path / "partial.pt", weights_only=True)
    torch.testing.assert_close(saved["x"], fused.log.get("x"))


def test_engine_choice_and_unsupported_loops(checkpoint, caplog):
    import logging

    g = gains(checkpoint)
    torch_env, mujoco_env = TrackingEnv(env_config()), TrackingEnv(dataclasses.replace(env_config(), backend="mujoco"))
    assert resolve_engine("auto", "direct_paper", torch_env, g) == "fused"
    assert (
        resolve_engine("auto", "direct_paper", TrackingEnv(dataclasses.replace(env_config(), backend="compiled")), g)
        == "fused"
    )  # the same model
    with caplog.at_level(logging.INFO, logger="metarl.loop.fused.engine"):
        assert resolve_engine("auto", "direct_paper", mujoco_env, g) == "modules"  # the module chain
    assert (
        "engine auto -> modules (it needs the analytic model" in caplog.text
    )  # the choice and its reason in the run's log
    assert resolve_engine("auto", "baseline", torch_env, g) == "fused"
    assert (
        resolve_engine("auto", "direct", torch_env, g) == "fused"
    )  # the windowed latent law: its blocks fused (FusedLatentLoop)
    many = TrackingEnv(dataclasses.replace(env_config(), batch_size=130))
    assert (
        resolve_engine("auto", "direct", many, g) == "fused"
        and resolve_engine("auto", "direct_paper", many, g) == "fused"
    )
    assert resolve_engine("modules", "direct_paper", torch_env, g) == "modules"
    for gone in ("jit", "compiled"):
        with pytest.raises(ValueError, match="unknown engine"):
            resolve_engine(gone, "direct_paper", torch_env, g)
    with pytest.raises(ValueError, match="backend torch or compiled"):
        resolve_engine("fused", "direct_paper", mujoco_env, g)
    with pytest.raises(ValueError, match="runs the controllers .* only \\(got 'advantage'\\)"):
        resolve_engine("fused", "advantage", torch_env, g)
    with pytest.raises(ValueError, match="a fused loop of its own"):
        FusedFeedforwardLoop(torch_env, g, "direct")
    assert (
        resolve_engine("auto", "indirect", torch_env, g) == "fused"
        and resolve_engine("auto", "cgan_z0", torch_env, g) == "fused"
    )
    assert resolve_engine("auto", "indirect", mujoco_env, g) == "modules"
    faulty = TrackingEnv(dataclasses.replace(env_config(), fault=FaultConfig(kind="actuator", time=0.1)))
    with pytest.raises(ValueError, match="injected faults"):
        FusedFeedforwardLoop(faulty, g)


def test_fast_tanh_is_libm_tanh_to_rounding():
    import math

    import numpy as np

    from metarl.loop.fused.law_kernels import fast_tanh

    x = np.concatenate(
        [
            np.linspace(-30, 30, 20001),
            np.geomspace(1e-300, 1.0, 2000),
            -np.geomspace(1e-300, 1.0, 2000),
            [0.0, np.inf, -np.inf],
        ]
    )
    ours = np.array([fast_tanh(v) for v in x])
    exact = np.array([math.tanh(v) for v in x])
    assert np.abs(ours - exact).max() <= 4e-16  # absolute: two units in the last place of |tanh| ~ 1
    assert np.isnan(fast_tanh(np.nan))


def test_smallest_eigenvalue_against_lapack():
    import numpy as np

    from metarl.loop.fused.feedforward_kernel import sym_lambda_min

    rng, n = np.random.default_rng(0), 32
    d, e = np.empty(n), np.empty(n)
    for trial in range(200):
        kind = trial % 5
        if kind == 0:  # indefinite
            A = rng.standard_normal((n, n))
            A = A + A.T
        elif kind == 1:  # a Gram matrix of slowly varying tanh features: lambda_min ~ 1e-9 of lambda_max
            X = np.tanh(rng.standard_normal(n) + 0.01 * rng.standard_normal((50, n)))
            A = X.T @ X
        elif kind == 2:  # rank 10 < n: lambda_min = 0
            X = np.tanh(rng.standard_normal((10, n)))
            A = X.T @ X
        elif kind == 3:
            A = np.diag(rng.standard_normal(n))
        else:  # graded
            X = np.tanh(rng.standard_normal(n)) + 1e-5 * rng.standard_normal((50, n)) * np.geomspace(1, 1e-3, n)
            A = X.T @ X
        exact = np.linalg.eigvalsh(A)
        ours = sym_lambda_min(A, d, e)
        assert abs(ours - exact[0]) <= n * 2.2e-16 * np.abs(exact).max(), (kind, ours, exact[0])
    assert sym_lambda_min(np.zeros((n, n)), d, e) == 0.0
    assert sym_lambda_min(np.array([[3.0]]), d, e) == 3.0


def latent_gains(path, law="realized"):
    """The windowed latent law on a one-period window from 1 s: updates within a short run (the paper's 2 s start and
    2-period window need 4 s)."""
    from metarl.modules.latent_window import LatentAdaptationConfig

    return dataclasses.replace(
        gains(path), direct=LatentAdaptationConfig(law=law, start=1.0, window_periods=1.0), generator_refresh=7
    )


@pytest.mark.parametrize(
    "law,batch", [("realized", 2), ("fel", 2), ("advantage", 2), ("composite", 2), ("realized", 40)]
)
def test_fused_latent_loop_equals_the_module_chain(checkpoint, law, batch):
    """direct (the windowed latent law): the blocks' steps in the kernel, each block's update by the module's
    close_block on sums of the kernel's log, the refreshes where z changed; a refresh period (7) that does not divide
    the block (100), so the first-order hold between a change and the next refresh is exercised."""
    from metarl.loop.fused import FusedLatentLoop

    cfg = env_config(batch=batch, steps=1500, events=EventsConfig(load_time=1.2, disturbance=True))
    g = latent_gains(checkpoint, law)
    build = torch_chain if batch < 32 else make_closed_loop
    chain = run_closed_loop(*build("direct", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedLatentLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    updates = fused.get(("adapt", "updates"))[:, -1, 0]
    assert float(updates.min()) >= 4  # z stepped at the blocks from 1 s
    assert float(fused.get(("latent", "z")).abs().max()) > 1e-3
    assert_logs_equal(chain, fused)


def test_fused_latent_loop_with_sensor_actuator_and_a_reference_per_plant_equals_the_chain(checkpoint):
    from metarl.loop.fused import FusedLatentLoop

    cfg = dataclasses.replace(instruments_env(2), t_final=1.4)
    g = latent_gains(checkpoint)
    chain = run_closed_loop(*torch_chain("direct", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedLatentLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert float(fused.get(("adapt", "updates"))[:, -1].min()) >= 3 and ("plant", "x") in fused.keys(True, True)
    assert_logs_equal(chain, fused)


def test_fused_latent_plants_adapt_as_each_alone(checkpoint):
    from metarl.loop.fused import FusedLatentLoop

    cfg, g = env_config(batch=2, steps=1300), latent_gains(checkpoint)
    for i, both, alone in batch_and_each_alone(FusedLatentLoop, cfg, g):
        for key in (("latent", "z"), "action", "x", ("adapt", "residual")):
            # to rounding: the block updates' batched solves and contractions (torch) sum a batch of 2 and of 1 in
            # other orders
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=1e-12, atol=1e-14)
        assert (
            float((both[("latent", "z")][1 - i] - alone[("latent", "z")][0]).abs().max()) > 1e-6
        )  # and the plants adapt differently
