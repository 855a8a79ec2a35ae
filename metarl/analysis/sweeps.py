"""Ablation sweeps: the recipes' launcher defaults, and the summary of a sweep's runs.

Every recipe's config is a dataclass registered with Hydra, so a sweep is Hydra's multirun over
its fields; ``recipe_defaults`` makes the joblib launcher (local processes) the default:

    python recipes/manipulator.py -m gains.direct_paper.replay_size=10,50,200 population.seed=1,2,3
    python recipes/manipulator.py -m hydra/launcher=ray_cluster hydra.launcher.ray.init.address=HOST:6379 \
        cgan.model.latent_dim=1,2,4

Then one command collects the metrics of the runs into a table and plots a metric against a
swept field, mean +- 95 % CI over the runs sharing a value (e.g. seeds), or the run's own CI
over its plants when there is one run per value:

    python -m metarl.analysis.sweeps multirun/<date>/<time> --x gains.direct_paper.replay_size \
        --metric metrics/summary/sim1/direct_paper/J_p

writes ``summary.md``, ``summary.csv`` and ``summary_<metric>.png`` into the sweep folder.
A metric is named ``<json file stem>/<path in the file>`` (``--list`` prints them all).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
from pathlib import Path

import yaml
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from metarl.analysis.metrics import summarize
from metarl.analysis.plotting import plt, save_figure
from metarl.plugins import WithPlugins, load_plugins

SUMMARY_SKIP = ("config",)  # top-level parts of a run's JSON that are not results
RAY_ADDRESS_ENV = "RAY_ADDRESS"

os.environ.setdefault(
    "RAY_USAGE_STATS_ENABLED", "0"
)  # no network at run time: Ray's usage report stays off unless the user turns it on


def register_ray_cluster_launcher() -> bool:
    """``hydra/launcher=ray_cluster``: Hydra's Ray launcher joined to a running cluster at
    ``hydra.launcher.ray.init.address`` (default: $RAY_ADDRESS, else ``auto``, the cluster this
    machine belongs to). hydra-ray-launcher's own ``ray`` config sets object_store_memory, which
    ray.init refuses when joining a cluster; this one leaves it to the cluster. False when the
    plugin is not installed (``pip install -e ".[ray]"``)."""
    try:
        from hydra_plugins.hydra_ray_launcher._config import RayConf, RayLauncherConf
    except ImportError:
        return False
    init = {"address": "${oc.env:" + RAY_ADDRESS_ENV + ",auto}", "object_store_memory": None}
    ConfigStore.instance().store(
        group="hydra/launcher", name="ray_cluster", node=RayLauncherConf(ray=RayConf(init=init)), provider="metarl"
    )
    return True


register_ray_cluster_launcher()


def recipe_defaults() -> list:
    """The defaults list of every recipe config: multirun through the joblib launcher."""
    return ["_self_", {"override hydra/launcher": "joblib"}]


def explicit_fields(overrides, group: str) -> frozenset[str]:
    """The fields of the config group ``group`` (e.g. "cgan_data") that command-line ``overrides`` ("key=value",
    Hydra's task overrides, + and ~ prefixes allowed) set: "cgan_data.trajectories.omega_low=5" gives "trajectories"."""
    out = set()
    for item in overrides:
        key = item.split("=", 1)[0].lstrip("+~")
        if key == group:
            return frozenset({"*"})
        if key.startswith(group + "."):
            out.add(key[len(group) + 1 :].split(".", 1)[0])
    return frozenset(out)


RECIPES: dict[str, type] = {}  # every stored recipe's config class, by its config name (docs/config.md lists them)


def store_recipe(name: str, recipe: type) -> None:
    """Register a recipe's config class with Hydra under ``name``, its free-form dicts (e.g. ``env.params``: plant
    parameters by name) open to new keys, so that ``env.params={m2: 5.0}`` and ``env.params.m2=5.0`` both work on the
    command line (a structured config's dict is closed by default); the recipe checks the names (an unknown plant
    parameter is an error). The installed plugins are loaded first (metarl.plugins), so that their scenarios are among
    the defaults; every recipe has ``imports`` (a :class:`WithPlugins`)."""

    if not (isinstance(recipe, type) and issubclass(recipe, WithPlugins)):
        raise TypeError(f"the recipe config {recipe!r} must derive from metarl.plugins.WithPlugins (its imports field)")
    load_plugins()
    RECIPES[name] = recipe
    node = OmegaConf.structured(recipe)
    _open_dicts(node)
    ConfigStore.instance().store(name=name, node=node)


def _open_dicts(node: DictConfig) -> None:
    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig):
            if OmegaConf.get_type(child) is dict:
                OmegaConf.set_struct(child, False)
            else:
                _open_dicts(child)


