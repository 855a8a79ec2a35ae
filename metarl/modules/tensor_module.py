"""A TensorDictModule with a lean call path for the per-step closed loop, reading and writing its keys by name.

``TensorModule(module, in_keys={argument: key}, out_keys={output: key})``: each input key is read into the argument of
``module.forward`` of its name, and each output lands on the key of its name: a module with several outputs returns a
``typing.NamedTuple`` declared as ``forward``'s return type (or a union of them, one per configuration), whose fields
are exactly the out_keys' names; a module with one output returns the tensor itself. Both are checked when the module
is wrapped, with an error naming the module and the argument or output at fault.

``in_keys`` and ``out_keys`` stay the key lists TensorDictModule has (TorchRL and metarl read them), in the order of
``forward``'s arguments and of the NamedTuple's fields, so the values bind by name whoever calls ``module(*values)`` in
that order (this ``forward``, TorchRL's, the flat-dict closed loop of :mod:`metarl.loop.rollout`); that is why the
arguments read must be the leading ones of ``forward`` (a default one left out must come after those read).

Our modules take and return plain tensors, so ``forward`` gets the in_keys (a missing key is an
error, as with ``strict=True``), calls the module and sets the outputs, skipping tensordict's
conversion of every output (which costs more than a small module's arithmetic; PERFORMANCE.md).
Anything else (kwargs, ``tensordict_out``) goes through the regular TensorDictModule path.
``as_numpy`` hands a module's tensors to a compiled (numba) body without copies.
"""

from __future__ import annotations

import inspect
import types
import typing
from collections.abc import Mapping

import numpy as np
import torch
from tensordict.nn import TensorDictModule

_POSITIONAL = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)


def as_numpy(x: torch.Tensor) -> np.ndarray:
    """A float64 (or bool) numpy view of a tensor for a compiled module body (a copy only if it needs converting)."""
    if x.dtype is not torch.float64 and x.dtype is not torch.bool:
        x = x.double()
    try:
        return x.numpy()  # the closed loop runs under no_grad: a view, without detach's cost
    except RuntimeError:  # a tensor that requires grad
        return x.detach().numpy()


def _is_record(t) -> bool:
    return isinstance(t, type) and issubclass(t, tuple) and isinstance(getattr(t, "_fields", None), tuple)


def _forward_of(module):
    return module.forward if isinstance(module, torch.nn.Module) else module


def _argument_order(module, names, where: str) -> list[str]:
    """The argument ``names`` in the order of ``module.forward``'s parameters, checked against its signature."""
    try:
        params = list(inspect.signature(_forward_of(module)).parameters.values())
    except (TypeError, ValueError) as err:
        raise TypeError(f"TensorModule({where}): cannot read the signature of {where}: {err}") from err
    positional = [p for p in params if p.kind in _POSITIONAL]
    order = [p.name for p in positional]
    unknown = [name for name in names if name not in order]
    if unknown:
        raise TypeError(
            f"TensorModule({where}): in_keys names {unknown}, which are not arguments of {where} "
            f"(its arguments: {order})"
        )
    read = set(names)
    variadic = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    missing = [
        p.name for p in params if p.default is inspect.Parameter.empty and p.kind not in variadic and p.name not in read
    ]
    if missing:
        raise TypeError(f"TensorModule({where}): {where} needs the arguments {missing}, which in_keys does not map")
    last = max((order.index(name) for name in names), default=-1)
    skipped = [name for name in order[: last + 1] if name not in read]
    if skipped:
        raise TypeError(
            f"TensorModule({where}): in_keys leaves out the arguments {skipped} of {where} before "
            f"{order[last]!r}; map them, or move them after the arguments read (the values bind in "
            "forward's order)"
        )
    return [name for name in order if name in read]


def _return_types(module) -> tuple:
    """The NamedTuples ``module.forward`` declares it returns (its return annotation, a NamedTuple or a union)."""
    fn = _forward_of(module)
    try:
        hint = typing.get_type_hints(fn).get("return")
    except Exception:  # an annotation it cannot resolve: as undeclared (several outputs then fail below)
        hint = None
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return tuple(t for t in typing.get_args(hint) if _is_record(t))
    return (hint,) if _is_record(hint) else ()


