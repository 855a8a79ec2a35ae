"""Shared by the benchmark scripts: each rewrites its own section of BENCHMARKS.md."""

from __future__ import annotations

import os
import re
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "BENCHMARKS.md"


def write_section(name: str, text: str) -> None:
    """Replace (or append) the section between <!-- name --> and <!-- /name --> markers, atomically."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = f"{start}\n{text.rstrip()}\n{end}\n"
    old = BENCHMARKS.read_text() if BENCHMARKS.exists() else "# Benchmarks\n\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.S)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip() + "\n\n" + block
    tmp = BENCHMARKS.with_name(f".{BENCHMARKS.name}.tmp-{os.getpid()}")
    tmp.write_text(new)
    os.replace(tmp, BENCHMARKS)


def median_rate(run, work: float, repeats: int = 3) -> float:
    """Median over ``repeats`` calls of ``run()`` (after one warm-up call) of ``work`` per second."""
    import time

    run()
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        rates.append(work / (time.perf_counter() - t0))
    return sorted(rates)[len(rates) // 2]
