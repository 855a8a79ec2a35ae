"""Statistics of a population of plants: per-controller summaries (mean +- CI, median [CI]) over the plants, over
those the oracle holds, the plants that left the box, and the paired ratio to the baseline."""

from __future__ import annotations

import math

import torch

from metarl.analysis.metrics import MetricsConfig, summarize, summarize_median
from metarl.outcomes import DIVERGED, HOLD_TOL


def population_results(metrics: MetricsConfig, values_per_sim: dict) -> tuple[dict, dict]:
    """Mean +- 95 % CI and median [95 % CI] over random plants, and each controller's paired per-plant ratio to the
    baseline."""
    results, ratios, raw, medians, diverged, held_medians, held_count = {}, {}, {}, {}, {}, {}, {}
    for sim, values in values_per_sim.items():
        held = oracle_holds(metrics, values_per_sim, sim)
        for name, vals in values.items():
            results[f"{sim}/{name}"] = {m: summarize(v[~torch.isnan(v)]) for m, v in vals.items() if m != DIVERGED}
            medians[f"{sim}/{name}"] = {m: summarize_median(v) for m, v in vals.items() if m != DIVERGED}
            if held is not None:
                held_medians[f"{sim}/{name}"] = {m: summarize_median(v[held]) for m, v in vals.items() if m != DIVERGED}
                held_count[sim] = (int(held.sum()), held.numel())
            raw[f"{sim}/{name}"] = {m: v.tolist() for m, v in vals.items()}
            t = vals.get(DIVERGED)
            if t is not None and bool(torch.isfinite(t).any()):
                plants = torch.isfinite(t).nonzero().flatten().tolist()
                diverged[f"{sim}/{name}"] = {
                    "count": len(plants),
                    "of": t.numel(),
                    "plants": plants,
                    "t": [float(t[i]) for i in plants],
                }
        if "baseline" in values:
            for name, vals in values.items():  # over the plants both kept in the box
                both = ~(torch.isnan(vals["J_p"]) | torch.isnan(values["baseline"]["J_p"]))
                ratios[f"{sim}/{name}"] = {
                    m: summarize((vals[m] / values["baseline"][m])[both]) for m in ("IAE", "CE", "IAR", "J_p")
                }
                below = (vals["J_p"] < values["baseline"]["J_p"])[both].to(torch.float64)
                ratios[f"{sim}/{name}"]["J_p below baseline"] = {
                    "mean": float(below.mean()) if below.numel() else math.nan
                }
    return {
        "summary": results,
        "median": medians,
        "ratio_to_baseline": ratios,
        "per_plant": raw,
        "diverged": diverged,
        "median_held": held_medians,
        "held": held_count,
    }, results


def oracle_holds(metrics: MetricsConfig, values_per_sim: dict, sim: str):
    """(B,) bool: the plants on which the oracle (RISE with the true plant's inverse dynamics and d) holds x near x_d,
    RMS x-tilde <= HOLD_TOL over the last of metrics.rms_windows: the simulation's own ``oracle`` if it ran, else sim1's
    oracle_nod (equal to the oracle when d = 0; the plants are the same in every simulation); None without either. Where
    even the exact feedforward cannot hold a plant, every controller's eta there measures RISE failing, not the
    adaptation."""
    if not metrics.rms_windows:
        return None
    t0, t1 = metrics.rms_windows[-1]
    key = f"rms_{t0:g}_{t1:g}"
    for source in (values_per_sim[sim].get("oracle"), values_per_sim.get("sim1", {}).get("oracle_nod")):
        if source is not None and key in source:
            return source[key] <= HOLD_TOL
    return None


def divergence_text(diverged: dict, n_plants: int) -> str:
    """The population table's account of the plants that left the box: how many and which, per simulation and
    controller."""
    if not diverged:
        return f"\nEvery plant stayed in the box under every controller (statistics over all {n_plants}).\n"
    rows = [
        f"| {col} | {d['count']} of {d['of']} | "
        + ", ".join(f"{p} ({t:.2f} s)" for p, t in zip(d["plants"], d["t"]))
        + " |"
        for col, d in diverged.items()
    ]
    return (
        "\n## Plants that left the box\n\nHeld at rest from then on and left out of that controller's statistics (the "
        "others' are over "
        "the rest; eta and the paired ratios are NaN for them).\n\n| simulation/controller | diverged | plant (time) "
        "|\n|---|---|---|\n" + "\n".join(rows) + "\n"
    )