def _output_type(module, names, where: str):
    """The NamedTuple whose fields are the out_keys ``names`` (None: one output, the tensor itself)."""
    declared = _return_types(module)
    matching = [t for t in declared if set(t._fields) == set(names) and len(t._fields) == len(names)]
    if matching:
        return matching[0]
    if declared:
        fields = " or ".join(f"{t.__name__}{t._fields}" for t in declared)
        raise TypeError(f"TensorModule({where}): out_keys names {list(names)}, but {where} returns {fields}")
    if len(names) != 1:
        raise TypeError(
            f"TensorModule({where}): out_keys names {list(names)} outputs; a module with several outputs "
            f"declares them: {where} -> a typing.NamedTuple whose fields are those names"
        )
    return None


def _check_keys(keys, what: str, where: str) -> None:
    if not isinstance(keys, Mapping):
        raise TypeError(
            f"TensorModule({where}): {what} must be a dict, name -> key, got {type(keys).__name__} {keys!r}"
        )
    bad = [name for name in keys if not (isinstance(name, str) and name.isidentifier())]
    if bad:
        raise TypeError(f"TensorModule({where}): {what} names must be argument or field names, got {bad}")


class TensorModule(TensorDictModule):
    """``TensorDictModule(..., strict=True)`` reading its inputs and writing its outputs by name (the module
    docstring), whose tensor outputs are written without conversion. ``arg_names`` and ``out_names`` are the names
    of ``in_keys`` and ``out_keys``, entry by entry; ``output_type`` the module's NamedTuple (None: one tensor)."""

    def __init__(self, module, in_keys: Mapping[str, typing.Any], out_keys: Mapping[str, typing.Any]):
        where = f"{type(module).__name__}.forward" if isinstance(module, torch.nn.Module) else repr(module)
        _check_keys(in_keys, "in_keys", where)
        _check_keys(out_keys, "out_keys", where)
        arg_names = _argument_order(module, list(in_keys), where)
        output_type = _output_type(module, list(out_keys), where)
        out_names = list(out_keys) if output_type is None else list(output_type._fields)
        super().__init__(
            module,
            in_keys=[in_keys[name] for name in arg_names],
            out_keys=[out_keys[name] for name in out_names],
            strict=True,
        )
        self.arg_names, self.out_names, self.output_type = tuple(arg_names), tuple(out_names), output_type

    def forward(self, tensordict, *args, **kwargs):
        if args or kwargs:
            return super().forward(tensordict, *args, **kwargs)
        try:
            tensors = [tensordict.get(key) for key in self.in_keys]
        except KeyError as err:
            missing = [key for key in self.in_keys if key not in tensordict.keys(True, True)]
            raise KeyError(
                f"{type(self.module).__name__} needs the keys {missing}, which the TensorDict does not hold"
            ) from err
        out = self.module(*tensors)
        if self.output_type is None:
            if not isinstance(out, torch.Tensor):
                raise TypeError(
                    f"{type(self.module).__name__} returned a {type(out).__name__} for its one output "
                    f"{self.out_names[0]!r}: a module with one output returns the tensor"
                )
            tensordict.set(self.out_keys[0], out)
            return tensordict
        if type(out) is not self.output_type:
            raise TypeError(
                f"{type(self.module).__name__} returned a {type(out).__name__}, not its declared "
                f"{self.output_type.__name__}{self.output_type._fields}"
            )
        for key, tensor in zip(self.out_keys, out):
            tensordict.set(key, tensor)
        return tensordict

    def _write_to_tensordict(self, tensordict, tensors, tensordict_out=None, out_keys=None):
        if out_keys is None:
            out_keys = self.out_keys_source
        if tensordict_out is None:
            if self.inplace is not True:
                return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
            tensordict_out = tensordict
        if len(tensors) != len(out_keys):
            raise RuntimeError(
                f"{type(self.module).__name__} returned {len(tensors)} tensors for {len(out_keys)} out_keys {out_keys}"
            )
        for key, tensor in zip(out_keys, tensors):
            tensordict_out.set(key, tensor)
        return tensordict_out
