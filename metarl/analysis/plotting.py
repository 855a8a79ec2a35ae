"""Figures of the paper's kind (F_Result_x, F_Result_u) from closed-loop logs."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import matplotlib

if "ipykernel" not in sys.modules:  # files only (headless); in a notebook its own backend draws inline
    matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from metarl import keys  # noqa: E402

STYLES = {
    "baseline": dict(color="tab:green", ls="-"),
    "direct": dict(color="tab:blue", ls="-"),
    "direct_nominal": dict(color="navy", ls="-."),
    "direct_paper": dict(color="tab:brown", ls="--"),
    "oracle_nod": dict(color="k", ls=":"),
    "indirect": dict(color="tab:purple", ls="--"),
    "rise": dict(color="tab:orange", ls="-."),
    "oracle": dict(color="tab:gray", ls=":"),
    "cgan_z0": dict(color="tab:cyan", ls="--"),
    "cgan_best": dict(color="tab:red", ls="--"),
    "cgan_nominal": dict(color="tab:olive", ls=":"),
    "cgan_ideal": dict(color="tab:pink", ls=":"),
    "sac": dict(color="tab:olive", ls="-"),
    "rl2": dict(color="m", ls="-."),
}


def save_figure(fig, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    os.replace(tmp, path)


def plot_tracking(
    logs: dict,
    path,
    plant: int = 0,
    title: str = "",
    events: dict | None = None,
    window: tuple[float, float] | None = None,
) -> None:
    """Joint positions of each controller against x_d (Fig. F_Result_x), one panel per joint."""
    _plot(logs, path, plant, title, events, window, keys.POS, "x_{} (rad)", reference=True)


def plot_controls(
    logs: dict,
    path,
    plant: int = 0,
    title: str = "",
    events: dict | None = None,
    window: tuple[float, float] | None = None,
) -> None:
    """Applied torques of each controller (Fig. F_Result_u), one panel per joint."""
    _plot(logs, path, plant, title, events, window, keys.ACTION, "u_{} (N m)", reference=False)


def plot_tracking_error(
    logs: dict, path, joint: int = 0, plant: int = 0, title: str = "", events: dict | None = None, degrees: bool = True
) -> None:
    """The tracking error x - x_d of one joint for each controller (deg by default), on one axis."""
    fig, ax = plt.subplots(1, 1, figsize=(10, 3.2))
    for name, log in logs.items():
        t = log.get(keys.TIME)[plant, :, 0].numpy()
        err = (log.get(keys.POS) - log.get(keys.REF_POS))[plant, :, joint]
        ax.plot(
            t, (err.numpy() * 180 / math.pi) if degrees else err.numpy(), lw=1.0, label=name, **STYLES.get(name, {})
        )
    for label, te in (events or {}).items():
        ax.axvline(te, color="r", lw=0.8, ls=":")
        ax.text(te, 1.0, f" {label}", color="r", fontsize=8, va="top", transform=ax.get_xaxis_transform())
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"x_{joint + 1} - x_d,{joint + 1} ({'deg' if degrees else 'rad'})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, ncol=len(logs), frameon=False)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)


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
            ax.plot(
                t[sl], first.get(keys.REF_POS)[plant, :, j].numpy()[sl], color="k", lw=0.8, alpha=0.6, label="desired"
            )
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
    fig.legend(
        handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.955), fontsize=9, ncol=len(labels), frameon=False
    )
    fig.tight_layout(rect=(0, 0, 1, 0.91))
    save_figure(fig, path)


def plot_cgan_diagnostics(history: dict, d_real, d_fake, tsne_real, tsne_fake, t, u_real, u_fake, path) -> None:
    """The four panels of Fig. F_CGAN for one label.

    (a) D on held-out real and on generated C_uss, (b) the G and D losses against log 2,
    (c) t-SNE of real and generated C_uss (per joint), (d) u_ss(t) over a period, real vs generated.
    ``tsne_*``: (N, n_dof, 2) embeddings; ``u_*``: (N, S, n_dof) samples at times ``t`` (S,).
    """
    import math

    import numpy as np

    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    bins = np.linspace(0, 1, 41)
    ax[0, 0].hist(np.asarray(d_real), bins=bins, color="tab:green", alpha=0.5, label="real (held out)")
    ax[0, 0].hist(np.asarray(d_fake), bins=bins, color="tab:blue", alpha=0.5, label="generated")
    ax[0, 0].axvline(0.5, color="k", lw=0.8, ls="--")
    ax[0, 0].set(xlabel="D(C_uss | C_xd, ω)", ylabel="count", title="(a) discriminator output")
    ax[0, 0].legend(fontsize=8)
    w = max(1, len(history["loss_generator"]) // 200)
    smooth = lambda v: np.convolve(np.asarray(v), np.ones(w) / w, mode="valid")  # noqa: E731
    g_key = "loss_adversarial" if "loss_adversarial" in history else "loss_generator"  # the GAN term alone
    ax[0, 1].plot(smooth(history[g_key]), color="tab:blue", lw=1, label="generator")
    ax[0, 1].plot(smooth(history["loss_discriminator"]), color="tab:red", lw=1, label="discriminator")
    ax[0, 1].axhline(math.log(2), color="k", lw=0.8, ls="--", label="log 2")
    ax[0, 1].set(xlabel="step", ylabel="loss", title="(b) losses (moving average)")
    ax[0, 1].legend(fontsize=8)
    colors = [("tab:blue", "tab:cyan"), ("purple", "tab:green")]
    for j in range(tsne_real.shape[1]):
        cr, cf = colors[j % 2]
        ax[1, 0].scatter(tsne_real[:, j, 0], tsne_real[:, j, 1], s=4, color=cr, alpha=0.6, label=f"real u_ss{j + 1}")
        ax[1, 0].scatter(
            tsne_fake[:, j, 0], tsne_fake[:, j, 1], s=4, color=cf, alpha=0.6, label=f"generated u_ss{j + 1}"
        )
    ax[1, 0].set(title="(c) t-SNE of C_uss", xticks=[], yticks=[])
    ax[1, 0].legend(fontsize=7, markerscale=3)
    for j in range(u_real.shape[-1]):
        ax[1, 1].plot(t, np.asarray(u_real[:, :, j]).T, color="tab:green", alpha=0.08, lw=0.8)
        ax[1, 1].plot(t, np.asarray(u_fake[:, :, j]).T, color="tab:blue", alpha=0.08, lw=0.8)
    ax[1, 1].plot([], [], color="tab:green", label="real")
    ax[1, 1].plot([], [], color="tab:blue", label="generated")
    ax[1, 1].set(xlabel="t (s)", ylabel="u_ss (N m)", title="(d) steady-state control over one period")
    ax[1, 1].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def plot_latent_study(errors: dict, path) -> None:
    """Distributions of the relative coefficient error per l_z: generator (best z) beside PCA.

    ``errors[l_z] = (generator_errors, pca_errors)`` (arrays over held-out plants).
    """
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4.5))
    dims = sorted(errors)
    pos = np.arange(len(dims))
    g = ax.boxplot([errors[d][0] for d in dims], positions=pos - 0.18, widths=0.3, patch_artist=True, showfliers=False)
    p = ax.boxplot([errors[d][1] for d in dims], positions=pos + 0.18, widths=0.3, patch_artist=True, showfliers=False)
    for box in g["boxes"]:
        box.set_facecolor("tab:blue")
    for box in p["boxes"]:
        box.set_facecolor("tab:gray")
    ax.set_xticks(pos, [f"l_z = {d}" for d in dims])
    ax.set_ylabel("|C_uss-hat - C_uss| / |C_uss|")
    ax.set_yscale("log")
    ax.legend([g["boxes"][0], p["boxes"][0]], ["generator, best z", "PCA, rank l_z"], fontsize=9)
    ax.set_title("held-out plants on the default trajectory (boxes: quartiles, whiskers: 1.5 IQR)")
    ax.grid(alpha=0.3, axis="y")
    save_figure(fig, path)


def plot_latent(
    logs: dict, path, plant: int = 0, title: str = "", events: dict | None = None, targets: dict | None = None
) -> None:
    """The latent z(t) of each adaptive controller, one panel per component; ``targets`` maps a
    label to a best z (l_z,) drawn as a dashed level with the time span (t0, t1) it applies to."""
    logs = {name: log for name, log in logs.items() if keys.LATENT_Z in log.keys(True, True)}
    if not logs:
        return
    lz = next(iter(logs.values())).get(keys.LATENT_Z).shape[-1]
    fig, axes = plt.subplots(lz, 1, figsize=(10, 2.4 * lz), sharex=True, squeeze=False)
    for j in range(lz):
        ax = axes[j, 0]
        for name, log in logs.items():
            t = log.get(keys.TIME)[plant, :, 0].numpy()
            ax.plot(t, log.get(keys.LATENT_Z)[plant, :, j].numpy(), lw=1.0, label=name, **STYLES.get(name, {}))
        for k, (label, (z, (t0, t1))) in enumerate((targets or {}).items()):
            ax.hlines(
                float(z[j]), t0, t1, colors="k", linestyles=(0, (2, 2)), lw=1.0, alpha=0.5 + 0.5 * (k % 2), label=label
            )
        for label, te in (events or {}).items():
            ax.axvline(te, color="r", lw=0.8, ls=":")
        ax.set_ylabel(f"z_{j + 1}")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if title:
        fig.suptitle(title, y=0.995)
    fig.legend(
        handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.95), fontsize=9, ncol=len(labels), frameon=False
    )
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    save_figure(fig, path)


def plot_fault_curve(log_fault, log_healthy, det, t_fault: float, path, title: str = "", plant: int = 0) -> None:
    """Fig. F_Fault_Curve: the filtered discriminator verdict against the ideal band, with the
    fault time and the alarm; the same plant without the fault for comparison."""
    fig, ax = plt.subplots(figsize=(10, 4))
    for log, label, style in (
        (log_healthy, "no fault", dict(color="tab:gray", ls="--")),
        (log_fault, "with the fault", dict(color="tab:blue")),
    ):
        t = log.get(keys.TIME)[plant, :, 0].numpy()
        ax.plot(t, log.get(keys.FAULT_SCORE)[plant, :, 0].numpy(), lw=0.6, alpha=0.35, color=style["color"])
        ax.plot(t, log.get(keys.FAULT_FILTERED)[plant, :, 0].numpy(), lw=1.4, label=f"filtered D, {label}", **style)
    ax.axhspan(det.band[0], det.band[1], color="tab:green", alpha=0.12, label=f"ideal band {det.band}")
    ax.axvline(t_fault, color="r", lw=0.9, ls=":", label=f"fault at {t_fault:g} s")
    ax.axvline(det.arm_time, color="k", lw=0.7, ls=":", alpha=0.6, label=f"armed at {det.arm_time:g} s")
    alarm = float(log_fault.get(keys.FAULT_TIME)[plant, -1, 0])
    if alarm < float("inf"):
        ax.axvline(alarm, color="tab:red", lw=1.2, label=f"alarm at {alarm:.2f} s")
    ax.set(xlabel="t (s)", ylabel="D(C_u | C_xd, ω)", title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    save_figure(fig, path)


def plot_fault_roc(roc: dict, half_width: float, path) -> None:
    """(a) ROC of the paper's band over its half-width: false-alarm rate on the healthy plants
    against the detection rate of each fault case; then, per centre mode, both rates against
    the half-width (a noise-free healthy loop settles to a constant verdict, so with the learned
    centre the false-alarm rate can stay 0 at every width: its ROC degenerates to a line)."""
    import numpy as np

    modes = list(roc)
    fig, axes = plt.subplots(1, 1 + len(modes), figsize=(5.5 * (1 + len(modes)), 4.8), squeeze=False)
    axes = axes[0]
    if "band" in roc:
        curves = roc["band"]
        h, fa = np.asarray(curves["half_width"]), np.asarray(curves["false_alarm"]["healthy"])
        i = int(np.abs(h - half_width).argmin())
        for case, det in curves["detection"].items():
            (line,) = axes[0].plot(fa, det, lw=1.2, label=case)
            axes[0].plot(fa[i], det[i], "o", color=line.get_color(), ms=4)
        axes[0].plot([0, 1], [0, 1], color="k", lw=0.7, ls=":")
        axes[0].set(
            xlim=(-0.02, 1.02),
            ylim=(-0.02, 1.02),
            xlabel="false-alarm rate (healthy plants)",
            ylabel="detection rate",
            title=f"(a) ROC, the paper's band (dots: half-width {half_width:g})",
        )
        axes[0].legend(fontsize=7, loc="lower right")
    for ax, center, letter in zip(axes[1:], modes, "bcd"):
        curves = roc[center]
        h = np.asarray(curves["half_width"])
        for case, det in curves["detection"].items():
            ax.plot(h, det, lw=1.1, label=case)
        ax.plot(h, curves["false_alarm"]["healthy"], color="k", lw=1.8, label="false alarm (healthy)")
        ax.axvline(half_width, color="k", lw=0.7, ls=":")
        ax.set(
            xlim=(0, h.max()),
            ylim=(-0.02, 1.02),
            xlabel="band half-width",
            ylabel="rate",
            title=f"({letter}) center = {center}",
        )
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


def plot_fault_scores(traces: dict, det, t_fault: float, path) -> None:
    """The study's filtered verdicts over time: (a) the healthy plants (median, 5-95 %) against
    the band; (b) each case's change from the plant's own verdict at the arming time (median,
    25-75 %): which faults move the discriminator, and how far."""
    import numpy as np

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.5))
    for name, (filtered, t) in traces.items():
        f, tt = filtered.numpy(), t.numpy()
        arm = int(np.abs(tt - det.arm_time).argmin())
        if name == "healthy":
            lo, med, hi = np.quantile(f, [0.05, 0.5, 0.95], axis=0)
            ax0.plot(tt, med, color="k", lw=1.3, label="healthy: median")
            ax0.fill_between(tt, lo, hi, color="k", alpha=0.15, label="healthy: 5-95 %")
        change = f - f[:, arm : arm + 1]
        lo, med, hi = np.quantile(change[:, arm:], [0.25, 0.5, 0.75], axis=0)
        (line,) = ax1.plot(
            tt[arm:], med, lw=1.4 if name == "healthy" else 1.0, label=name, color="k" if name == "healthy" else None
        )
        ax1.fill_between(tt[arm:], lo, hi, color=line.get_color(), alpha=0.12)
    ax0.axhspan(det.band[0], det.band[1], color="tab:green", alpha=0.12, label=f"band {det.band}")
    ax0.set(xlabel="t (s)", ylabel="filtered D", title="(a) healthy plants within the training range", ylim=(0, 1))
    ax0.legend(fontsize=8, loc="lower right")
    half = 0.5 * (det.band[1] - det.band[0])
    ax1.axhspan(-half, half, color="tab:green", alpha=0.12)
    ax1.set(
        xlabel="t (s)",
        ylabel=f"filtered D - filtered D({det.arm_time:g} s)",
        title="(b) change since the arming time (median, 25-75 %)",
    )
    for ax in (ax0, ax1):
        ax.axvline(t_fault, color="r", lw=0.9, ls=":")
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=8, ncol=2, loc="upper left")
    fig.tight_layout()
    save_figure(fig, path)


def plot_activations(
    log, columns: list[int], names: list[str], path, plant: int = 0, title: str = "", events: dict | None = None
) -> None:
    """Muscle activations over time (Figs. F_FE_Flex, F_FE_Ext): one line per muscle of ``columns``."""
    fig, ax = plt.subplots(figsize=(10, 4))
    t = log.get(keys.TIME)[plant, :, 0].numpy()
    act = log.get(("muscle", "activation"))[plant].numpy()
    cmap = plt.get_cmap("viridis")
    for k, (col, name) in enumerate(zip(columns, names)):
        ax.plot(
            t, act[:, col], lw=0.9, color=cmap(k / max(1, len(columns) - 1)), label=name if len(columns) <= 12 else None
        )
    for label, te in (events or {}).items():
        ax.axvline(te, color="r", lw=0.8, ls=":")
        ax.text(te, 1.02, f" {label}", color="r", va="bottom", fontsize=8)
    ax.set(xlabel="t (s)", ylabel="activation", ylim=(-0.02, 1.05), title=f"{title} ({len(columns)} muscles)")
    ax.grid(alpha=0.3)
    if len(columns) <= 12:
        ax.legend(fontsize=7, ncol=4, loc="upper right")
    fig.tight_layout()
    save_figure(fig, path)


def plot_marker_paths(tracked, desired, names: list[str], path, title: str = "") -> None:
    """Fig. F_OSC_Mark: marker paths in 3-D, tracked (solid) and desired (dashed); (T, k, 3) arrays in m."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for j, name in enumerate(names):
        c = colors[j % len(colors)]
        ax.plot(*tracked[:, j].T, color=c, lw=1.4, label=f"{name} tracked")
        ax.plot(*desired[:, j].T, color=c, lw=1.0, ls="--", label=f"{name} desired")
        ax.scatter(*tracked[0, j], color=c, marker="o", s=20)
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def plot_critic_gradient(studies: dict, path) -> None:
    """The paper's critic's dV-hat/dz against the twin plants' -dJ_period/dz (both scaled to unit norm per
    time), one row per run, one column per latent component, and their direction cosine over time."""
    lz = next(iter(studies.values()))["critic"].shape[-1]
    fig, axes = plt.subplots(len(studies), lz + 1, figsize=(4.2 * (lz + 1), 2.8 * len(studies)), squeeze=False)
    for i, (label, s) in enumerate(studies.items()):
        t = s["t"].numpy()
        crit = s["critic"] / s["critic"].norm(dim=-1, keepdim=True).clamp(min=1e-300)
        fd = s["fd"] / s["fd"].norm(dim=-1, keepdim=True).clamp(min=1e-300)
        for j in range(lz):
            ax = axes[i, j]
            ax.plot(t, crit[:, j].numpy(), "o-", color="tab:brown", lw=1.0, label="critic dV/dz (unit)")
            ax.plot(t, fd[:, j].numpy(), "s--", color="k", lw=1.0, label="-dJ_period/dz, twin plants (unit)")
            ax.axhline(0, color="gray", lw=0.5)
            ax.set_ylim(-1.1, 1.1)
            ax.set_title(f"{label}: z_{j + 1}", fontsize=9)
            ax.grid(alpha=0.3)
        ax = axes[i, lz]
        ax.plot(t, s["cosine"].numpy(), "o-", color="tab:blue", lw=1.0)
        ax.axhline(0, color="gray", lw=0.5)
        ax.set_ylim(-1.05, 1.05)
        ax.set_title(f"{label}: direction cosine", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=7, frameon=False)
    fig.tight_layout()
    save_figure(fig, path)


