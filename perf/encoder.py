"""The FourierEncoder's cost (eq3.13): the module alone per plant-step, and the CGAN controllers' closed loop with the
reference encoded online against the same loop reading the designed description.

    python perf/encoder.py            # rewrites its section of PERFORMANCE.md
    python perf/encoder.py --quick    # fewer steps, prints only

Per plant-step = wall time / (B x control steps), the median of three runs after a warm-up. The encoder alone: one
oscillator step and the absolute-frame coefficients for B plants of the 2-DoF arm (one harmonic). The closed loops run
the module chain (the encoder has no fused form: ``engine=auto`` falls back to it) on a recording of the paper's
reference at 100 Hz (``env.reference.recording``), encoded or given as its design (``source=designed``); an encoded
reference changes the CGAN's label every period, so the generator is evaluated every period instead of once.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import torch  # noqa: E402
from closed_loop import gains_for  # noqa: E402  (perf/closed_loop.py, beside this script)
from report import median_rate, record_headline, write_section  # noqa: E402

from metarl.envs import RecordingConfig, TrackedReferenceConfig, TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.loop.controllers import make_closed_loop  # noqa: E402
from metarl.loop.rollout import run_closed_loop  # noqa: E402
from metarl.modules.fourier_encoder import FourierEncoder, FourierEncoderConfig  # noqa: E402

BATCHES = (1, 64, 1024)
CONTROLLERS = ("cgan_z0", "direct")


def encoder_rate(batch: int, steps: int) -> float:
    """Plant-steps/s of the encoder module alone (its state carried from step to step)."""
    cfg = FourierEncoderConfig()
    enc = FourierEncoder(cfg, 1e-3)
    f64 = torch.float64
    x_d = torch.randn(batch, 2, dtype=f64)

    def run():
        phi, omega = torch.zeros(batch, 1, dtype=f64), torch.full((batch, 1), cfg.omega0, dtype=f64)
        alpha, beta = torch.zeros(batch, 2, 2, dtype=f64), torch.zeros(batch, 2, 1, dtype=f64)
        with torch.no_grad():
            for k in range(steps):
                out = enc(torch.full((batch, 1), k * 1e-3, dtype=f64), x_d, phi, omega, alpha, beta)
                phi, omega, alpha, beta = out.next_phi, out.next_omega, out.next_alpha, out.next_beta

    return median_rate(run, batch * steps)


def loop_rate(controller: str, batch: int, steps: int, source: str) -> float:
    ref = TrackedReferenceConfig(recording=RecordingConfig(rate_hz=100.0), source=source)
    env = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0, reference=ref)
    )
    loop, policy = make_closed_loop(controller, env, gains_for(controller), progress=False)
    return median_rate(lambda: run_closed_loop(loop, policy, progress=False), batch * steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps; print, do not rewrite PERFORMANCE.md")
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps = {1: 2000, 64: 1000, 1024: 200} if not args.quick else {1: 300, 64: 200, 1024: 50}
    alone = {B: encoder_rate(B, steps[B]) for B in BATCHES}
    loops = {
        (c, B, s): loop_rate(c, B, 2500 if not args.quick else 300, s)
        for c in CONTROLLERS
        for B in (1, 64)
        for s in ("designed", "encoder")
    }
    lines = [
        "## The FourierEncoder's cost",
        "",
        f"`python perf/encoder.py` on {platform.machine()}, torch {torch.__version__}, {time.strftime('%Y-%m-%d')}, "
        "one thread. "
        "The encoder alone (one oscillator step and its coefficients, 2 joints, 1 harmonic):",
        "",
        "| B | plant-steps/s | per plant-step |",
        "|---|---|---|",
    ]
    lines += [f"| {B} | {alone[B]:,.0f} | {1e6 / alone[B]:.2f} µs |" for B in BATCHES]
    lines += [
        "",
        "The module chain on a 100 Hz recording of the paper's reference, designed description against encoded (the "
        "encoder at "
        "the head of the chain, the generator evaluated every period since its label moves):",
        "",
        "| controller | B | designed (plant-steps/s) | encoded (plant-steps/s) | encoded ÷ designed |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {c} | {B} | {loops[c, B, 'designed']:,.0f} | {loops[c, B, 'encoder']:,.0f} | "
        f"{loops[c, B, 'encoder'] / loops[c, B, 'designed']:.2f} |"
        for c in CONTROLLERS
        for B in (1, 64)
    ]
    text = "\n".join(lines)
    print(text)
    if not args.quick:
        write_section("encoder", text)
        record_headline(
            "encoder",
            [
                {
                    "what": "the FourierEncoder per plant-step, B = 64 (module)",
                    "measured": f"{1e6 / alone[64]:.2f} µs",
                    "target": "–",
                    "verdict": "–",
                }
            ],
        )


if __name__ == "__main__":
    main()
