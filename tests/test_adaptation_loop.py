"""The direct and indirect controllers in the closed loop: specs, the fast path, per-plant independence."""

import dataclasses

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.indirect import IndirectAdaptorConfig
from metarl.modules.meta_rl import DirectPaperConfig


def gains(path, **direct):
    # large learning rates so that 0.3 s of adaptation moves z visibly
    return GainsConfig(
        cgan_checkpoint=str(path),
        direct_paper=DirectPaperConfig(eta_v=20.0, eta_w=200.0, replay_size=5, record_every=10, **direct),
        indirect=IndirectAdaptorConfig(steps=20, batch_size=64, hidden=16),
    )


@pytest.mark.parametrize("name", ["direct_paper", "indirect"])
def test_adaptive_controllers_run_and_match_the_torchrl_rollout(checkpoint, name):
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=30.0))
    closed_loop, policy = make_closed_loop(name, env, gains(checkpoint))
    check_env_specs(closed_loop)
    log = run_closed_loop(closed_loop, policy, progress=False)
    z = log[keys.LATENT_Z]
    assert torch.isfinite(log[keys.ACTION]).all() and torch.isfinite(z).all()
    assert float((z[:, -1] - z[:, 0]).abs().max()) > 1e-9  # z moves (the learning rates are small for 0.3 s)
    closed_loop2, policy2 = make_closed_loop(
        name,
        TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=30.0)),
        gains(checkpoint),
    )
    reference = closed_loop2.rollout(300, policy2, break_when_any_done=False)
    torch.testing.assert_close(log[keys.ACTION], reference[keys.ACTION], rtol=0, atol=1e-12)
    if name == "direct_paper":
        lam = log[keys.REPLAY_LAMBDA_MIN]
        assert float(lam[:, -1].min()) >= -1e-12 and float(log[keys.CRITIC_TD].abs().max()) > 0


@pytest.mark.parametrize("name", ["direct_paper", "indirect"])
def test_two_plants_in_a_batch_adapt_exactly_as_each_alone(checkpoint, name):
    cfg = TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=50.0, seed=7)
    env = TrackingEnv(cfg)
    params = env.base_params.clone()
    assert float((params[0] - params[1]).abs().max()) > 0.1  # two different plants
    log = run_closed_loop(*make_closed_loop(name, env, gains(checkpoint)), progress=False)
    for b in range(2):
        alone = TrackingEnv(dataclasses.replace(cfg, batch_size=1))
        alone.set_params(params[b : b + 1])
        single = run_closed_loop(*make_closed_loop(name, alone, gains(checkpoint)), progress=False)
        for key in (keys.LATENT_Z, keys.ACTION, keys.POS):
            # equal up to float32 rounding of the generator (its batched matmul may round differently)
            torch.testing.assert_close(log[key][b], single[key][0], rtol=1e-5, atol=1e-6)
        other = 1 - b
        assert (
            float((log[keys.LATENT_Z][other] - single[keys.LATENT_Z][0]).abs().max()) > 1e-5
        )  # and the plants do differ
