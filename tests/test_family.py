"""The family a CGAN's data covers, against the env's plants and reference (metarl.data.family)."""

import dataclasses

import pytest
import torch
from recipe_config import recipe_config, recipe_module

from metarl.data.family import outside_family
from metarl.data.steady_state import SteadyStateDataConfig, make_steady_state_data
from metarl.envs import FrictionConfig, ReferenceConfig, TrackingEnv, TrackingEnvConfig


def test_the_paper_population_lies_in_the_default_family():
    data = SteadyStateDataConfig()
    for cfg in (TrackingEnvConfig(uncertainty_pct=0.0), TrackingEnvConfig(batch_size=40, uncertainty_pct=50.0, seed=3)):
        assert outside_family(TrackingEnv(cfg), data) == []


def test_each_way_out_of_the_family_is_named_with_its_range():
    data = SteadyStateDataConfig()
    one = dict(uncertainty_pct=0.0)  # the true plant alone
    light = outside_family(TrackingEnv(TrackingEnvConfig(params={"m2": 0.2}, **one)), data)
    assert light == ["m2: the env's plants have 0.2, the CGAN's data [2, 6]"]
    wide = outside_family(TrackingEnv(TrackingEnvConfig(batch_size=50, uncertainty_pct=70.0, seed=1)), data)
    assert any(p.startswith("m1: the env's plants have [") and p.endswith("the CGAN's data [3.5, 10.5]") for p in wide)
    g = outside_family(
        TrackingEnv(TrackingEnvConfig(params={"g": 9.81}, **one)), data
    )  # g is not uncertain: the data has 9.8 only
    assert g == ["g: the env's plants have 9.81, the CGAN's data [9.8, 9.8]"]
    tanh = outside_family(TrackingEnv(TrackingEnvConfig(friction=FrictionConfig(law="tanh", eps=0.01), **one)), data)
    assert tanh == ["tanh friction eps: the env's is 0.01 rad/s, the CGAN's data 0.05"]
    stribeck = outside_family(TrackingEnv(TrackingEnvConfig(friction=FrictionConfig(law="stribeck"), **one)), data)
    assert stribeck == ["friction law: the env's is 'stribeck', the CGAN's data ['coulomb_viscous', 'tanh']"]
    ref = ReferenceConfig(offset=[1.5, 0.0], cos=[[0.2], [0.0]], sin=[[0.0], [1.3]], omega=9.0)
    out = outside_family(TrackingEnv(TrackingEnvConfig(reference=ref, **one)), data)
    assert out == [
        "reference omega: the env's is 9 rad/s, the CGAN's data [5.027, 7.54]",
        "reference offset of joint 1: the env's is 1.5 rad, the CGAN's data [0.4, 1.2]",
        "reference sin amplitude of joint 2, harmonic 1: the env's is 1.3 rad, the CGAN's data at most 1.2",
    ]


def test_the_family_is_what_the_data_holds():
    # an independent check of the ranges: every drawn sample of a small data set lies inside the family the check
    # reports
    data_cfg = SteadyStateDataConfig(n_samples=300, samples_per_period=32, uncertainty_pct=30.0, params={"m2": 3.0})
    data = make_steady_state_data(data_cfg)
    env = TrackingEnv(TrackingEnvConfig(batch_size=300, params={"m2": 3.0}))
    env.base_params = data["params"].clone()  # the env's plants: the data's own samples
    assert outside_family(env, data_cfg) == []
    nudged = data["params"].clone()
    nudged[0, 1] = 3.0 * 1.3 * 1.01  # m2 just beyond the data's 3 kg + 30 %
    env.base_params = nudged
    assert [p.split(":")[0] for p in outside_family(env, data_cfg)] == ["m2"]


def test_the_recipe_says_so_before_any_work(tmp_path, monkeypatch, checkpoint):
    from metarl.benchmark.paper import check_paper_runs as check

    monkeypatch.chdir(tmp_path)
    light = ["env.params={m2: 0.2}", "population.n_plants=0", f"cgan.cache={tmp_path / 'cache'}"]
    message = (
        r"outside the family the CGAN of cgan.data was trained on: m2: the env's plants have 0.2, "
        r"the CGAN's data \[2, 6\]"
    )
    with pytest.raises(ValueError, match=message):
        check(recipe_config("manipulator.py", "manipulator", [*light, "cgan.follows_env=false"]))
    with pytest.raises(ValueError, match=message):  # cgan.data.params given on the command line: kept, not followed
        check(recipe_config("manipulator.py", "manipulator", light), explicit=frozenset({"params"}))
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.pt"))  # before training a CGAN
    given = [*light, f"gains.cgan_checkpoint={checkpoint}"]
    with pytest.raises(ValueError, match=f"outside the family the CGAN {checkpoint} was trained on: m2"):
        check(recipe_config("manipulator.py", "manipulator", given))
    check(
        recipe_config("manipulator.py", "manipulator", [*given, "cgan.family=warn", "controllers=[rise,cgan_z0]"])
    )  # warned, and on
    check(
        recipe_config("manipulator.py", "manipulator", [*given, "controllers=[rise,baseline]"])
    )  # no CGAN controller: no check


