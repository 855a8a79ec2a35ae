"""The one switch choosing how a closed loop runs, and ``auto``'s rule.

- ``modules``: the TorchRL module chain of torch modules (:func:`metarl.loop.rollout.run_closed_loop`), the reference
  form; it runs every controller, plant, backend, fault and instrument.
- ``fused``: the whole closed loop compiled (:mod:`metarl.loop.fused`): tested equal to the chain, 5-60x faster
  (PERFORMANCE.md, "Every paper controller, fused"), for the controllers and plants it covers; elsewhere an error
  naming why.
- ``auto`` (the default): ``fused`` where it runs, else ``modules``. The choice and its reason go to the run's log.
"""

from __future__ import annotations

import logging

ENGINES = ("modules", "fused", "auto")
log = logging.getLogger(__name__)


def choose_engine(engine: str, problems: list[str], label: str) -> str:
    """ "modules" or "fused" for ``engine`` (one of ENGINES), ``problems`` being why the fused loop cannot run ``label``
    (empty: it can): "fused" with problems is an error; "auto" is "fused" without problems, else "modules" (logged)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; choose one of {ENGINES}")
    if engine == "fused" and problems:
        raise ValueError(
            f"engine=fused cannot run {label}: " + "; ".join(problems) + "; use engine=modules or engine=auto"
        )
    if engine != "auto":
        return engine
    chosen = "modules" if problems else "fused"
    log.info("%s: engine auto -> %s%s", label, chosen, f" ({'; '.join(problems)})" if problems else "")
    return chosen
