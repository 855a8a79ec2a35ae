"""Where the adaptive controllers' closed-loop time goes (their throughput is in perf/closed_loop.py).

    python perf/adaptation.py            # rewrites the "adaptation" section of PERFORMANCE.md
    python perf/adaptation.py --quick    # fewer steps, prints only

The direct controller (z from the adaptor -> CGAN policy with its Jacobian -> RISE -> critic,
continuous TD and concurrent-learning replay -> adaptor weights) and the indirect one (EKF ->
adaptor -> CGAN policy -> RISE), one plant within +-50 %, MuJoCo, 1 ms control period, every
step logged, split by cProfile by file. Needs a trained CGAN: the one the manipulator recipe
caches (trained here if absent).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import torch  # noqa: E402
from report import record_headline, write_section  # noqa: E402

from metarl.envs import TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.loop.controllers import make_closed_loop  # noqa: E402
from metarl.loop.rollout import run_closed_loop  # noqa: E402


def profile_shares(gains, controller: str, steps: int) -> list[tuple[str, float]]:
    env = TrackingEnv(TrackingEnvConfig(backend="mujoco", batch_size=1, t_final=steps * 1e-3, uncertainty_pct=50.0))
    loop, policy = make_closed_loop(controller, env, gains)
    prof = cProfile.Profile()
    prof.enable()
    run_closed_loop(loop, policy, progress=False)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = sum(v[2] for v in stats.values())
    per_file: dict[str, float] = {}
    for (f, _, fn), v in stats.items():
        key = Path(f).name if "metarl" in f else ("torch ops (C++)" if f == "~" else "other")
        per_file[key] = per_file.get(key, 0.0) + v[2]
    return sorted(((k, v / total) for k, v in per_file.items()), key=lambda kv: -kv[1])[:6]


def latent_law_costs(cgan_checkpoint: str, batches=(1, 51), blocks: int = 40) -> list[tuple[str, int, float, float]]:
    """(law, B, ms per block update, ms per control period on average) of the direct controller's latent laws: the
    update module stepped alone over ``blocks`` blocks after its window filled, on synthetic periodic signals (the
    paper's reference, 1 ms), timed per call."""
    import math

    from metarl.data.steady_state import pad_harmonics
    from metarl.modules.latent_window import LatentAdaptationConfig, WindowedLatentUpdate, latent_state
    from metarl.training.cgan import load_cgan

    cgan, _ = load_cgan(cgan_checkpoint)
    dt, omega = 1e-3, 2 * math.pi
    rows = []
    for law in ("realized", "composite"):
        for B in batches:
            cfg = LatentAdaptationConfig(law=law, start=0.0)
            update = WindowedLatentUpdate(cfg, cgan, dt, omega)
            state = [torch.zeros(spec.shape, dtype=torch.float64) for spec, _ in latent_state(cgan, B).values()]
            C_xd = torch.tensor([[math.pi / 2, 0.2, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
            label = pad_harmonics(C_xd, cgan.n_x).expand(B, -1, -1)
            om = torch.full((B, 1), omega, dtype=torch.float64)
            block_times, step_times = [], []
            n_steps = update.block * (cfg.window + blocks)
            for k in range(n_steps):
                t = torch.full((B, 1), k * dt, dtype=torch.float64)
                x = torch.cat([0.785 + 0.2 * torch.cos(omega * t), torch.sin(omega * t)], -1)
                u = torch.cat([40 + 30 * torch.cos(omega * t), 10 * torch.sin(omega * t)], -1)
                start = time.perf_counter()
                out = update(t, x, x, u, 0.9 * u, label, om, torch.full((B, 1), k == 0), *state)
                spent = time.perf_counter() - start
                state = list(out)
                if k >= update.block * cfg.window:
                    (block_times if (k + 1) % update.block == 0 else step_times).append(spent)
            per_block = sum(block_times) / len(block_times)
            per_step = (sum(block_times) + sum(step_times)) / (len(block_times) + len(step_times))
            rows.append((law, B, 1e3 * per_block, 1e3 * per_step))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(2)
    from closed_loop import (  # perf/closed_loop.py: the recipe's cached CGAN, the host's speed
        gains_for,
        raw_mujoco_rate,
    )

    gains = gains_for("direct_paper")
    shares = {c: profile_shares(gains, c, 1000 if args.quick else 3000) for c in ("direct_paper", "indirect")}
    raw = raw_mujoco_rate(50_000 if args.quick else 200_000)
    laws = latent_law_costs(gains.cgan_checkpoint, blocks=5 if args.quick else 40)
    base = {B: per_block for law, B, per_block, _ in laws if law == "realized"}
    text = "\n".join(
        [
            "## Adaptive controllers: where the time goes",
            "",
            f"Measured by `python perf/adaptation.py` on {platform.machine()}, torch {torch.__version__} (2 threads), "
            f"{time.strftime('%Y-%m-%d')}. "
            "Their throughput per backend and batch size, beside the targets, is in the closed-loop table above. "
            f"This host's speed in the same run: raw MuJoCo `mj_step` of the manipulator MJCF {raw:,.0f} steps/s (it "
            "has varied 3x between days). "
            "The profiles are of the module chain (engine=modules), torch modules only.",
            "",
            "Where the time goes (cProfile, B = 1, MuJoCo, share of profiled time by file):",
            "",
            *[f"- **{c}**: " + "; ".join(f"{k} {100 * v:.0f} %" for k, v in s) for c, s in shares.items()],
            "",
            "The direct controller's latent laws (`gains.direct.law`), the update module alone after its window filled "
            "(synthetic "
            "periodic signals, the paper's reference at 1 ms; a block = 100 control periods; target: a composite step "
            "<= 1.5x the windowed one):",
            "",
            "| law | plants | ms per block update | ms per control period (mean) | block update / realized's |",
            "|---|---|---|---|---|",
            *[f"| {law} | {B} | {pb:.2f} | {ps:.3f} | {pb / base[B]:.2f} |" for law, B, pb, ps in laws],
            "",
        ]
    )
    if args.quick:
        print(text)
    else:
        write_section("adaptation", text)
        record_headline("adaptation", [])  # profiles only: the adaptive controllers' targets are in closed_loop's rows


if __name__ == "__main__":
    main()
