"""The module chain with the fused loops' generator, for the tests comparing the two to float64 rounding.

The generator's two forms (torch's GEMMs and the compiled per-plant pass of CompiledCGAN) agree to float32 rounding
only (tests/test_direct.py); with the same form on both sides, the laws and the plant meet their compiled forms to
float64 rounding."""

from tensordict.nn import TensorDictModule, TensorDictSequential

from metarl.loop.fused import CompiledCGAN
from metarl.modules.cgan import CGAN


def with_fused_generator(policy: TensorDictSequential) -> TensorDictSequential:
    """``policy`` with every CGAN a module holds (attribute ``cgan``) replaced by its CompiledCGAN (one copy per CGAN),
    in place."""
    copies: dict[int, CompiledCGAN] = {}
    for td_module in policy.modules():
        if isinstance(td_module, TensorDictModule) and not isinstance(td_module, TensorDictSequential):
            for law in td_module.module.modules():
                cgan = getattr(law, "cgan", None)
                if isinstance(cgan, CGAN) and not isinstance(cgan, CompiledCGAN):
                    law.cgan = copies.setdefault(id(cgan), CompiledCGAN.of(cgan))
    return policy