def plot_latent_size(study: dict, path) -> None:
    """The l_z study (recipes/latent_size.py): per l_z the medians with their 95 % CIs as error bars.
    ``study[l_z][row]`` = {"median", "lo", "hi"} with rows best_z_error/<kind>, pca_bound/<kind>,
    <sim>/<controller>/<metric>."""
    import numpy as np

    dims = sorted(study)
    panels = [
        (
            "best-z error / PCA bound",
            [
                ("best_z_error/tuned", "generator, tuned ref"),
                ("pca_bound/tuned", "PCA rank l_z, tuned ref"),
                ("best_z_error/held_out", "generator, held-out refs"),
                ("pca_bound/held_out", "PCA, held-out refs"),
            ],
            True,
        ),
        (
            "eta (sim1 / sim2)",
            [
                ("sim1/cgan_ideal/eta", "cgan_ideal sim1"),
                ("sim1/direct/eta", "direct sim1"),
                ("sim2/direct/eta", "direct sim2"),
                ("sim1/indirect/eta", "indirect sim1"),
                ("sim2/indirect/eta", "indirect sim2"),
            ],
            False,
        ),
        (
            "s after the payload",
            [
                ("sim1/cgan_ideal/recovery_s", "cgan_ideal recovery"),
                ("sim1/direct/settle_s", "direct: Gen(z) within 1.5x best"),
                ("sim1/indirect/settle_s", "indirect: Gen(z) within 1.5x best"),
            ],
            False,
        ),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(15, 4.2))
    for ax, (ylabel, rows, log_y) in zip(axes, panels):
        for k, (row, label) in enumerate(rows):
            cells = [study[d].get(row) for d in dims]
            if all(c is None for c in cells):
                continue
            x = np.arange(len(dims)) + (k - (len(rows) - 1) / 2) * 0.08
            med = np.array([np.nan if c is None else c["median"] for c in cells])
            lo = np.array([np.nan if c is None else c["lo"] for c in cells])
            hi = np.array([np.nan if c is None else c["hi"] for c in cells])
            shown = np.where(np.isfinite(med), med, np.nan)
            err = np.vstack([np.clip(shown - lo, 0, None), np.clip(hi - shown, 0, None)])
            err = np.where(np.isfinite(err), err, 0.0)
            ax.errorbar(x, shown, yerr=err, marker="o", ms=4, capsize=3, lw=1.0, label=label)
        ax.set_xticks(np.arange(len(dims)), [f"l_z = {d}" for d in dims])
        ax.set_ylabel(ylabel)
        if log_y:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(
        "How large the latent must be: medians [95 % CI] over the plants the oracle holds (recovery/settle: inf not "
        "drawn)"
    )
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    save_figure(fig, path)


