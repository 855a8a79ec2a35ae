"""A TensorDictModule with a lean call path for the per-step closed loop.

Our modules take and return plain tensors, so ``forward`` gets the in_keys (a missing key is an
error, as with ``strict=True``), calls the module and sets the outputs, skipping tensordict's
conversion of every output (which costs more than a small module's arithmetic; BENCHMARKS.md).
Anything else (kwargs, ``tensordict_out``) goes through the regular TensorDictModule path.
``as_numpy`` hands a module's tensors to a compiled (numba) body without copies.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModule


def as_numpy(x: torch.Tensor) -> np.ndarray:
    """A float64 (or bool) numpy view of a tensor for a compiled module body (a copy only if it needs converting)."""
    if x.dtype is not torch.float64 and x.dtype is not torch.bool:
        x = x.double()
    try:
        return x.numpy()  # the closed loop runs under no_grad: a view, without detach's cost
    except RuntimeError:  # a tensor that requires grad
        return x.detach().numpy()


class TensorModule(TensorDictModule):
    """``TensorDictModule(..., strict=True)`` whose tensor outputs are written without conversion."""

    def __init__(self, module, in_keys, out_keys):
        super().__init__(module, in_keys=in_keys, out_keys=out_keys, strict=True)

    def forward(self, tensordict, *args, **kwargs):
        if args or kwargs:
            return super().forward(tensordict, *args, **kwargs)
        try:
            tensors = [tensordict.get(key) for key in self.in_keys]
        except KeyError as err:
            missing = [key for key in self.in_keys if key not in tensordict.keys(True, True)]
            raise KeyError(f"{type(self.module).__name__} needs the keys {missing}, which the TensorDict does not hold") from err
        out = self.module(*tensors)
        if not isinstance(out, tuple):
            out = (out,)
        if len(out) != len(self.out_keys):
            raise RuntimeError(f"{type(self.module).__name__} returned {len(out)} tensors for {len(self.out_keys)} out_keys {self.out_keys}")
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
            raise RuntimeError(f"{type(self.module).__name__} returned {len(tensors)} tensors for {len(out_keys)} out_keys {out_keys}")
        for key, tensor in zip(out_keys, tensors):
            tensordict_out.set(key, tensor)
        return tensordict_out
