"""The indirect controller's EKF: its analytic Jacobian against forward differences, and the whole indirect closed loop.

    python benchmarks/ekf.py            # rewrites the "ekf" section of BENCHMARKS.md and its headline rows
    python benchmarks/ekf.py --quick    # fewer steps, prints only

One EKF step per plant (the state of the oscillator disturbance model: S = 17) in three forms: the torch module
(forward differences, batched), the compiled kernel with forward differences (1 + S model evaluations per plant),
and the compiled kernel with the plant's analytic Jacobian (one evaluation, threads over the plants from 256);
then the indirect closed loop as engine=auto runs it (torch backend, Table 3's gains, the recipe's cached CGAN,
+-50 % plants), plant-steps/s = B x control steps / wall, the median of three runs after a warm-up.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import torch  # noqa: E402

from metarl.envs import TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.loop.fused import compile_laws  # noqa: E402
from metarl.loop.fused.compiled import CompiledEKF  # noqa: E402
from metarl.loop.controllers import make_closed_loop  # noqa: E402
from metarl.loop.rollout import run_closed_loop  # noqa: E402
from metarl.modules.ekf import EKFConfig, EKFIdentifier  # noqa: E402

from closed_loop import gains_for  # noqa: E402  (benchmarks/closed_loop.py: Table 3's gains and the cached CGAN)
from report import median_rate, record_headline, verdict, write_section  # noqa: E402

TARGET = 150_000  # plant-steps/s at B >= 64 (issue 26)


def ekf_rates(batch: int, steps: int) -> dict[str, float]:
    """Plant-EKF-steps per second of each form on one batch of estimates."""
    env = TrackingEnv(TrackingEnvConfig(backend="torch", uncertainty_pct=50.0, batch_size=batch, seed=3))
    ekf = EKFIdentifier(env.plant, env.nominal.expand(batch, -1), EKFConfig(), env.dt)
    S = ekf.cfg.state_size(env.plant.n_dof, ekf.P)
    f64 = torch.float64
    y = 0.3 * torch.ones(batch, 2, dtype=f64)
    mean = torch.cat([y, torch.zeros(batch, 2, dtype=f64), torch.ones(batch, ekf.P, dtype=f64), torch.zeros(batch, S - 4 - ekf.P, dtype=f64)], -1)
    mean[:, -1] = 64.0
    cov, u, init = ekf.P0.expand(batch, -1, -1).clone(), torch.full((batch, 2), 5.0, dtype=f64), torch.zeros(batch, 1, dtype=torch.bool)
    forms = {"torch module (forward differences)": ekf, "compiled, forward differences": CompiledEKF(ekf, analytic=False),
             "compiled, analytic Jacobian": CompiledEKF(ekf)}

    def stepper(form):
        return lambda: [form(y, init, mean, cov, u) for _ in range(steps)]

    return {name: median_rate(stepper(form), batch * steps) for name, form in forms.items()}


def indirect_rate(batch: int, steps: int) -> float:
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0))
    loop, policy = make_closed_loop("indirect", env, gains_for("indirect"))
    compile_laws(policy, batch)  # as engine=auto
    return median_rate(lambda: run_closed_loop(loop, policy, progress=False), batch * steps)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    batches = (1, 64, 1024)
    ekf_steps = {1: 400, 64: 100, 1024: 10} if args.quick else {1: 2000, 64: 300, 1024: 30}
    loop_steps = {1: 300, 64: 100, 1024: 30} if args.quick else {1: 1500, 64: 300, 1024: 100}
    lines = ["## The EKF: analytic Jacobian against forward differences", "",
             f"`python benchmarks/ekf.py` on {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
             f"{time.strftime('%Y-%m-%d')}. {__doc__.split(chr(10) + chr(10))[1].strip()}", "",
             "| B | torch module (plant-steps/s) | compiled, forward differences | compiled, analytic Jacobian | analytic / torch |", "|---|---|---|---|---|"]
    for b in batches:
        r = ekf_rates(b, ekf_steps[b])
        vals = list(r.values())
        lines.append(f"| {b} | {vals[0]:,.0f} | {vals[1]:,.0f} | {vals[2]:,.0f} | {vals[2] / vals[0]:.1f}x |")
        print(lines[-1], flush=True)
    lines += ["", "The indirect closed loop (engine=auto: the analytic EKF at every batch size):", "",
              "| B | plant-steps/s | one 40 s episode (s) | target | vs target |", "|---|---|---|---|---|"]
    headline = []
    for b in batches:
        rate = indirect_rate(b, loop_steps[b])
        target = f">= {TARGET // 1000} k plant-steps/s at B >= 64" if b >= 64 else "–"
        v = verdict(rate, TARGET) if b >= 64 else "–"
        lines.append(f"| {b} | {rate:,.0f} | {b * 40_000 / rate:.1f} | {target} | {v} |")
        print(lines[-1], flush=True)
        if b >= 64:
            headline.append({"what": f"indirect closed loop (analytic EKF), torch, B = {b}", "measured": f"{rate:,.0f} plant-steps/s", "target": target, "verdict": v})
    text = "\n".join(lines) + "\n"
    if not args.quick:
        write_section("ekf", text)
        record_headline("ekf", headline)
    print(text)


if __name__ == "__main__":
    main()
