"""The fused closed loops (metarl/loop/fused): the direct controller's throughput, where its time goes and the generator
refresh; every paper controller's throughput.

    python perf/fused.py            # rewrites the "fused" section of PERFORMANCE.md
    python perf/fused.py --quick    # fewer steps and plants, prints only

Plant-steps/s of ``FusedFeedforwardLoop.run`` (the direct controller with Table 3's gains and the
recipe's cached CGAN, online learning and logging of every step included; torch backend, plants
within +-50 %, 1 ms control period; the median of three runs after a warm-up) at B = 1/64/1024,
beside the module chain's (``run_closed_loop``) at the same B; the split of a B = 1024 step into
the compiled steps and the generator refreshes; and what the refresh interval
(``gains.generator_refresh``, default 10) costs and changes: the rate at B = 1024 and the J_p /
IAE of the 20-plant population of the manipulator recipe against refreshing every period.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import torch  # noqa: E402
from closed_loop import EPISODE_STEPS, closed_loop_rate, gains_for, raw_mujoco_rate  # noqa: E402
from report import median_rate, record_headline, verdict, write_section  # noqa: E402

import metarl.loop.fused.loop as fused_loop_module  # noqa: E402
from metarl.analysis.metrics import MetricsConfig  # noqa: E402
from metarl.envs import TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.envs.events import EventsConfig  # noqa: E402
from metarl.loop.experiment import run_controller, simulation_env_config  # noqa: E402
from metarl.loop.fused import FusedFeedforwardLoop, fused_loop  # noqa: E402
from metarl.modules.cgan import CGAN  # noqa: E402

TARGETS = {1: (EPISODE_STEPS / 4.0, "40 s at 1 kHz in <= 4 s"), 1024: (1e6, ">= 1 M plant-steps/s")}  # issue 4
STEPS = {1: 10_000, 64: 2000, 1024: 400}
CHAIN_STEPS = {1: 1500, 64: 300, 1024: 100}


def fused_loop_for(batch: int, steps: int, refresh: int = 10) -> FusedFeedforwardLoop:
    gains = dataclasses.replace(gains_for("direct_paper"), generator_refresh=refresh)
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0))
    return FusedFeedforwardLoop(env, gains)


def fused_rate(batch: int, steps: int, refresh: int = 10, repeats: int = 3) -> float:
    loop = fused_loop_for(batch, steps, refresh)
    return median_rate(lambda: loop.run(progress=False), batch * steps, repeats)


CONTROLLER_TARGET = (150_000.0, ">= 150 k plant-steps/s at B >= 64")  # issue 26: every paper controller
PAPER_CONTROLLERS = ("rise", "baseline", "cgan_z0", "direct_paper", "indirect")
MEASURED_CONTROLLERS = (
    *PAPER_CONTROLLERS,
    "direct",
    "direct:realized",
    "direct:tracking",
    "direct:tracking_composite",
    "nominal_id",
    "slotine_li",
    "slotine_li_composite",
)  # and our latent laws (direct: its default law; direct:<law>), the classical rows


def controller_rate(name: str, batch: int, steps: int, repeats: int = 3) -> float:
    """Plant-steps/s of controller ``name``'s fused loop (metarl.loop.fused.fused_loop) on B plants, Table 3's gains,
    the payload at half time; the median of ``repeats`` runs after a warm-up. ``direct:<law>``: direct with
    gains.direct.law=<law>."""
    env = TrackingEnv(
        TrackingEnvConfig(
            backend="torch",
            batch_size=batch,
            t_final=steps * 1e-3,
            uncertainty_pct=50.0,
            events=EventsConfig(load_time=steps * 5e-4),
        )
    )
    name, _, law = name.partition(":")
    gains = gains_for(name)
    if law:
        gains = dataclasses.replace(gains, direct=dataclasses.replace(gains.direct, law=law))
    loop = fused_loop(env, gains, name)
    return median_rate(lambda: loop.run(progress=False), batch * steps, repeats)


def controllers_section() -> None:
    """Every paper controller's (and direct's) fused rate at B = 64 and 1024 into the "fused_controllers" section of
    PERFORMANCE.md."""
    rates = {
        (name, batch): controller_rate(name, batch, 4000 if batch == 64 else 1000)
        for name in MEASURED_CONTROLLERS
        for batch in (64, 1024)
    }
    raw = raw_mujoco_rate(200_000)
    lines = [
        "## Every paper controller, fused",
        "",
        f"Measured by `python perf/fused.py --controllers` on {platform.machine()}, {os.cpu_count()} cores, torch "
        f"{torch.__version__}, "
        f"{time.strftime('%Y-%m-%d %H:%M')}; raw MuJoCo `mj_step` {raw:,.0f} steps/s in the same run. "
        "`metarl.loop.fused.fused_loop` of each "
        "(`engine=auto` picks it on the analytic model): Table 3's gains, the recipe's CGAN and indirect adaptor, "
        "plants within "
        "+-50 %, the payload at half time, 4 s at B = 64 and 1 s at B = 1024 (direct's windowed laws step z from 2 s, "
        "at B = 64 only; the tracking laws from 0), "
        "the log of every step; the kernels on numba's "
        f"{os.cpu_count()} threads (a study's worker runs one); the median of three runs after a warm-up.",
        "",
        "| controller | B | plant-steps/s | target | vs target |",
        "|---|---|---|---|---|",
    ]
    headline = []
    for (name, batch), rate in rates.items():
        judged = verdict(rate, CONTROLLER_TARGET[0])
        label = (
            name
            if name in PAPER_CONTROLLERS
            else f"{name} (ours)"
            if name.startswith("direct")
            else f"{name} (classical)"
        )
        lines.append(f"| {label} | {batch} | {rate:,.0f} | {CONTROLLER_TARGET[1]} | {judged} |")
        headline.append(
            {
                "what": f"{name} closed loop, fused, B = {batch}",
                "measured": f"{rate:,.0f} plant-steps/s",
                "target": CONTROLLER_TARGET[1],
                "verdict": judged,
            }
        )
    text = "\n".join(lines) + "\n"
    print(text)
    write_section("fused_controllers", text)
    record_headline("fused_controllers", headline)


def split(batch: int, steps: int) -> dict:
    """ms per control step of a B-plant run in the compiled steps, the generator refreshes and the rest."""
    loop = fused_loop_for(batch, steps)
    loop.run(progress=False)
    spent = {"compiled steps (feedforward_steps)": 0.0, "generator + Jacobian refreshes (torch)": 0.0}
    kernel, generate = fused_loop_module.feedforward_steps, CGAN.generate_with_jacobian

    def timed_kernel(*a):
        t0 = time.perf_counter()
        kernel(*a)
        spent["compiled steps (feedforward_steps)"] += time.perf_counter() - t0

    def timed_generate(self, *a):
        t0 = time.perf_counter()
        out = generate(self, *a)
        spent["generator + Jacobian refreshes (torch)"] += time.perf_counter() - t0
        return out

    fused_loop_module.feedforward_steps, CGAN.generate_with_jacobian = timed_kernel, timed_generate
    try:
        t0 = time.perf_counter()
        loop.run(progress=False)
        whole = time.perf_counter() - t0
    finally:
        fused_loop_module.feedforward_steps, CGAN.generate_with_jacobian = kernel, generate
    spent["the rest (z at the refreshes, the log, Python)"] = whole - sum(spent.values())
    return {k: 1e3 * v / steps for k, v in spent.items()}


def refresh_study(refreshes, plants: int, t_final: float) -> dict:
    """sim -> refresh -> {metric: per-plant tensor} of the direct controller on the recipe's population."""
    out = {}
    gains = gains_for("direct_paper")
    base = TrackingEnvConfig(backend="torch", batch_size=plants, uncertainty_pct=50.0, seed=1, t_final=t_final)
    for sim in ("sim1", "sim2"):
        env_cfg = simulation_env_config(sim, base, load_time=min(22.0, t_final / 2))
        out[sim] = {
            r: run_controller(
                "direct_paper",
                env_cfg,
                dataclasses.replace(gains, generator_refresh=r),
                MetricsConfig(),
                progress=False,
                engine="fused",
            )[1]
            for r in refreshes
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="fewer steps and plants; print, do not write PERFORMANCE.md"
    )
    parser.add_argument(
        "--controllers",
        action="store_true",
        help='only every paper controller\'s rate (the "fused_controllers" section)',
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.controllers:
        controllers_section()
        return
    scale = 0.2 if args.quick else 1.0
    rows = []
    for batch in (1, 64, 1024):
        rate = fused_rate(batch, int(STEPS[batch] * scale))
        chain = closed_loop_rate("torch", batch, max(int(CHAIN_STEPS[batch] * scale), 20), controller="direct_paper")
        rows.append((batch, rate, chain))
        print(f"fused B={batch}: {rate:,.0f} plant-steps/s (module chain {chain:,.0f})", flush=True)
    parts = split(1024, int(STEPS[1024] * scale))
    refreshes = (1, 10, 20, 50)
    rates = {r: fused_rate(1024, int(STEPS[1024] * scale), r) for r in refreshes}
    study = refresh_study(refreshes, 5 if args.quick else 20, 4.0 if args.quick else 40.0)
    raw = raw_mujoco_rate(int(200_000 * scale))
    lines = [
        "## The fused closed loop (direct controller, torch backend)",
        "",
        f"Measured by `python perf/fused.py` on {platform.machine()}, {os.cpu_count()} cores, torch "
        f"{torch.__version__} (2 threads; "
        f"the compiled steps on numba's {os.cpu_count()} threads), {time.strftime('%Y-%m-%d')}. This host's speed in "
        "the same run: raw MuJoCo "
        f"`mj_step` of the manipulator MJCF {raw:,.0f} steps/s. `engine=fused` (metarl/loop/fused) runs the same "
        "closed loop as the "
        "module chain (tested equal to rounding): the direct controller, Table 3's gains, the recipe's cached CGAN "
        "(l_z = 2, "
        "3 x 256 hidden), its generator and Jacobian refreshed every 10 control periods; online learning and the log "
        "of every step "
        "included; the median of three runs after a warm-up.",
        "",
        "| B | fused: plant-steps/s | one 40 s episode (s) | module chain: plant-steps/s | speed-up | target | vs "
        "target |",
        "|---|---|---|---|---|---|---|",
    ]
    headline = []
    for batch, rate, chain in rows:
        target = TARGETS.get(batch)
        wording, judged = ("–", "–") if target is None else (target[1], verdict(rate, target[0]))
        episode = EPISODE_STEPS * batch / rate
        lines.append(
            f"| {batch} | {rate:,.0f} | {episode:.1f} | {chain:,.0f} | {rate / chain:.1f}x | {wording} | {judged} |"
        )
        if target is not None:
            headline.append(
                {
                    "what": f"direct closed loop, fused engine (torch backend), B = {batch}",
                    "measured": f"{rate:,.0f} plant-steps/s ({episode:.1f} s per 40 s episode)",
                    "target": wording,
                    "verdict": judged,
                }
            )
    total = sum(parts.values())
    lines += [
        "",
        f"A B = 1024 step ({total:.2f} ms, {1024 / total * 1e3:,.0f} plant-steps/s in this run), split:",
        "",
        "| part | ms per control step | share |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {v:.3f} | {100 * v / total:.0f} % |" for k, v in parts.items()]
    lines += [
        "",
        "### The generator refresh interval",
        "",
        "The refresh (generator and its l_z tangents, forward mode, float32) costs ~0.4 M multiply-adds per plant: at "
        "B = 1024 it is "
        "one GEMM-bound burst every `generator_refresh` periods, held to first order in z in between "
        "(metarl/modules/cgan_policy.py). "
        "Its rate at B = 1024, and the direct controller's J_p and IAE on the recipe's population "
        f"({'5' if args.quick else '20'} plants "
        "within +-50 %, seed 1, the whole episode) against refreshing every period:",
        "",
        "| generator_refresh | B = 1024 plant-steps/s | sim1 J_p: mean change | sim1 J_p: largest per-plant change | "
        "sim2 J_p: mean change | "
        "sim2 J_p: largest per-plant change | IAE: largest per-plant change (both sims) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in refreshes:
        cells = []
        worst_iae = 0.0
        for sim in ("sim1", "sim2"):
            ref, got = study[sim][1], study[sim][r]
            rel = (got["J_p"] - ref["J_p"]) / ref["J_p"]
            cells += [f"{100 * float(rel.mean()):+.4f} %", f"{100 * float(rel.abs().max()):.4f} %"]
            worst_iae = max(worst_iae, float(((got["IAE"] - ref["IAE"]) / ref["IAE"]).abs().max()))
        lines.append(f"| {r} | {rates[r]:,.0f} | " + " | ".join(cells) + f" | {100 * worst_iae:.4f} % |")
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.quick:
        write_section("fused", text)
        headline.append(
            {
                "what": "raw MuJoCo mj_step of the manipulator MJCF (the host's speed, fused run)",
                "measured": f"{raw:,.0f} steps/s",
                "target": "–",
                "verdict": "–",
            }
        )
        record_headline("fused", headline)


if __name__ == "__main__":
    main()
