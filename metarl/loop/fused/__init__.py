"""The compiled forms: each accelerated law compiled as a drop-in for its torch module (``engine="compiled"``,
:mod:`metarl.loop.fused.compiled`), and whole closed loops compiled (``engine="fused"``): the same
controller and plant as the module chain, one compiled pass per plant per stretch of control steps
(:mod:`metarl.loop.fused.loop`)."""

from metarl.loop.fused.compiled import COMPILED_BELOW, CompiledCGAN, compile_generator, compile_laws
from metarl.loop.fused.loop import ENGINES, FusedDirectLoop, fused_unsupported, resolve_engine
from metarl.loop.fused.indirect_loop import FusedIndirectLoop, fused_loop
from metarl.loop.fused.latent_loop import FusedLatentLoop

__all__ = ["COMPILED_BELOW", "ENGINES", "CompiledCGAN", "FusedDirectLoop", "FusedIndirectLoop", "FusedLatentLoop", "fused_loop", "compile_generator", "compile_laws", "fused_unsupported", "resolve_engine"]
