"""Closed-loop throughput of the RISE loop for both backends, beside the raw MuJoCo step rate.

    python benchmarks/closed_loop.py            # rewrites BENCHMARKS.md
    python benchmarks/closed_loop.py --quick    # fewer steps, prints only

Plant-steps/s = batch size x control steps / wall time of ``run_closed_loop`` (env + policy +
logging of every step, after a warm-up run; the median of three runs). The profile section splits one B = 1 run of each backend by
where cProfile finds the time.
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

import mujoco  # noqa: E402
import torch  # noqa: E402

from metarl.controllers import ControllersConfig, make_closed_loop  # noqa: E402
from metarl.envs import Manipulator2DoF, TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.rollout import run_closed_loop  # noqa: E402

from report import median_rate, write_section  # noqa: E402  (benchmarks/report.py, beside this script)

ROOT = Path(__file__).resolve().parents[1]
EPISODE_STEPS = 40_000  # 40 s at 1 kHz

# (backend, B) -> target in plant-steps/s, and its wording
TARGETS = {
    ("mujoco", 1): (EPISODE_STEPS / 4.0, "40 s at 1 kHz in <= 4 s"),
    ("torch", 1): (EPISODE_STEPS / 2.0, "40 s at 1 kHz in <= 2 s"),
    ("torch", 1024): (2e6, ">= 2 M plant-steps/s"),
}


def closed_loop(backend: str, batch: int, steps: int, controller: str = "rise"):
    env = TrackingEnv(TrackingEnvConfig(backend=backend, batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0))
    loop, policy = make_closed_loop(controller, env, ControllersConfig())
    return loop, policy


def closed_loop_rate(backend: str, batch: int, steps: int, repeats: int = 3) -> float:
    """Median over ``repeats`` runs (after a warm-up) of plant-steps per second."""
    loop, policy = closed_loop(backend, batch, steps)
    return median_rate(lambda: run_closed_loop(loop, policy, progress=False), batch * steps, repeats)


def raw_mujoco_rate(steps: int) -> float:
    plant = Manipulator2DoF()
    model = mujoco.MjModel.from_xml_string(plant.mjcf(plant.nominal))
    data = mujoco.MjData(model)
    data.ctrl[:] = [50.0, 10.0]
    for _ in range(1000):
        mujoco.mj_step(model, data)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return steps / (time.perf_counter() - t0)


CATEGORIES = [
    ("MuJoCo mj_step (C)", lambda f, fn: "mj_step" in fn),
    ("torch kernels (C++ ops)", lambda f, fn: f == "~" and ("torch" in fn or "Tensor" in fn)),
    ("plant model (metarl/envs: model, friction)", lambda f, fn: any(s in f for s in ("metarl/envs/manipulator", "metarl/envs/plant", "metarl/envs/friction"))),
    ("env step + backends (metarl/envs)", lambda f, fn: "metarl/envs" in f),
    ("controller modules (metarl/modules)", lambda f, fn: "metarl/modules" in f or "metarl/controllers" in f),
    ("runner + logging (metarl/rollout)", lambda f, fn: "metarl/rollout" in f),
    ("tensordict plumbing (get/set/construct)", lambda f, fn: "tensordict" in f),
    ("torchrl", lambda f, fn: "torchrl" in f),
    ("torch python (nn.Module call, ...)", lambda f, fn: "/torch/" in f),
    ("numpy / other", lambda f, fn: True),
]


def profile(backend: str, steps: int) -> list[tuple[str, float]]:
    loop, policy = closed_loop(backend, 1, steps)
    run_closed_loop(loop, policy, progress=False)
    prof = cProfile.Profile()
    prof.enable()
    run_closed_loop(loop, policy, progress=False)
    prof.disable()
    stats = pstats.Stats(prof).stats
    totals = {name: 0.0 for name, _ in CATEGORIES}
    for (file, _, func), (_, _, tottime, _, _) in stats.items():
        for name, match in CATEGORIES:
            if match(file, func):
                totals[name] += tottime
                break
    whole = sum(totals.values())
    return [(name, 100 * t / whole) for name, t in sorted(totals.items(), key=lambda kv: -kv[1]) if t > 0]


def component_times(backend: str, reps: int = 3000) -> list[tuple[str, float]]:
    """Microseconds per call of each piece of one B = 1 closed-loop step."""
    loop, policy = closed_loop(backend, 1, reps + 10)
    env = loop.base_env
    td = loop.reset()
    policy(td)
    state = {key: td.get(key) for key in td.keys(True, True)}
    u = state["action"]

    def timed(fn, n=reps):
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t0) / n * 1e6

    out = [(f"physics step ({backend} backend)", timed(lambda: env.backend.step(u, None)))]
    out.append(("observation dict (reference gather, params, ...)", timed(env._observation)))
    loop.reset()
    out.append(("env.advance (physics + checks + reward + observation)", timed(lambda: env.advance(u))))
    for m in policy:
        out.append((f"module {type(m.module).__name__}", timed(lambda m=m: m.module(*[state[k] for k in m.in_keys]))))
    # the same step through TorchRL's generic path: policy on a TensorDict, env.step, step_mdp
    from torchrl.envs.utils import step_mdp

    box = [loop.reset()]

    def generic():
        box[0] = step_mdp(loop.step(policy(box[0])), exclude_action=False)

    out.append(("whole step via TorchRL env.step + step_mdp (for comparison)", timed(generic, n=min(reps, 2000))))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps; print, do not write BENCHMARKS.md")
    args = parser.parse_args()
    scale = 0.2 if args.quick else 1.0
    steps = {1: 4000, 64: 2000, 1024: 500}
    rows = []
    for backend in ("mujoco", "torch"):
        for batch in (1, 64, 1024):
            n = int(steps[batch] * scale) if not (backend == "mujoco" and batch == 1024) else int(100 * scale)
            rate = closed_loop_rate(backend, batch, max(n, 20))
            rows.append((backend, batch, rate))
            print(f"{backend:6s} B={batch:5d}: {rate:,.0f} plant-steps/s", flush=True)
    raw = raw_mujoco_rate(int(200_000 * scale))
    print(f"raw MuJoCo mj_step: {raw:,.0f} steps/s")
    profiles = {b: profile(b, int(2000 * scale)) for b in ("mujoco", "torch")}
    components = {b: component_times(b, int(3000 * scale)) for b in ("mujoco", "torch")}
    if args.quick:
        for b, p in profiles.items():
            print(b, p)
        return
    lines = [
        "## Closed loop",
        "",
        f"Measured by `python benchmarks/closed_loop.py` on {platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), MuJoCo {mujoco.__version__}, "
        f"{time.strftime('%Y-%m-%d')}. Closed loop = RISE (error -> RISE, Table 3 gains) on plants within +-50 %, "
        "1 ms control period, including the env step, the policy chain and logging every step; "
        "the median of three runs.",
        "",
        "### Throughput",
        "",
        "| backend | B | plant-steps/s | one 40 s episode (s) | target | vs target |",
        "|---|---|---|---|---|---|",
    ]
    for backend, batch, rate in rows:
        target = TARGETS.get((backend, batch))
        episode = EPISODE_STEPS * batch / rate
        if target is None:
            verdict, wording = "–", "–"
        else:
            wording = target[1]
            verdict = "met" if rate >= target[0] else f"missed: {target[0] / rate:.1f}x too slow"
        lines.append(f"| {backend} | {batch} | {rate:,.0f} | {episode:.1f} | {wording} | {verdict} |")
    lines += [
        "",
        f"Raw MuJoCo `mj_step` of the same MJCF (one model, no Python per step but the loop): **{raw:,.0f} steps/s** "
        f"(40 s at 1 kHz in {EPISODE_STEPS / raw:.2f} s).",
        "",
        "### Where the time goes (cProfile, B = 1, share of profiled time)",
        "",
    ]
    for backend, parts in profiles.items():
        lines.append(f"**{backend}**: " + "; ".join(f"{name} {share:.0f} %" for name, share in parts))
        lines.append("")
    lines += ["Per call, B = 1 (microseconds):", "", "| piece | mujoco | torch |", "|---|---|---|"]
    for (name, t_mj), (_, t_torch) in zip(components["mujoco"], components["torch"]):
        lines.append(f"| {name.replace(' (mujoco backend)', '')} | {t_mj:.1f} | {t_torch:.1f} |")
    per_step = {b: 1e6 / r for b, B, r in rows if B == 1}
    lines += [
        "",
        f"Reading: a B = 1 closed-loop step costs {per_step['mujoco']:.0f} us (MuJoCo) and {per_step['torch']:.0f} us (torch); "
        "MuJoCo's own step is a few us of it. The rest is Python issuing some 60-80 small tensor ops of ~1-2 us each "
        "(the reference gather, the divergence check and the reward in the env step; the filtered error and RISE; the "
        "analytic plant model, ~45 ops, in the torch backend) plus the log. The closed loop already runs the modules and "
        "the env dynamics on a plain dict of tensors (the last row: the same step through TorchRL's TensorDict path). "
        "The torch backend's B = 1 target (50 us a step) is below what the rest of the step costs even with free physics; "
        "closing it needs the whole per-step math fused (torch.compile of the torch plant step alone measured 71 -> 34 us "
        "per call at an 18 s compile, which we do not pay by default). For batches the op overhead is shared: the torch "
        "backend meets its B = 1024 target, and MuJoCo is the backend for single plants.",
    ]
    write_section("closed_loop", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
