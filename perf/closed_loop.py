"""Closed-loop throughput of every controller for both backends at B = 1/64/1024, beside the raw MuJoCo step rate.

    python perf/closed_loop.py            # rewrites PERFORMANCE.md
    python perf/closed_loop.py --quick    # fewer steps, prints only

Plant-steps/s = batch size x control steps / wall time of ``run_closed_loop`` (env + policy +
logging of every step, online learning included, after a warm-up run; the median of three runs).
The CGAN controllers use the CGAN the manipulator recipe caches (trained here if absent). The
profile section splits one B = 1 RISE run of each backend by where cProfile finds the time.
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
from report import median_rate, record_headline, verdict, write_section  # noqa: E402  (perf/report.py, beside this script)

from metarl.envs import Manipulator2DoF, TrackingEnv, TrackingEnvConfig  # noqa: E402
from metarl.loop.controllers import GainsConfig, make_closed_loop  # noqa: E402
from metarl.loop.rollout import run_closed_loop  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EPISODE_STEPS = 40_000  # 40 s at 1 kHz

CONTROLLERS = ("rise", "baseline", "cgan_z0", "indirect", "direct_paper", "direct")
# (controller, backend, B) -> target in plant-steps/s, and its wording (issues 1 and 4)
TARGETS = {
    ("rise", "mujoco", 1): (EPISODE_STEPS / 4.0, "40 s at 1 kHz in <= 4 s"),
    ("rise", "torch", 1): (EPISODE_STEPS / 2.0, "40 s at 1 kHz in <= 2 s"),
    ("rise", "torch", 1024): (2e6, ">= 2 M plant-steps/s"),
    ("direct_paper", "mujoco", 1): (EPISODE_STEPS / 4.0, "40 s at 1 kHz in <= 4 s"),
    ("direct_paper", "torch", 1): (EPISODE_STEPS / 4.0, "40 s at 1 kHz in <= 4 s"),
    ("direct_paper", "torch", 1024): (1e6, ">= 1 M plant-steps/s"),
}
STEPS = {1: 4000, 64: 1000, 1024: 200}  # control steps per timed run (RISE, baseline, cgan_z0)
ADAPTIVE_STEPS = {1: 1500, 64: 300, 1024: 100}  # indirect, direct_paper
WINDOWED_STEPS = {
    1: 3000,
    64: 2500,
    1024: 2100,
}  # direct: past its first full window (2000 steps), so that z is updated
_GAINS = {}


def gains_for(controller: str) -> GainsConfig:
    """Table 3's gains, with the recipe's cached CGAN for the controllers that need one."""
    if controller in ("rise", "baseline", "oracle"):
        return GainsConfig()
    if "cgan" not in _GAINS:
        from metarl.data.steady_state import SteadyStateDataConfig
        from metarl.modules.cgan import CGANConfig
        from metarl.training.cgan import CGANTrainConfig, ensure_cgan

        path = ensure_cgan(
            SteadyStateDataConfig(n_samples=40000),
            CGANConfig(),
            CGANTrainConfig(),
            ROOT / "checkpoints",
            progress=False,
        )
        _GAINS["cgan"] = GainsConfig(cgan_checkpoint=str(path))
    return _GAINS["cgan"]


def closed_loop(backend: str, batch: int, steps: int, controller: str = "rise"):
    """The module chain of ``controller`` (engine=modules)."""
    env = TrackingEnv(TrackingEnvConfig(backend=backend, batch_size=batch, t_final=steps * 1e-3, uncertainty_pct=50.0))
    loop, policy = make_closed_loop(controller, env, gains_for(controller))
    return loop, policy


def closed_loop_rate(backend: str, batch: int, steps: int, repeats: int = 3, controller: str = "rise") -> float:
    """Median over ``repeats`` runs (after a warm-up) of plant-steps per second."""
    loop, policy = closed_loop(backend, batch, steps, controller)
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
    (
        "plant model (metarl/envs: model, friction)",
        lambda f, fn: any(s in f for s in ("metarl/envs/manipulator", "metarl/envs/plant", "metarl/envs/friction")),
    ),
    ("env step + backends (metarl/envs)", lambda f, fn: "metarl/envs" in f),
    ("controller modules (metarl/modules)", lambda f, fn: "metarl/modules" in f or "metarl/loop/controllers" in f),
    ("runner + logging (metarl/loop/rollout)", lambda f, fn: "metarl/loop/rollout" in f),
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
    parser.add_argument("--quick", action="store_true", help="fewer steps; print, do not write PERFORMANCE.md")
    parser.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    args = parser.parse_args()
    scale = 0.2 if args.quick else 1.0
    rows = []
    for controller in args.controllers:
        for backend in ("mujoco", "torch", "compiled"):
            for batch in (1, 64, 1024):
                n = (
                    WINDOWED_STEPS
                    if controller == "direct"
                    else ADAPTIVE_STEPS
                    if controller in ("indirect", "direct_paper")
                    else STEPS
                )[batch]
                n = int((100 if backend == "mujoco" and batch == 1024 else n) * scale)
                rate = closed_loop_rate(backend, batch, max(n, 20), controller=controller)
                rows.append((controller, backend, batch, rate))
                print(f"{controller:8s} {backend:6s} B={batch:5d}: {rate:,.0f} plant-steps/s", flush=True)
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
        f"Measured by `python perf/closed_loop.py` on {platform.machine()}, {os.cpu_count()} cores, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), MuJoCo {mujoco.__version__}, "
        f"{time.strftime('%Y-%m-%d')}. Closed loop = each controller (Table 3 gains; the CGAN controllers with the "
        "recipe's cached CGAN) "
        "on plants within +-50 %, 1 ms control period (backend compiled: the torch backend's model stepped per plant "
        "by its compiled_accel), including the env step, the policy chain, online learning (baseline, indirect, "
        "direct_paper, direct) and logging every step; the median of three runs after a warm-up. indirect and "
        "direct_paper are timed on "
        "1500 / 300 / 100 steps at B = 1 / 64 / 1024, direct (the windowed law) on 3000 / 2500 / 2100 (past its first "
        "full window), "
        "the others on 4000 / 1000 / 200 (100 on MuJoCo at B = 1024).",
        "",
        "### Throughput",
        "",
        "| controller | backend | B | plant-steps/s | one 40 s episode (s) | target | vs target |",
        "|---|---|---|---|---|---|---|",
    ]
    headline = []
    for controller, backend, batch, rate in rows:
        target = TARGETS.get((controller, backend, batch))
        episode = EPISODE_STEPS * batch / rate
        wording, judged = ("–", "–") if target is None else (target[1], verdict(rate, target[0]))
        lines.append(f"| {controller} | {backend} | {batch} | {rate:,.0f} | {episode:.1f} | {wording} | {judged} |")
        if target is not None:
            headline.append(
                {
                    "what": f"{controller} closed loop (module chain), {backend}, B = {batch}",
                    "measured": f"{rate:,.0f} plant-steps/s ({episode:.1f} s per 40 s episode)",
                    "target": wording,
                    "verdict": judged,
                }
            )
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
    per_step = {b: 1e6 / r for c, b, B, r in rows if B == 1 and c == "rise"}
    lines += [
        "",
        f"Reading: a B = 1 RISE closed-loop step costs {per_step.get('mujoco', float('nan')):.0f} us (MuJoCo) and "
        f"{per_step.get('torch', float('nan')):.0f} us (torch); "
        "MuJoCo's own step is a few us of it. The rest is Python issuing some 60-80 small tensor ops of ~1-2 us each "
        "(the reference gather, the divergence check and the reward in the env step; the filtered error and RISE; the "
        "analytic plant model, ~45 ops, in the torch backend) plus the log. The closed loop already runs the modules "
        "and "
        "the env dynamics on a plain dict of tensors (the last row: the same step through TorchRL's TensorDict path). "
        "The torch backend's B = 1 target (50 us a step) is below what the rest of the step costs even with free "
        "physics; "
        "closing it needs the whole per-step math fused: for the direct controller that is `engine=fused` "
        "(metarl/loop/fused, the "
        'section "The fused closed loop" below; torch.compile of the torch plant step alone measured 71 -> 34 us per '
        "call at an "
        "18 s compile, which we do not pay by default). For batches the op overhead is shared, and MuJoCo is the "
        "backend for "
        "single plants in the module chain.",
    ]
    lines.insert(
        lines.index("### Throughput") + 1,
        f"\nThis host's speed in the same run: raw MuJoCo `mj_step` {raw:,.0f} steps/s (it has varied 3x between "
        "days).",
    )
    write_section("closed_loop", "\n".join(lines))
    headline.append(
        {
            "what": "raw MuJoCo mj_step of the manipulator MJCF (the host's speed)",
            "measured": f"{raw:,.0f} steps/s",
            "target": "–",
            "verdict": "–",
        }
    )
    record_headline("closed_loop", headline)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
