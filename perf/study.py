"""How the benchmark's wall time scales with plants and workers (metarl.benchmark.run_study).

    python perf/study.py             # rewrites the "study" section of PERFORMANCE.md
    python perf/study.py --quick     # fewer plants, prints only

One scenario (paper_sim1's task cut to ``T`` seconds, its payload at T / 2), the controllers rise, direct (our windowed
latent law) and indirect (the EKF), each fused, n plants in batches of 50, on w local worker processes; wall time of
run_study from a fresh output folder (the CGAN and the indirect adaptor cached before the clock starts), and plant-steps
per second (plants x control periods x controllers / wall).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

from report import write_section  # noqa: E402

from metarl.benchmark import StudyConfig, plan_study, run_study  # noqa: E402
from metarl.benchmark.study import Job  # noqa: E402
from metarl.training.cgan import CGANSourceConfig  # noqa: E402

CONTROLLERS = ["rise", "direct", "indirect"]
NOTE = (
    "At 4 s per episode a job's fixed costs dominate: a worker process's start (imports, numba's cached kernels) and, "
    "for `direct`, the best-latent search its Gen(z) errors measure against (16 starts per plant and phase, cached per "
    "scenario and batch); so one worker in the driver's process beats two at 50 plants, and the rate grows with the "
    "plants as those costs spread. The default benchmark (40 s episodes, 99 jobs of 50 plants) ran its jobs in "
    "9 min 2 s on 2 workers (2026-12-22)."
)


def shortened(jobs: list[Job], t_final: float) -> list[Job]:
    out = []
    for job in jobs:
        s = dataclasses.replace(
            job.settings, t_final=t_final, events=dataclasses.replace(job.settings.events, load_time=t_final / 2)
        )
        out.append(dataclasses.replace(job, settings=s))
    return out


def wall(n_plants: int, workers: int, t_final: float, cache: str) -> float:
    out = Path(tempfile.mkdtemp(prefix="study_bench_"))
    try:
        cfg = StudyConfig(
            scenarios=["paper_sim1"],
            controllers=CONTROLLERS,
            n_plants=n_plants,
            batch=50,
            workers=workers,
            out=str(out),
            cgan=CGANSourceConfig(cache=cache),
            progress=False,
        )
        jobs, _, _ = plan_study(cfg)
        jobs = shortened(jobs, t_final)
        t0 = time.perf_counter()
        run_study(jobs, out, workers=workers, progress=False)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--t-final", type=float, default=4.0)
    ap.add_argument("--cache", default=str(Path(__file__).resolve().parents[1] / "checkpoints"))
    args = ap.parse_args()
    grid = [(50, 1), (50, 2)] if args.quick else [(50, 1), (50, 2), (100, 2), (200, 2), (1000, 2)]
    steps = round(args.t_final / 1e-3)
    lines = [
        "## The study runner: wall time against plants and workers",
        "",
        f"`python perf/study.py` ({platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"{time.strftime('%Y-%m-%d')}): "
        f"paper_sim1's task cut to {args.t_final:g} s, controllers {', '.join(CONTROLLERS)}, batches of 50 plants, "
        "local processes.",
        "",
        NOTE,
        "",
        "| plants | workers | wall (s) | plant-steps / s |",
        "|---|---|---|---|",
    ]
    for n, w in grid:
        seconds = wall(n, w, args.t_final, args.cache)
        lines.append(f"| {n} | {w} | {seconds:.1f} | {n * steps * len(CONTROLLERS) / seconds:,.0f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    if not args.quick:
        write_section("study", text)
    print(text)


if __name__ == "__main__":
    main()