def test_the_data_follow_the_env_and_leave_the_paper_arm_as_it_was():
    from metarl.analysis.sweeps import explicit_fields
    from metarl.data.family import covering_data
    from metarl.io import settings_hash

    data = SteadyStateDataConfig(n_samples=40000)
    paper = covering_data(data, [TrackingEnvConfig(uncertainty_pct=0.0), TrackingEnvConfig(uncertainty_pct=50.0)])
    assert paper == data and settings_hash(dataclasses.asdict(paper)) == settings_hash(
        dataclasses.asdict(data)
    )  # the cached CGAN stays valid
    other = TrackingEnvConfig(
        uncertainty_pct=0.0,
        params={"m2": 0.2, "g": 9.81},
        friction=FrictionConfig(law="tanh", eps=0.01),
        reference=ReferenceConfig(
            offset=[1.6, -0.3], cos=[[0.1, 0.05], [0.0, 0.0]], sin=[[0.0, 0.0], [0.3, 0.0]], omega=3.0
        ),
    )
    pop = dataclasses.replace(other, batch_size=30, uncertainty_pct=60.0, seed=2)
    assert len(outside_family(TrackingEnv(pop), data)) >= 5  # m2, g, tanh eps, omega, offset, harmonics ...
    follow = covering_data(data, [other, pop])
    assert (
        follow.params == {"m2": 0.2, "g": 9.81}
        and follow.tanh_eps == 0.01
        and follow.uncertainty_pct == 60.0
        and follow.reference == other.reference
    )
    r = follow.trajectories
    assert (
        r.n_harmonics == 2 and r.offset_low == pytest.approx([1.2, -0.7]) and r.offset_high == pytest.approx([2.0, 0.1])
    )
    assert r.omega_low == pytest.approx(0.8 * 3.0) and r.omega_high == pytest.approx(1.2 * 3.0)
    assert outside_family(TrackingEnv(other), follow) == [] and outside_family(TrackingEnv(pop), follow) == []
    # the data drawn from the followed config hold the env's reference and plants (an independent look at the samples)
    small = make_steady_state_data(dataclasses.replace(follow, n_samples=200, samples_per_period=32))
    m2 = small["params"][:, TrackingEnv(other).plant.param_names.index("m2")]
    assert 0.2 * 0.4 - 1e-12 <= float(m2.min()) and float(m2.max()) <= 0.2 * 1.6 + 1e-12
    assert torch.allclose(small["x_coeffs"][0], TrackingEnv(other).reference.coeffs) and float(small["omega"][0]) == 3.0
    # a field set on the command line is kept
    kept = covering_data(
        dataclasses.replace(data, params={"m2": 4.0}),
        [other],
        explicit_fields(["cgan.data.params={m2: 4.0}", "env.t_final=3"], "cgan.data"),
    )
    assert kept.params == {"m2": 4.0} and kept.tanh_eps == 0.01
    assert explicit_fields(
        ["+cgan.data.trajectories.omega_low=5", "cgan.data.seed=3", "cgan.model.hidden=8"], "cgan.data"
    ) == {"trajectories", "seed"}
    assert covering_data(data, [other], explicit_fields(["cgan.data={}"], "cgan.data")) == data


@pytest.mark.parametrize(
    "recipe, name, first",
    [("fault_detection.py", "fault_detection", "check"), ("direct_paper_analysis.py", "direct_paper_analysis", "run")],
)
def test_the_other_cgan_recipes_check_the_family_before_any_work(
    tmp_path, monkeypatch, checkpoint, recipe, name, first
):
    entry = getattr(recipe_module(recipe), first)
    monkeypatch.chdir(tmp_path)
    light = ["env.params={m2: 0.2}", f"cgan.cache={tmp_path / 'cache'}"] + (
        ["study.n_healthy=0"] if name == "fault_detection" else []
    )
    args = (tmp_path / "out",) if first == "run" else ()
    with pytest.raises(
        ValueError,
        match=r"outside the family the CGAN of cgan.data was trained on: m2: the env's plants have 0.2, the CGAN's "
        r"data \[2, 6\]",
    ):
        entry(recipe_config(recipe, name, [*light, "cgan.follows_env=false"]), *args)
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.pt"))  # before training a CGAN
    with pytest.raises(ValueError, match=f"outside the family the CGAN {checkpoint} was trained on: m2"):
        entry(recipe_config(recipe, name, [*light, f"gains.cgan_checkpoint={checkpoint}"]), *args)
