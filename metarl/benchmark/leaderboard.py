"""The study's rows as a tidy table, a leaderboard and its figures.

Per plant and scenario, across controllers:

- the oracle holds the plant when its RMS x-tilde over the last RMS window is at most HOLD_TOL (the scenario's
  ``oracle`` row, else its ``oracle_nod``): where even the exact feedforward cannot hold a plant, every controller
  measures the regulator failing, not the adaptation;
- eta = (IAE_cgan_z0 - IAE) / (IAE_cgan_z0 - IAE_oracle_nod) (DESIGN.md, "How adaptation is judged"), NaN where the
  oracle is not better than cgan_z0.

The leaderboard gives, per scenario and controller, the median [distribution-free 95 % CI] of eta, IAE, recovery, CE
and IAR over the plants the oracle holds and the controller kept in the box, and the failure rate: the share of the
scenario's plants where the controller left the box or the oracle itself did not hold.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import torch

from metarl.analysis.metrics import adaptation_efficiency, summarize_median
from metarl.outcomes import HOLD_TOL

HOLD_METRIC = "rms_32_40"  # the last RMS window of the default MetricsConfig
BOARD_METRICS = (
    "eta",
    "IAE",
    "recovery_s",
    "CE",
    "IAR",
    "settle_s",
)  # settle_s: a latent's or an estimate's model within 1.5x the best z after the payload
REFERENCE_ROWS = ("oracle", "oracle_nod", "cgan_z0")  # what eta and the hold are measured against
ETA_TOP = (
    1.2  # the eta strip plot's upper limit: plants above it drawn at it as triangles, a median above it written out
)


def with_eta_and_hold(rows: list[dict], hold_metric: str = HOLD_METRIC) -> list[dict]:
    """The rows with ``eta`` (where the scenario ran cgan_z0 and oracle_nod) and ``oracle_holds`` (where it ran an
    oracle)."""
    by = {}
    for row in rows:
        by.setdefault((row["scenario"], row["plant"]), {})[row["controller"]] = row
    out = []
    for row in rows:
        peers = by[(row["scenario"], row["plant"])]
        row = dict(row)
        z0, oracle = peers.get("cgan_z0"), peers.get("oracle_nod")
        if z0 is not None and oracle is not None:
            row["eta"] = float(
                adaptation_efficiency(torch.tensor(row["IAE"]), torch.tensor(z0["IAE"]), torch.tensor(oracle["IAE"]))
            )
        holder = peers.get("oracle") or peers.get("oracle_nod")
        if holder is not None and hold_metric in holder:
            row["oracle_holds"] = bool(holder[hold_metric] <= HOLD_TOL) and not holder["failed"]
        out.append(row)
    return out


def leaderboard(rows: list[dict]) -> dict:
    """{scenario: {controller: {metric: summarize_median, "plants", "held", "failure_rate"}}} from rows with eta and
    the hold."""
    board: dict = {}
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        for controller in dict.fromkeys(r["controller"] for r in rows if r["scenario"] == scenario):
            cell = [r for r in rows if r["scenario"] == scenario and r["controller"] == controller]
            held = [r.get("oracle_holds", True) for r in cell]
            ok = [r for r, h in zip(cell, held) if h and not r["failed"]]
            entry = {
                "plants": len(cell),
                "held": sum(held),
                "failure_rate": sum(1 for r, h in zip(cell, held) if r["failed"] or not h) / len(cell),
            }
            for metric in BOARD_METRICS:
                values = torch.tensor([r.get(metric, math.nan) for r in ok], dtype=torch.float64)
                entry[metric] = summarize_median(values)
            board.setdefault(scenario, {})[controller] = entry
    return board


def leaderboard_markdown(board: dict, descriptions: dict[str, str] | None = None) -> str:
    lines = [
        "# Leaderboard",
        "",
        "Per scenario and controller: median [95 % CI of the median] over the plants the oracle holds "
        f"(RMS x̃ ≤ {HOLD_TOL} rad over [32, 40] s) and the controller kept in the box; failure: the share of the "
        "scenario's plants "
        "where it left the box or the oracle itself did not hold.",
        "",
    ]
    for scenario, cells in board.items():
        lines += [f"## {scenario}", ""]
        if descriptions and descriptions.get(scenario):
            lines += [descriptions[scenario], ""]
        lines += [
            "| controller | " + " | ".join(BOARD_METRICS) + " | failure | held / plants |",
            "|---|" + "---|" * (len(BOARD_METRICS) + 2),
        ]
        for controller, e in sorted(cells.items(), key=lambda kv: _sort_key(kv[1])):
            cells_txt = [_cell(e[m]) for m in BOARD_METRICS]
            lines.append(
                f"| {controller} | "
                + " | ".join(cells_txt)
                + f" | {100 * e['failure_rate']:.0f} % | {e['held']} / {e['plants']} |"
            )
        lines.append("")
    return "\n".join(lines)


def _sort_key(entry: dict) -> float:
    iae = entry["IAE"]["median"]
    return iae if math.isfinite(iae) else math.inf


def _cell(s: dict) -> str:
    if s["n"] == 0 or not math.isfinite(s["median"]) and not math.isinf(s["median"]):
        return "–"
    return f"{s['median']:.3g} [{s['lo']:.3g}, {s['hi']:.3g}]"


def write_rows_csv(rows: list[dict], path: Path) -> None:
    """The rows as CSV (pandas.read_csv reads it): list-valued fields as JSON text; written to a temporary file,
    renamed."""
    import json
    import os

    fields = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in r.items()})
    os.replace(tmp, path)


def plot_leaderboard(rows: list[dict], eta_path: Path, cdf_path: Path) -> None:
    """eta per controller and scenario as a strip plot over the held plants; IAE as CDFs per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    palette = {
        c: plt.cm.tab20(i % 20) for i, c in enumerate(dict.fromkeys(r["controller"] for r in rows))
    }  # one colour per controller, both figures
    cols = min(3, len(scenarios))
    nrows = math.ceil(len(scenarios) / cols)
    for path, kind in ((eta_path, "eta"), (cdf_path, "cdf")):
        fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.6 * nrows), squeeze=False)
        for ax, scenario in zip(axes.flat, scenarios):
            mine = [r for r in rows if r["scenario"] == scenario]
            controllers = [c for c in dict.fromkeys(r["controller"] for r in mine)]
            if kind == "eta":
                shown = [c for c in controllers if c not in REFERENCE_ROWS]
                for i, c in enumerate(shown):
                    v = [
                        r["eta"]
                        for r in mine
                        if r["controller"] == c
                        and r.get("oracle_holds", True)
                        and not r["failed"]
                        and math.isfinite(r.get("eta", math.nan))
                    ]
                    jitter = [float(j) for j in torch.linspace(-0.18, 0.18, max(len(v), 1))[: len(v)]]
                    line = ax.plot(
                        [i + j for j, x in zip(jitter, v) if x <= ETA_TOP],
                        [x for x in v if x <= ETA_TOP],
                        "o",
                        ms=3,
                        alpha=0.6,
                        color=palette[c],
                    )[0]
                    above = [i + j for j, x in zip(jitter, v) if x > ETA_TOP]
                    if above:  # beyond the axis (eta > 1: better than the feedforward bound): at its top, as triangles
                        ax.plot(above, [ETA_TOP - 0.05] * len(above), "^", ms=4, alpha=0.6, color=line.get_color())
                    if v:
                        med = summarize_median(torch.tensor(v))[
                            "median"
                        ]  # the leaderboard's median (torch's is the lower of two)
                        ax.plot([i - 0.3, i + 0.3], [min(med, ETA_TOP - 0.05)] * 2, "k-", lw=2)
                        if med > ETA_TOP:
                            ax.annotate(
                                f"{med:.1f}",
                                (i, ETA_TOP - 0.05),
                                textcoords="offset points",
                                xytext=(0, -12),
                                ha="center",
                                fontsize=7,
                            )
                ax.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=8)
                ax.axhline(0.0, color="0.6", lw=0.8)
                ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
                ax.set_ylabel("eta (held plants; median: bar)")
                lo = min([r.get("eta", 0.0) for r in mine if math.isfinite(r.get("eta", math.nan))] + [-0.5])
                ax.set_ylim(max(lo, -3.0) - 0.1, ETA_TOP)
            else:
                for c in controllers:
                    v = sorted(
                        r["IAE"]
                        for r in mine
                        if r["controller"] == c and not r["failed"] and math.isfinite(r.get("IAE", math.nan))
                    )
                    if v:
                        ax.step(
                            [v[0], *v],
                            [0.0, *((i + 1) / len(v) for i in range(len(v)))],
                            where="post",
                            label=c,
                            color=palette[c],
                        )
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
                ax.set_xlabel("IAE (plants kept in the box)")
                ax.set_ylabel("fraction of plants")
                ax.legend(fontsize=7)
            ax.set_title(scenario, fontsize=10)
        for ax in list(axes.flat)[len(scenarios) :]:
            ax.axis("off")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
