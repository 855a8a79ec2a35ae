"""Shared by the benchmark scripts: each rewrites its own section of PERFORMANCE.md."""

from __future__ import annotations

import os
import re
from pathlib import Path

PERFORMANCE = Path(__file__).resolve().parents[1] / "PERFORMANCE.md"


def write_section(name: str, text: str, first: bool = False) -> None:
    """Replace (or append; ``first``: insert after the title) the section between <!-- name --> and <!-- /name -->
    markers, atomically."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = f"{start}\n{text.rstrip()}\n{end}\n"
    old = PERFORMANCE.read_text() if PERFORMANCE.exists() else "# Performance\n\n"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.S)
    if pattern.search(old):
        new = pattern.sub(lambda _: block, old)
    elif first:
        title, _, rest = old.partition("\n")
        new = title + "\n\n" + block + "\n" + rest.lstrip("\n")
    else:
        new = old.rstrip() + "\n\n" + block
    tmp = PERFORMANCE.with_name(f".{PERFORMANCE.name}.tmp-{os.getpid()}")
    tmp.write_text(new)
    os.replace(tmp, PERFORMANCE)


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


HEADLINE = Path(__file__).resolve().parent / "headline.json"


def verdict(measured: float, target: float, higher_is_better: bool = True) -> str:
    """ "met", or how far it is off ("missed: 1.6x too slow")."""
    ratio = target / measured if higher_is_better else measured / target
    return "met" if ratio <= 1 else f"missed: {ratio:.1f}x too slow"


def record_headline(benchmark: str, rows: list[dict]) -> None:
    """This benchmark's headline figures ({"what", "measured", "target", "verdict"}), replacing its
    earlier ones in perf/headline.json (atomically); ``perf/run_all.py`` tabulates them."""
    import json
    import time

    old = json.loads(HEADLINE.read_text()) if HEADLINE.exists() else {}
    old[benchmark] = {"date": time.strftime("%Y-%m-%d %H:%M"), "rows": rows}
    tmp = HEADLINE.with_name(f".{HEADLINE.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(old, indent=1))
    os.replace(tmp, HEADLINE)


def headline_table(order: list[str]) -> str:
    """Every recorded headline figure beside its target, benchmark by benchmark."""
    import json

    stored = json.loads(HEADLINE.read_text()) if HEADLINE.exists() else {}
    lines = ["| benchmark (measured) | what | measured | target | vs target |", "|---|---|---|---|---|"]
    for name in order + sorted(set(stored) - set(order)):
        if name not in stored:
            lines.append(f"| `{name}` | not measured yet | – | – | – |")
            continue
        if not stored[name]["rows"]:
            continue  # a benchmark without targets (profiles only)
        for row in stored[name]["rows"]:
            lines.append(
                f"| `{name}` ({stored[name]['date']}) | {row['what']} | {row['measured']} | {row['target']} | "
                f"{row['verdict']} |"
            )
    return "\n".join(lines)