def plot_meta_learning_curve(curve: dict, path) -> None:
    """The meta-trained generator's learning curve: the rollouts' IAE per step and the validation IAE (the kept step
    marked), beside the CGAN's generator loss and the discriminator's mean output on real and generated samples."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    a.plot(curve["step"], curve["train_iae"], color="tab:blue", alpha=0.5, lw=1, label="training rollouts")
    a.plot(curve["val_step"], curve["val_iae"], "o-", color="k", label="validation (fixed draw)")
    best = min(range(len(curve["val_iae"])), key=curve["val_iae"].__getitem__)
    a.plot([curve["val_step"][best]], [curve["val_iae"][best]], "*", color="tab:red", ms=14, label="kept")
    a.set(xlabel="Adam step", ylabel="IAE per plant (rad s)", title="tracking cost through the adaptive closed loop")
    a.legend(fontsize=8)
    b.plot(curve["step"], curve["loss_generator"], color="tab:green", label="CGAN generator loss")
    b.set(xlabel="Adam step", ylabel="loss")
    b2 = b.twinx()
    b2.plot(curve["step"], curve["d_real"], color="tab:purple", ls="--", label="D(real)")
    b2.plot(curve["step"], curve["d_fake"], color="tab:orange", ls="--", label="D(generated)")
    b2.axhline(0.5, color="gray", lw=0.5)
    b2.set_ylabel("discriminator output")
    lines = b.get_legend_handles_labels(), b2.get_legend_handles_labels()
    b.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], fontsize=8)
    b.set_title("the CGAN's own losses (the regulariser)")
    save_figure(fig, path)


def plot_encoder_quality(runs: dict, path) -> None:
    """The FourierEncoder on sampled references: the coefficients' error against the designed description and omega(t)
    against the reference's own, one line per run (``runs``: label -> dict of t, error, omega, omega_true as arrays)."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    for i, (label, r) in enumerate(runs.items()):
        color = f"C{i}"
        a.semilogy(r["t"], r["error"], color=color, lw=1, label=label)
        b.plot(r["t"], r["omega"], color=color, lw=1, label=f"{label}: encoder")
        b.plot(r["t"], r["omega_true"], color=color, lw=1, ls=":", label=f"{label}: the reference's")
    a.set(xlabel="t (s)", ylabel="relative error", title="C_xd(t) against the designed description (phase-free)")
    a.axhline(0.02, color="gray", lw=0.5)
    a.legend(fontsize=8)
    b.set(xlabel="t (s)", ylabel="omega (rad/s)", title="the oscillator's frequency")
    b.legend(fontsize=7)
    save_figure(fig, path)
