"""The finite-number check every recipe's config passes first (metarl.config_check), on hand-made configs and on a
recipe's config from its command line."""

import dataclasses
import math
import re
from dataclasses import dataclass, field

import pytest
from recipe_config import recipe_config

from metarl.config_check import check_config_values
from metarl.data.steady_state import TrajectoryRanges


@dataclass
class Inner:
    gain: float = 1.0
    never: float = math.inf
    weights: list[float] = field(default_factory=lambda: [1.0, 2.0])


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    params: dict[str, float] = field(default_factory=dict)
    name: str = "x"
    count: int = 3
    flag: bool = True


def test_every_number_of_the_tree_is_checked_and_named():
    check_config_values(Outer())  # the defaults pass, inf where the default is inf included
    for bad, where in [
        (Outer(inner=Inner(gain=math.nan)), "inner.gain"),
        (Outer(inner=Inner(gain=math.inf)), "inner.gain"),
        (Outer(inner=Inner(weights=[1.0, math.nan])), r"inner.weights\[1\]"),
        (Outer(params={"m2": -math.inf}), "params.m2"),
        (Outer(inner=Inner(never=math.nan)), "inner.never"),
    ]:
        with pytest.raises(ValueError, match=f"^{where} must be finite"):
            check_config_values(bad)
    check_config_values(
        Outer(inner=Inner(never=5.0), params={"m2": 1.0}, name="nan", count=-1)
    )  # not numbers, or finite


@dataclass
class Seeded:
    seed: int = 0
    eval_seed: int = 0
    inner: Outer = field(default_factory=Outer)


def test_a_negative_seed_is_refused_and_named():
    check_config_values(Seeded(inner=Outer(count=-1)))  # a negative number that is not a seed
    for bad, where in [(Seeded(seed=-1), "seed"), (Seeded(eval_seed=-3), "eval_seed")]:
        with pytest.raises(ValueError, match=f"^{where} must be >= 0"):
            check_config_values(bad)


def test_a_recipe_refuses_a_non_finite_field_no_controller_reads():
    # the manipulator recipe with RISE only: the logger's and the agent env's numbers are read by no controller, and
    # still refused
    for override, where in [
        ("agents.env.payload_frac=inf", "agents.env.payload_frac"),
        ("env.friction.stribeck_velocity=inf", "env.friction.stribeck_velocity"),
    ]:
        with pytest.raises(
            ValueError, match=f"^{where} must be finite"
        ):  # recipe_config: what every recipe's main runs first
            recipe_config("manipulator.py", "manipulator", ["controllers=[rise]", override])
    check_config_values(recipe_config("manipulator.py", "manipulator", []))


def test_the_reference_ranges_check_themselves():
    TrajectoryRanges()
    for bad, message in [
        ({"n_harmonics": 0}, "n_harmonics"),
        ({"offset_low": [0.4, -0.4, 0.0]}, "one entry per joint"),
        ({"amplitude": [-0.1, 1.0]}, "amplitude >= 0"),
        ({"offset_low": [2.0, -0.4]}, "offset_low <= offset_high"),
        ({"omega_low": 0.0}, "omega_low"),
        ({"default_fraction": 1.5}, "default_fraction"),
        ({"perturbation": -1.0}, "perturbation"),
    ]:
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(TrajectoryRanges(), **bad)


def test_the_audit_refuses_every_bad_value_of_a_small_recipe(tmp_path):
    # tools/validation_audit.py on the latent-size recipe (4 fields: a folder and three counts): every bad value
    # refused, naming its field
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import validation_audit

    result = validation_audit.audit("latent_size")
    tried = {(t["field"], t["value"]) for t in result["trials"]}
    assert {("held_out", "-1"), ("pca_fit", "nan"), ("references", "-1"), ("sweep", "no_such_value")} <= tried
    assert all(t["outcome"] == "refused" and t["named"] for t in result["trials"]), [
        t for t in result["trials"] if not t["named"]
    ]
    text = validation_audit.markdown([result], 1.0)
    assert (
        f"| latent_size | {len(tried)} | {len(tried)} | {len(tried)} | {len(tried)} | 0 |" in text
    )  # each named, by its path too


def test_the_main_recipes_env_and_rule_errors_name_the_setting_by_its_path(checkpoint):
    # the env's own checks (run when the recipe builds its envs) and rules over several fields: the path as the command
    # line spells it
    from metarl.benchmark.paper import check_paper_runs

    base = ["controllers=[rise]", "population.n_plants=0", f"gains.cgan_checkpoint={checkpoint}"]
    for override, where in [
        ("env.substeps=-1", "env.substeps must be >= 1"),
        ("env.reference.offset=[0.7,0.0,0.0]", "env.reference.offset, cos and sin"),
        ("gains.rise.lambda0=[4.0,2.0,2.0]", "gains.rise.lambda0 and rise.lambda1"),
    ]:
        with pytest.raises(ValueError, match=f"^{re.escape(where)}"):
            check_paper_runs(recipe_config("manipulator.py", "manipulator", [*base, override]))