def config_record(cfg) -> dict:
    """A recipe config as plain data for its results JSON (``dataclasses.asdict``: unlike
    ``OmegaConf.structured`` it needs no type hints, which a recipe class shipped by value to a
    joblib or Ray worker cannot resolve)."""
    import dataclasses

    record = dataclasses.asdict(cfg)
    record.pop("defaults", None)
    return record


def _summarize(values: list) -> dict[str, float]:
    """Mean and Student-t 95 % half-width of plain numbers (metarl.analysis.metrics.summarize)."""
    import torch

    return summarize(torch.tensor([float(v) for v in values], dtype=torch.float64))


def _write_text(path: Path, text: str) -> None:
    """Written to a temporary file and renamed."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _flatten(obj, prefix: str, out: dict) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if prefix.count("/") == 0 and k in SUMMARY_SKIP:
                continue
            _flatten(v, f"{prefix}/{k}", out)
    elif isinstance(obj, list) and obj and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in obj):
        stats = _summarize(obj)  # per-plant values: their mean, and the 95 % CI when there are several
        out[f"{prefix}/mean"] = stats["mean"]
        if stats["n"] > 1:
            out[f"{prefix}/ci95"] = stats["ci95"]
    elif isinstance(obj, list) and obj and all(isinstance(v, dict) for v in obj):
        for i, v in enumerate(obj):  # e.g. one row per studied l_z
            _flatten(v, f"{prefix}/{i}", out)
    elif isinstance(obj, bool):
        out[prefix] = float(obj)
    elif isinstance(obj, (int, float)):
        out[prefix] = float(obj)


def run_metrics(run_dir: Path) -> dict[str, float]:
    """Every numeric leaf of the JSON files a run wrote, keyed ``<file stem>/<path>`` (the config skipped; a list of
    numbers, e.g. per-plant values, becomes ``<path>/mean`` and ``<path>/ci95``; a list of objects
    ``<path>/<index>/...``; other lists are skipped)."""
    out: dict[str, float] = {}
    for path in sorted(run_dir.glob("*.json")):
        try:
            _flatten(json.loads(path.read_text()), path.stem, out)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from None
    return out


def collect(sweep_dir: str | os.PathLike) -> list[dict]:
    """The runs of a Hydra multirun folder: [{"dir", "overrides": {field: value}, "metrics": {...}}], in job order."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"no sweep folder {sweep_dir}")
    runs = []
    for overrides_file in sweep_dir.glob("*/.hydra/overrides.yaml"):
        run_dir = overrides_file.parent.parent
        overrides = {}
        for item in yaml.safe_load(overrides_file.read_text()) or []:
            key, _, value = item.partition("=")
            if not key.startswith("hydra"):
                overrides[key.lstrip("+~")] = value
        metrics = run_metrics(run_dir)
        if metrics:
            runs.append({"dir": run_dir, "overrides": overrides, "metrics": metrics})
    if not runs:
        raise FileNotFoundError(f"no finished runs (a .hydra/overrides.yaml beside a results JSON) under {sweep_dir}")
    return sorted(runs, key=lambda r: int(r["dir"].name) if r["dir"].name.isdigit() else r["dir"].name)


def _value(text: str):
    try:
        return float(text)
    except ValueError:
        return text


def resolve_metric(runs: list[dict], metric: str) -> tuple[str, str | None]:
    """(the mean's key, the CI's key or None): ``metric`` itself, or ``metric/mean`` with ``metric/ci95``."""
    names = set().union(*(r["metrics"] for r in runs))
    if f"{metric}/mean" in names:
        return f"{metric}/mean", (f"{metric}/ci95" if f"{metric}/ci95" in names else None)
    if metric in names:
        return metric, None
    close = sorted(n for n in names if metric.split("/")[-1] in n)[:10]
    raise KeyError(f"no metric {metric!r} in the sweep's runs; similar: {close} (--list prints all)")


def grouped(runs: list[dict], x: str, metric: str) -> dict[tuple, list[tuple[object, float, float, int]]]:
    """{other overrides (a line): [(x value, mean, 95 % CI half-width, runs)]}, the x values sorted.

    Runs that differ only in a seed-like field average into one point (Student t CI over them);
    a single run keeps its own CI over its plants when the metric has one."""
    key, ci_key = resolve_metric(runs, metric)
    if not any(x in r["overrides"] for r in runs):
        raise KeyError(f"{x!r} was not swept; swept fields: {sorted(set().union(*(r['overrides'] for r in runs)))}")
    seedlike = lambda k: k.split(".")[-1] in ("seed", "critic_seed")  # noqa: E731
    varying = {
        k for r in runs for k in r["overrides"] if len({q["overrides"].get(k) for q in runs}) > 1
    }  # fixed fields do not split lines
    lines: dict[tuple, dict] = {}
    for r in runs:
        if key not in r["metrics"] or x not in r["overrides"]:
            continue
        line = tuple(sorted((k, v) for k, v in r["overrides"].items() if k != x and k in varying and not seedlike(k)))
        lines.setdefault(line, {}).setdefault(_value(r["overrides"][x]), []).append(r)
    out = {}
    for line, points in lines.items():
        rows = []
        for xv, members in sorted(points.items(), key=lambda kv: (isinstance(kv[0], str), kv[0])):
            stats = _summarize([m["metrics"][key] for m in members])
            half = (
                stats["ci95"]
                if stats["n"] > 1
                else (members[0]["metrics"].get(ci_key, math.nan) if ci_key else math.nan)
            )
            rows.append((xv, stats["mean"], half, stats["n"]))
        out[line] = rows
    return out


