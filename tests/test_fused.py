"""The fused (compiled) closed loop of the direct controller against the TorchRL module chain."""

import dataclasses

import pytest
import torch

from metarl.envs import SimulationDiverged, TrackingEnv, TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.envs.faults import FaultConfig
from metarl.envs.friction import FrictionConfig
from metarl.loop.controllers import ControllersConfig, make_closed_loop
from metarl.loop.fused import COMPILED_BELOW, FusedDirectLoop, compile_generator, resolve_engine
from metarl.loop.rollout import run_closed_loop
from metarl.modules.meta_rl import DirectConfig


def gains(path, **direct):
    return ControllersConfig(cgan_checkpoint=str(path), direct_paper=DirectConfig(record_every=5, monitor_every=3, **direct))


def env_config(batch=2, steps=400, **kw):
    return TrackingEnvConfig(backend="torch", batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0, seed=3, **kw)


def assert_logs_equal(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.shape == y.shape, key
        # lambda_min(Pi) is ~1e-8 of lambda_max: its rounding is relative to lambda_max
        atol = 1e-13 if key == ("critic", "lambda_min") else 1e-9
        torch.testing.assert_close(y, x, rtol=1e-9, atol=atol, msg=lambda m: f"{key}: {m}")


def torch_chain(name, env, g):
    """The module chain of torch modules, its generator compiled as the fused loop's is for a few plants
    (the generator's two forms agree to float32 rounding only: tests/test_direct.py), so that the laws and
    the plant meet their compiled forms to float64 rounding."""
    loop, policy = make_closed_loop(name, env, g)
    return loop, compile_generator(policy)


CASES = {
    "payload step, residual replay": (dict(events=EventsConfig(load_time=0.2)), {}),
    "disturbance, 2 substeps, tanh friction, semi replay, bounded z": (
        dict(events=EventsConfig(disturbance=True), substeps=2, friction=FrictionConfig(law="tanh")), dict(replay_gradient="semi", z_bound=0.05)),
    "stribeck friction, gradient law, no replay": (dict(friction=FrictionConfig(law="stribeck")), dict(z_law="gradient", replay_size=0)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fused_loop_equals_the_module_chain(checkpoint, case):
    env_kw, direct = CASES[case]
    cfg, g = env_config(**env_kw), gains(checkpoint, **direct)
    chain = run_closed_loop(*torch_chain("direct_paper", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedDirectLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert chain.shape == fused.shape == (2, 134)
    assert float(fused.get(("latent", "z")).abs().max()) > 0  # z adapted
    if direct.get("replay_size", 50):
        assert float(fused.get(("critic", "lambda_min")).abs().max()) > 0  # the monitor ran
    assert_logs_equal(chain, fused)


def test_fused_loop_equals_the_module_chain_at_a_large_batch(checkpoint):
    # 130 plants: the module chain of torch modules against the compiled loop, at a batch where the auto
    # engine would not compile the chain's laws either
    cfg, g = env_config(batch=130, steps=150, events=EventsConfig(load_time=0.08)), gains(checkpoint, replay_size=4)
    assert cfg.batch_size >= COMPILED_BELOW
    chain = run_closed_loop(*make_closed_loop("direct_paper", TrackingEnv(cfg), g), progress=False, log_every=3, chunk=64)
    fused = FusedDirectLoop(TrackingEnv(cfg), g).run(progress=False, log_every=3, chunk=64)
    assert float(fused.get(("latent", "z")).abs().max()) > 0
    assert_logs_equal(chain, fused)


@pytest.mark.parametrize("batch", [2, 130])
def test_fused_rise_equals_the_module_chain(batch):
    cfg = env_config(batch=batch, steps=300, events=EventsConfig(load_time=0.1), friction=FrictionConfig(law="tanh"))
    chain = run_closed_loop(*make_closed_loop("rise", TrackingEnv(cfg), ControllersConfig()), progress=False, log_every=3, chunk=64)
    fused = FusedDirectLoop(TrackingEnv(cfg), ControllersConfig(), "rise").run(progress=False, log_every=3, chunk=64)
    assert float((fused["x"] - fused[("ref", "x")]).abs().max()) > 1e-3  # a transient to follow
    assert_logs_equal(chain, fused)


def test_fused_plants_adapt_as_each_alone(checkpoint):
    cfg, g = env_config(batch=2, steps=300, events=EventsConfig(load_time=0.1)), gains(checkpoint)
    both = FusedDirectLoop(TrackingEnv(cfg), g).run(progress=False)
    params = TrackingEnv(cfg).base_params
    for i in range(2):
        env = TrackingEnv(dataclasses.replace(cfg, batch_size=1))
        env.set_params(params[i : i + 1])
        alone = FusedDirectLoop(env, g).run(progress=False)
        for key in (("latent", "z"), "action", "x", ("critic", "td_error")):
            # equal to the bit: below GENERATOR_BELOW plants each plant's refresh is its own compiled pass, in the kernel
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=0, atol=0)
        assert float((both["x"][1 - i] - alone["x"][0]).abs().max()) > 1e-3  # and the plants do differ


def test_fused_metrics_match_the_chain_through_run_controller(checkpoint):
    from metarl.loop.experiment import run_controller
    from metarl.analysis.metrics import MetricsConfig

    cfg, g = env_config(steps=300, events=EventsConfig(load_time=0.1)), gains(checkpoint)
    _, chain = run_controller("direct_paper", cfg, g, MetricsConfig(), progress=False, engine="compiled")  # the chain, as auto runs it unfused
    _, fused = run_controller("direct_paper", cfg, g, MetricsConfig(), progress=False, engine="auto")
    assert set(chain) == set(fused)
    for m in chain:
        torch.testing.assert_close(fused[m], chain[m], rtol=1e-9, atol=1e-12)


def test_fused_divergence_names_the_same_time_and_keeps_the_log(checkpoint, tmp_path):
    cfg, g = env_config(steps=2000, max_velocity=4.0), gains(checkpoint)
    errors = []
    for run in (lambda env: run_closed_loop(*torch_chain("direct_paper", env, g), progress=False),
                lambda env: FusedDirectLoop(env, g).run(progress=False, partial_log_path=tmp_path / "partial.pt")):
        with pytest.raises(SimulationDiverged) as info:
            run(TrackingEnv(cfg))
        errors.append(info.value)
    chain, fused = errors
    assert fused.t == chain.t and str(fused).split("; state")[0] == str(chain).split("; state")[0]  # the time, the cause, the plants
    assert str(fused).startswith("simulation diverged at t = ")
    assert fused.log.shape == chain.log.shape and fused.log.shape[1] == round(fused.t / 1e-3)
    assert_logs_equal(chain.log, fused.log)
    saved = torch.load(tmp_path / "partial.pt", weights_only=True)
    torch.testing.assert_close(saved["x"], fused.log.get("x"))


def test_engine_choice_and_unsupported_loops(checkpoint):
    g = gains(checkpoint)
    torch_env, mujoco_env = TrackingEnv(env_config()), TrackingEnv(dataclasses.replace(env_config(), backend="mujoco"))
    assert resolve_engine("auto", "direct_paper", torch_env, g) == "fused"
    assert resolve_engine("auto", "direct_paper", TrackingEnv(dataclasses.replace(env_config(), backend="compiled")), g) == "fused"  # the same model
    assert resolve_engine("auto", "direct_paper", mujoco_env, g) == "compiled"  # the module chain, its laws compiled for a few plants
    assert resolve_engine("auto", "baseline", torch_env, g) == "compiled"
    assert resolve_engine("auto", "direct", torch_env, g) == "compiled"  # the windowed latent law runs in the module chain only
    assert resolve_engine("auto", "direct_paper", torch_env, g, replay_history=True) == "compiled"
    many = TrackingEnv(dataclasses.replace(env_config(), batch_size=COMPILED_BELOW))
    assert resolve_engine("auto", "baseline", many, g) == "compiled"  # each law where its compiled form wins at this size:
    from metarl.loop.controllers import make_closed_loop as build
    from metarl.loop.fused import compile_laws
    from metarl.loop.fused.compiled import CompiledEKF
    from metarl.modules.ekf import EKFIdentifier

    def laws(policy):
        return {type(m.module).__name__ for m in policy.modules() if hasattr(m, "in_keys") and hasattr(m, "module")}

    _, indirect = build("indirect", many, g)
    compiled = laws(compile_laws(indirect, COMPILED_BELOW))
    assert "CompiledEKF" in compiled and "AdaptiveCGANPolicy" in compiled  # the analytic EKF at every size, the others torch
    _, few = build("indirect", TrackingEnv(env_config()), g)
    assert {"CompiledEKF", "CompiledAdaptiveCGANPolicy"} <= laws(compile_laws(few, 1))
    assert EKFIdentifier.__name__ not in compiled and CompiledEKF.__name__ == "CompiledEKF"
    assert resolve_engine("auto", "direct_paper", many, g) == "fused"
    assert resolve_engine("modules", "direct_paper", torch_env, g) == "modules" and resolve_engine("compiled", "direct_paper", torch_env, g) == "compiled"
    with pytest.raises(ValueError, match="unknown engine"):
        resolve_engine("jit", "direct_paper", torch_env, g)
    with pytest.raises(ValueError, match="backend torch or compiled"):
        resolve_engine("fused", "direct_paper", mujoco_env, g)
    with pytest.raises(ValueError, match="runs the controllers \('rise', 'direct_paper'\) only"):
        resolve_engine("fused", "indirect", torch_env, g)
    faulty = TrackingEnv(dataclasses.replace(env_config(), fault=FaultConfig(kind="actuator", time=0.1)))
    with pytest.raises(ValueError, match="injected faults"):
        FusedDirectLoop(faulty, g)


def test_fast_tanh_is_libm_tanh_to_rounding():
    import math

    import numpy as np

    from metarl.loop.fused.law_kernels import fast_tanh

    x = np.concatenate([np.linspace(-30, 30, 20001), np.geomspace(1e-300, 1.0, 2000), -np.geomspace(1e-300, 1.0, 2000), [0.0, np.inf, -np.inf]])
    ours = np.array([fast_tanh(v) for v in x])
    exact = np.array([math.tanh(v) for v in x])
    assert np.abs(ours - exact).max() <= 4e-16  # absolute: two units in the last place of |tanh| ~ 1
    assert np.isnan(fast_tanh(np.nan))


def test_smallest_eigenvalue_against_lapack():
    import numpy as np

    from metarl.loop.fused.kernels import sym_lambda_min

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
