"""The benchmark: named scenarios (metarl/conf/scenario), a study runner over controllers x scenarios x plants that
resumes after a kill and scales out on Ray, and a leaderboard (``python recipes/benchmark.py``; docs/benchmark.md)."""

from pathlib import Path

from metarl.analysis.metrics import write_json
from metarl.benchmark.leaderboard import (
    leaderboard,
    leaderboard_markdown,
    plot_leaderboard,
    with_eta_and_hold,
    write_rows_csv,
)
from metarl.benchmark.plan import DEFAULT_CONTROLLERS, StudyConfig, plan_study
from metarl.benchmark.scenarios import ScenarioConfig, load_scenario, scenario_env_config, scenario_names
from metarl.benchmark.study import Job, run_job, run_study

__all__ = [
    "DEFAULT_CONTROLLERS",
    "Job",
    "ScenarioConfig",
    "StudyConfig",
    "leaderboard",
    "leaderboard_markdown",
    "load_scenario",
    "plan_study",
    "plot_leaderboard",
    "run_job",
    "run_study",
    "scenario_env_config",
    "scenario_names",
    "with_eta_and_hold",
    "write_results",
    "write_rows_csv",
]


def write_results(rows: list[dict], out, descriptions: dict[str, str] | None = None) -> str:
    """rows.csv, leaderboard.md / .json, F_eta.png and F_iae_cdf.png in ``out``; returns the leaderboard's text."""
    out = Path(out)
    rows = with_eta_and_hold(rows)
    write_rows_csv(rows, out / "rows.csv")
    board = leaderboard(rows)
    text = leaderboard_markdown(board, descriptions)
    (out / "leaderboard.md").write_text(text)
    write_json(board, out / "leaderboard.json")
    plot_leaderboard(rows, out / "F_eta.png", out / "F_iae_cdf.png")
    return text
