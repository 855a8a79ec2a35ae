"""The compiled closed loops (``engine="fused"``): the same controller and plant as the module chain, one compiled pass
per plant per stretch of control steps (:mod:`metarl.loop.fused.loop`); :mod:`metarl.loop.fused.engine` chooses
between them and the module chain."""

from metarl.loop.fused.engine import ENGINES, choose_engine
from metarl.loop.fused.generator import CompiledCGAN
from metarl.loop.fused.indirect_loop import FusedIndirectLoop
from metarl.loop.fused.latent_loop import FusedLatentLoop
from metarl.loop.fused.loop import FusedFeedforwardLoop, FusedLoop, fused_loop, fused_unsupported, resolve_engine

__all__ = [
    "ENGINES",
    "CompiledCGAN",
    "FusedFeedforwardLoop",
    "FusedIndirectLoop",
    "FusedLoop",
    "FusedLatentLoop",
    "choose_engine",
    "fused_loop",
    "fused_unsupported",
    "resolve_engine",
]
