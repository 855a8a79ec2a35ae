"""Figures of the paper's kind (F_Result_x, F_Result_u) from closed-loop logs."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from metarl import keys  # noqa: E402

STYLES = {
    "baseline": dict(color="tab:green", ls="-"),
    "direct": dict(color="tab:blue", ls="--"),
    "indirect": dict(color="tab:purple", ls="--"),
    "rise": dict(color="tab:orange", ls="-."),
    "oracle": dict(color="tab:gray", ls=":"),
}


def _save(fig, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    os.replace(tmp, path)


def plot_tracking(logs: dict, path, plant: int = 0, title: str = "", events: dict | None = None, window: tuple[float, float] | None = None) -> None:
    """Joint positions of each controller against x_d (Fig. F_Result_x), one panel per joint."""
    _plot(logs, path, plant, title, events, window, keys.POS, "x_{} (rad)", reference=True)


def plot_controls(logs: dict, path, plant: int = 0, title: str = "", events: dict | None = None, window: tuple[float, float] | None = None) -> None:
    """Applied torques of each controller (Fig. F_Result_u), one panel per joint."""
    _plot(logs, path, plant, title, events, window, keys.ACTION, "u_{} (N m)", reference=False)


def _plot(logs, path, plant, title, events, window, key, ylabel, reference):
    first = next(iter(logs.values()))
    n = first.get(key).shape[-1]
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        for name, log in logs.items():
            t = log.get(keys.TIME)[plant, :, 0].numpy()
            sl = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
            ax.plot(t[sl], log.get(key)[plant, :, j].numpy()[sl], lw=1.0, label=name, **STYLES.get(name, {}))
        if reference:
            t = first.get(keys.TIME)[plant, :, 0].numpy()
            sl = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
            ax.plot(t[sl], first.get(keys.REF_POS)[plant, :, j].numpy()[sl], color="k", lw=0.8, alpha=0.6, label="desired")
        for label, te in (events or {}).items():
            ax.axvline(te, color="r", lw=0.8, ls=":")
            if j == 0:
                ax.text(te, ax.get_ylim()[1], f" {label}", color="r", va="top", fontsize=8)
        ax.set_ylabel(ylabel.format(j + 1))
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[-1, 0].set_xlabel("t (s)")
    if title:
        fig.suptitle(title, y=0.995)
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.955), fontsize=9, ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.91))
    _save(fig, path)