def write_table(runs: list[dict], metrics: list[str], path: Path) -> str:
    """A markdown table (and a CSV beside it) of every run: its overrides and the chosen metrics."""
    every = sorted(set().union(*(r["overrides"] for r in runs)))
    fields = [
        f for f in every if len({r["overrides"].get(f) for r in runs}) > 1
    ]  # the swept ones; the fixed ones go above the table
    fixed = [f"{f}={runs[0]['overrides'][f]}" for f in every if f not in fields]
    keys = [resolve_metric(runs, m) for m in metrics]
    header = ["run", *fields, *(m for m in metrics), *(f"{m} ci95" for m, (_, ci) in zip(metrics, keys) if ci)]
    rows = []
    for r in runs:
        cells = [
            r["dir"].name,
            *(r["overrides"].get(f, "") for f in fields),
            *(r["metrics"].get(k, math.nan) for k, _ in keys),
            *(r["metrics"].get(ci, math.nan) for _, ci in keys if ci),
        ]
        rows.append(cells)
    fmt = lambda v: f"{v:.6g}" if isinstance(v, float) else str(v)  # noqa: E731
    text = "\n".join(
        [
            f"{len(runs)} runs" + (f"; fixed: {' '.join(fixed)}" if fixed else ""),
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
            *("| " + " | ".join(fmt(c) for c in row) + " |" for row in rows),
        ]
    )
    _write_text(path, text + "\n")
    table = io.StringIO(newline="")
    csv.writer(table).writerows([header, *rows])
    _write_text(path.with_suffix(".csv"), table.getvalue())
    return text


def plot_sweep(runs: list[dict], x: str, metric: str, path: Path) -> None:
    """``metric`` against the swept field ``x``: one line per combination of the other swept fields, mean +- 95 % CI."""

    lines = grouped(runs, x, metric)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    categorical = any(isinstance(xv, str) for rows in lines.values() for xv, *_ in rows)
    labels = sorted({str(xv) for rows in lines.values() for xv, *_ in rows}) if categorical else None
    for line, rows in lines.items():
        xs = [labels.index(str(xv)) if categorical else xv for xv, *_ in rows]
        means, halves = [m for _, m, _, _ in rows], [0.0 if math.isnan(h) else h for _, _, h, _ in rows]
        ax.errorbar(xs, means, yerr=halves, marker="o", capsize=4, label=", ".join(f"{k}={v}" for k, v in line) or None)
    if categorical:
        ax.set_xticks(range(len(labels)), labels)
    else:
        ticks = sorted({xv for rows in lines.values() for xv, *_ in rows})
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.set_xlabel(x)
    ax.set_ylabel(metric.split("/", 1)[-1])
    n = sorted({n for rows in lines.values() for *_, n in rows})
    ax.set_title(
        f"{metric.split('/', 1)[-1]} vs {x} (mean ± 95 % CI; {'/'.join(map(str, n))} run(s) per point)", fontsize=9
    )
    if any(line for line in lines):
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m metarl.analysis.sweeps",
        description="Summarise a Hydra sweep's runs: one table, and a metric against a swept field.",
    )
    parser.add_argument("sweep_dir", help="the multirun folder (multirun/<date>/<time>)")
    parser.add_argument(
        "--metric",
        action="append",
        default=[],
        help="<json stem>/<path> of a result, e.g. metrics/summary/sim1/direct_paper/J_p (repeatable)",
    )
    parser.add_argument("--x", help="the swept field to plot the metrics against, e.g. gains.direct_paper.replay_size")
    parser.add_argument("--list", action="store_true", help="print the metric names the runs have and stop")
    args = parser.parse_args(argv)
    runs = collect(args.sweep_dir)
    if args.list:
        print("\n".join(sorted(set().union(*(r["metrics"] for r in runs)))))
        return 0
    if not args.metric:
        parser.error("give at least one --metric (--list prints the names)")
    sweep = Path(args.sweep_dir)
    for m in args.metric:
        resolve_metric(runs, m)  # every name checked before anything is written
    if args.x:
        grouped(runs, args.x, args.metric[0])
    print(write_table(runs, args.metric, sweep / "summary.md"))
    if args.x:
        for m in args.metric:
            plot_sweep(runs, args.x, m, sweep / f"summary_{m.replace('/', '_')}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
