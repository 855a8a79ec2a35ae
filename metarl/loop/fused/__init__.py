"""Compiled closed loops (``engine="fused"``): the same controller and plant as the module chain, one
compiled pass per plant per stretch of control steps (see :mod:`metarl.loop.fused.loop`)."""

from metarl.loop.fused.loop import ENGINES, FusedDirectLoop, fused_unsupported, resolve_engine

__all__ = ["ENGINES", "FusedDirectLoop", "fused_unsupported", "resolve_engine"]
