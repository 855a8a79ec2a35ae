"""A TensorDictModule that writes plain tensor outputs directly.

tensordict 0.14.3 passes every output of a TensorDictModule through ``TensorDict.from_any``,
which for a plain tensor ends in ``importlib.util.find_spec("pandas")`` (~90 us per output on
this machine, most of a closed-loop step). Outputs here are always tensors, so we set them as
they are; reading (``strict=True``) is unchanged.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule


class TensorModule(TensorDictModule):
    """``TensorDictModule(..., strict=True)`` whose tensor outputs are written without conversion."""

    def __init__(self, module, in_keys, out_keys):
        super().__init__(module, in_keys=in_keys, out_keys=out_keys, strict=True)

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
