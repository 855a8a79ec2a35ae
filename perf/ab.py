"""A/B of the runs users make, between two checkouts of the repository, in one session.

    python perf/ab.py --before /tmp/ab/before --after /tmp/ab/after     # rewrites the "ab" section of PERFORMANCE.md
    python perf/ab.py --before B --after A --runs main --quick          # prints only

Each checkout runs in its own venv (``<checkout>/.venv``, made by README command 1 there) and its own numba cache, the
CGAN and the adaptors from its ``checkpoints/`` (link them to one folder so that both read the same ones). Per run: one
warm-up of each checkout (numba's kernels compiled and cached, the CGANs trained), then the timed runs alternating
before / after, ``--rounds`` times; the median wall time of each, and whether the tables are equal to the digit
(``table.md`` and ``table_population.md`` of the main job, ``leaderboard.md`` of the benchmark).

- main: ``python recipes/manipulator.py`` on its defaults (README command 1 without the install);
- benchmark: ``python recipes/benchmark.py`` on three scenarios of the Table 2 arm (paper_sim1, payload_link1,
  sensor_noise) with every default controller, 50 plants, 2 workers.

The checkouts' command lines may differ where a setting moved: :func:`_quiet` spells the progress switch for each.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from report import write_section

SUBSET = "scenarios=[paper_sim1,payload_link1,sensor_noise]"


def _quiet(checkout: Path) -> str:
    """The progress switch as the checkout spells it (run.progress since the config was grouped, progress before)."""
    text = (checkout / "metarl" / "benchmark" / "paper.py").read_text()
    return "run.progress=false" if "class RunConfig" in text else "progress=false"


def command(run: str, checkout: Path, out: Path) -> list[str]:
    python = str(checkout / ".venv" / "bin" / "python")
    if run == "main":
        return [python, "recipes/manipulator.py", _quiet(checkout), f"hydra.run.dir={out}"]
    return [python, "recipes/benchmark.py", SUBSET, f"out={out}", "progress=false"]


TABLES = {"main": ("table.md", "table_population.md"), "benchmark": ("leaderboard.md",)}


def timed(run: str, checkout: Path, out: Path) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(command(run, checkout, out), cwd=checkout, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{run} in {checkout} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, required=True, help="the checkout before the change")
    ap.add_argument("--after", type=Path, required=True, help="the checkout after it")
    ap.add_argument("--runs", nargs="+", default=["main", "benchmark"], choices=["main", "benchmark"])
    ap.add_argument("--rounds", type=int, default=1, help="timed runs of each checkout, alternating")
    ap.add_argument("--quick", action="store_true", help="print only")
    args = ap.parse_args()
    for side in (args.before, args.after):
        if not (side / ".venv" / "bin" / "python").exists():
            raise SystemExit(f"{side} has no .venv: run README command 1 there first")
    heads = {
        side: subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=side, capture_output=True, text=True
        ).stdout.strip()
        for side in (args.before, args.after)
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in args.runs:
            walls = {args.before: [], args.after: []}
            for side in (args.before, args.after):  # warm-up: kernels compiled, CGANs trained
                timed(run, side, Path(tmp) / f"warm_{run}_{heads[side]}")
            for r in range(args.rounds):
                for side in (args.before, args.after):
                    out = Path(tmp) / f"{run}_{heads[side]}_{r}"
                    walls[side].append(timed(run, side, out))
            equal = all(
                (Path(tmp) / f"{run}_{heads[args.before]}_0" / name).read_text()
                == (Path(tmp) / f"{run}_{heads[args.after]}_0" / name).read_text()
                for name in TABLES[run]
            )
            b, a = statistics.median(walls[args.before]), statistics.median(walls[args.after])
            rows.append(
                f"| {run} | {heads[args.before]} | {b:.1f} s | {heads[args.after]} | {a:.1f} s | "
                f"{100 * (a / b - 1):+.1f} % | "
                f"{'equal' if equal else 'DIFFER'} |"
            )
            print(rows[-1], flush=True)
    text = "\n".join(
        [
            "## A/B of a change (the runs users make)",
            "",
            f"`python perf/ab.py --before <checkout> --after <checkout>` on {platform.machine()}, "
            f"{time.strftime('%Y-%m-%d %H:%M')}: "
            f"each checkout warmed up once, then {args.rounds} timed run(s) each, alternating; the median wall time; "
            "the tables "
            "compared as files (every printed digit). main: `python recipes/manipulator.py` on its defaults (README "
            "command 1 "
            f"without the install); benchmark: `python recipes/benchmark.py '{SUBSET}'` (every default controller, 50 "
            "plants, 2 workers).",
            "",
            "| run | before | wall | after | wall | change | tables |",
            "|---|---|---|---|---|---|---|",
            *rows,
        ]
    )
    if not args.quick:
        write_section("ab", text)
    print(text)


if __name__ == "__main__":
    main()
