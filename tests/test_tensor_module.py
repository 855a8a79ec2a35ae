"""TensorModule reads its inputs into forward's arguments of their names and writes its outputs to the keys of their
names."""

from typing import NamedTuple

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from metarl.loop.rollout import program_calls, run_calls
from metarl.modules.tensor_module import TensorModule


class StepOutput(NamedTuple):
    total: torch.Tensor
    """a + 2 b"""
    diff: torch.Tensor
    """a - b"""


class Step(nn.Module):
    def forward(self, a, b, scale=None) -> StepOutput:
        out = StepOutput(a + 2 * b, a - b)
        return out if scale is None else StepOutput(out.total * scale, out.diff * scale)


class Undeclared(nn.Module):
    def forward(self, a, b):
        return a + b, a - b


class Skips(nn.Module):
    def forward(self, a, b=None, c=None):
        return a


class Liar(nn.Module):
    def forward(self, a, b) -> StepOutput:
        return a + 2 * b, a - b  # a plain tuple, not the declared record


def _td():
    return TensorDict({"in_a": torch.tensor([5.0]), ("nested", "in_b"): torch.tensor([1.0])}, batch_size=[1])


def test_inputs_and_outputs_go_by_name_whatever_the_dicts_order():
    # the dicts in another order than forward's arguments and StepOutput's fields
    module = TensorModule(
        Step(), in_keys={"b": ("nested", "in_b"), "a": "in_a"}, out_keys={"diff": ("next", "diff"), "total": "total"}
    )
    assert module.in_keys == ["in_a", ("nested", "in_b")] and module.arg_names == ("a", "b")
    assert module.out_keys == ["total", ("next", "diff")] and module.out_names == ("total", "diff")
    td = module(_td())
    assert float(td["total"]) == 7.0 and float(td["next", "diff"]) == 4.0
    state = {key: _td().get(key) for key in ("in_a", ("nested", "in_b"))}
    run_calls(program_calls([module]), state)  # the flat-dict closed loop's positional call binds the same
    assert float(state["total"]) == 7.0 and float(state[("next", "diff")]) == 4.0
    scaled = TensorModule(
        Step(),
        in_keys={"scale": "in_a", "a": "in_a", "b": ("nested", "in_b")},
        out_keys={"total": "total", "diff": "diff"},
    )
    assert float(scaled(_td())["total"]) == 35.0


def test_a_wrong_or_missing_argument_is_a_clear_error():
    with pytest.raises(TypeError, match=r"Step\.forward.*\['c'\].*not arguments.*\['a', 'b', 'scale'\]"):
        TensorModule(Step(), in_keys={"a": "in_a", "c": "in_b"}, out_keys={"total": "t", "diff": "d"})
    with pytest.raises(TypeError, match=r"Step\.forward needs the arguments \['b'\]"):
        TensorModule(Step(), in_keys={"a": "in_a"}, out_keys={"total": "t", "diff": "d"})
    with pytest.raises(TypeError, match=r"leaves out the arguments \['b'\] of Skips\.forward before 'c'"):
        TensorModule(Skips(), in_keys={"a": "in_a", "c": "in_b"}, out_keys={"u": "u"})
    with pytest.raises(TypeError, match="must be a dict"):
        TensorModule(Step(), in_keys=["in_a", "in_b"], out_keys={"total": "t", "diff": "d"})


def test_wrong_output_fields_are_a_clear_error():
    with pytest.raises(TypeError, match=r"Step\.forward returns StepOutput\('total', 'diff'\)"):
        TensorModule(Step(), in_keys={"a": "in_a", "b": "in_b"}, out_keys={"total": "t", "sum": "d"})
    with pytest.raises(TypeError, match=r"Undeclared\.forward.*typing\.NamedTuple"):
        TensorModule(Undeclared(), in_keys={"a": "in_a", "b": "in_b"}, out_keys={"sum": "t", "diff": "d"})
    liar = TensorModule(Liar(), in_keys={"a": "in_a", "b": ("nested", "in_b")}, out_keys={"total": "t", "diff": "d"})
    with pytest.raises(TypeError, match="Liar returned a tuple, not its declared StepOutput"):
        liar(_td())
