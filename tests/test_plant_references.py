"""One reference per plant (TrackingEnvConfig.plant_references): the env's x_d against tfs_eval, and every controller
on a batch of plants with their own references acting as each plant alone with its reference as the shared one."""

import dataclasses
import math

import pytest
import torch

from metarl import keys
from metarl.envs import ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.fourier import from_offset_cos_sin, tfs_eval
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.fused import fused_unsupported
from metarl.loop.rollout import run_closed_loop
from metarl.modules.indirect import IndirectAdaptorConfig
from metarl.modules.latent_window import LatentAdaptationConfig

REFS = [
    ReferenceConfig(offset=[0.6, 0.2], cos=[[-0.3], [0.8]], sin=[[0.1], [1.0]], omega=6.5),
    ReferenceConfig(offset=[1.0, -0.1], cos=[[0.1, 0.05], [-0.9, 0.0]], sin=[[-0.35, 0.0], [0.3, 0.1]], omega=6.5),
]
REFS_1 = [
    REFS[0],
    ReferenceConfig(offset=[1.0, -0.1], cos=[[0.1], [-0.9]], sin=[[-0.35], [0.3]], omega=6.5),
]  # the test CGAN's labels: 1 harmonic


def test_each_plant_tracks_its_own_reference():
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.05, plant_references=REFS))
    td = env.reset()
    obs = [{k: td.get(k) for k in td.keys(True, True)}]
    for _ in range(7):
        obs.append(env.advance(torch.zeros(2, 2, dtype=torch.float64)))
    for b, ref in enumerate(REFS):
        C = from_offset_cos_sin(ref.offset, ref.cos, ref.sin)
        for k, o in enumerate(obs):
            t = torch.tensor(k * 1e-3, dtype=torch.float64)
            for order, key in enumerate((keys.REF_POS, keys.REF_VEL, keys.REF_ACC)):
                torch.testing.assert_close(o[key][b], tfs_eval(C, t, ref.omega, order), rtol=1e-12, atol=1e-12)
        assert torch.equal(
            obs[0][keys.REF_COEFFS][b][..., : C.shape[-1] // 2 + 1], C[..., : C.shape[-1] // 2 + 1]
        )  # the first harmonics; padded after
    assert float(obs[0][keys.REF_OMEGA][1]) == 6.5


def test_bad_plant_references_are_refused():
    with pytest.raises(ValueError, match="one reference per plant"):
        TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, plant_references=REFS))
    with pytest.raises(ValueError, match="share omega"):
        TrackingEnv(
            TrackingEnvConfig(
                backend="torch", batch_size=2, plant_references=[REFS[0], dataclasses.replace(REFS[1], omega=7.0)]
            )
        )
    with pytest.raises(ValueError, match="finite"):
        TrackingEnv(
            TrackingEnvConfig(
                backend="torch",
                batch_size=2,
                plant_references=[REFS[0], dataclasses.replace(REFS[1], offset=[math.nan, 0.0])],
            )
        )


def test_the_fused_loop_runs_plant_references_as_each_alone():
    from metarl.loop.fused import FusedFeedforwardLoop

    cfg = TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=40.0, seed=3)
    env = TrackingEnv(dataclasses.replace(cfg, plant_references=REFS_1))
    assert fused_unsupported("rise", env, GainsConfig()) == []
    params = env.base_params.clone()
    both = FusedFeedforwardLoop(env, GainsConfig(), "rise").run(progress=False)
    for b in range(2):
        alone = TrackingEnv(dataclasses.replace(cfg, batch_size=1, reference=REFS_1[b]))
        alone.set_params(params[b : b + 1])
        single = FusedFeedforwardLoop(alone, GainsConfig(), "rise").run(progress=False)
        for key in (
            "x",
            "action",
            ("ref", "x"),
        ):  # the per-plant table against the shared one: the same sums, another order
            torch.testing.assert_close(both[key][b], single[key][0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "name", ["oracle", "cgan_z0", "indirect", "direct"]
)  # (cgan_best: its search draws its starts per batch)
def test_plants_with_their_own_references_act_as_each_alone(checkpoint, name):
    # direct's windowed law: the tracking law integrates the batched generator's float32 rounding every step (its own
    # batch against
    # alone: tests/test_latent_tracking.py)
    gains = GainsConfig(
        cgan_checkpoint=str(checkpoint),
        indirect=IndirectAdaptorConfig(steps=20, batch_size=64, hidden=16),
        direct=LatentAdaptationConfig(law="realized"),
    )
    cfg = TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.4, uncertainty_pct=40.0, seed=3)
    env = TrackingEnv(dataclasses.replace(cfg, plant_references=REFS_1))
    params = env.base_params.clone()
    log = run_closed_loop(*make_closed_loop(name, env, gains), progress=False)
    for b in range(2):
        alone = TrackingEnv(dataclasses.replace(cfg, batch_size=1, reference=REFS_1[b]))
        alone.set_params(params[b : b + 1])
        single = run_closed_loop(*make_closed_loop(name, alone, gains), progress=False)
        for key in (keys.ACTION, keys.POS):
            torch.testing.assert_close(
                log[key][b], single[key][0], rtol=1e-5, atol=1e-6
            )  # float32 rounding of a batched generator
    assert float((log[keys.REF_POS][0] - log[keys.REF_POS][1]).abs().max()) > 0.1


def test_a_batch_of_a_population_holds_the_same_plants():
    whole = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=7, seed=4))
    part = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, population=7, first_plant=2, seed=4))
    assert torch.equal(part.base_params, whole.base_params[2:5])
    with pytest.raises(ValueError, match="must lie in the population"):
        TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=3, population=7, first_plant=5, seed=4))


def test_x0_on_reference_starts_each_plant_on_its_own():
    env = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.05, plant_references=REFS, x0_on_reference=True)
    )
    td = env.reset()
    for b, ref in enumerate(REFS):
        C = from_offset_cos_sin(ref.offset, ref.cos, ref.sin)
        torch.testing.assert_close(
            td[keys.POS][b], tfs_eval(C, torch.tensor(0.0, dtype=torch.float64), ref.omega), rtol=0, atol=1e-15
        )
    assert float(td[keys.VEL].abs().max()) == 0.0
    with pytest.raises(ValueError, match="not both"):
        TrackingEnv(TrackingEnvConfig(backend="torch", x0=[0.1, 0.0], x0_on_reference=True))


def test_the_family_check_names_a_plant_reference_outside_the_cgan_ranges():
    from metarl.data.family import outside_family
    from metarl.data.steady_state import SteadyStateDataConfig

    inside = ReferenceConfig(offset=[0.8, 0.0], cos=[[0.2], [0.0]], sin=[[0.0], [0.5]], omega=6.5)
    outside = dataclasses.replace(inside, offset=[1.5, 0.0])  # the data's offsets of joint 1 lie in [0.4, 1.2]
    env = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=0.0, plant_references=[inside, outside])
    )
    problems = outside_family(env, SteadyStateDataConfig())
    assert any("reference offset of joint 1" in p and "1.5" in p for p in problems), problems
    env_ok = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, uncertainty_pct=0.0, plant_references=[inside, inside])
    )
    assert outside_family(env_ok, SteadyStateDataConfig()) == []
