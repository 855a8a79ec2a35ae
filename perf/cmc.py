"""Computed muscle control on MyoTorso: the static optimisation's solve time, and the torque model.

    python perf/cmc.py            # rewrites the "cmc" section of PERFORMANCE.md
    python perf/cmc.py --quick    # fewer repeats, prints only

The problems are MyoTorso's (the paper's 162 muscles) at postures along a flexion-extension
sweep with required virtual-DoF torques of the size the spine controller asks for. "cold" starts
the dual at 0; "warm" from the previous solution of a 1 % different torque (a closed-loop step
after the first). The torque model is MuJoCo's moment arms and the muscles' gains and passive
forces at the current state (two mj_fwdActuation calls and the moment arms projected on the
virtual DoF). Also the raw mj_step rate of the model, and the spine's closed loop (the F_FE task,
one spine, 4 s with the load at 2 s) per controller and engine: RISE + CMC, the CGAN feedforward at z = 0
(cgan_z0), the windowed latent law (direct: its first steps of z at t = 3 s, a full window after its start)
and the paper's direct Meta-RL law (direct_paper), each + RISE + CMC (their CGAN trained and cached under
checkpoints/ on first use, as recipes/spine.py does), with its cost in raw mj_steps (the host's speed divided out).
"""

from __future__ import annotations

import argparse
import platform
import time

import mujoco
import numpy as np
import torch
from report import record_headline, verdict, write_section  # perf/report.py

from metarl.envs.spine import SpineModelConfig, build_spine_model, muscle_torque_model, select_muscles, virtual_jacobian
from metarl.modules.cmc import CMCConfig, static_optimisation

TARGET_US = 100.0  # per solve, 162 muscles


def per_call_us(fn, repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e6


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 50 if args.quick else 500
    model = build_spine_model(SpineModelConfig())
    ids, J = select_muscles(model, "paper162"), virtual_jacobian(model)
    rng = np.random.default_rng(0)
    problems = []
    for q_fe in np.linspace(-0.9, 0.5, 64):
        data = mujoco.MjData(model)
        data.qpos[:] = J @ np.array([q_fe, 0.0, 0.0])
        mujoco.mj_forward(model, data)
        A, b = muscle_torque_model(model, data, ids, J)
        problems.append((A, b, np.array([rng.uniform(-80, 80), rng.uniform(-20, 20), rng.uniform(-10, 10)])))
    cfg = CMCConfig()
    rows, headline = [], []
    for B in (1, 64):
        A, b, tau = (torch.tensor(np.stack([p[k] for p in problems[:B]])) for k in range(3))
        _, lam, _, it_cold = static_optimisation(A, b, tau, cfg)
        _, _, _, it_warm = static_optimisation(A, b, 1.01 * tau, cfg, lam0=lam)
        cold = per_call_us(lambda: static_optimisation(A, b, tau, cfg), repeats)
        warm = per_call_us(lambda: static_optimisation(A, b, 1.01 * tau, cfg, lam0=lam), repeats)
        for start, us, it in (("cold", cold, it_cold), ("warm", warm, it_warm)):
            judged = "–" if B != 1 else verdict(us, TARGET_US, higher_is_better=False)
            rows.append(
                f"| {B} | {start} | {it} | {us:,.0f} | {us / B:,.1f} | {'<= 100 us' if B == 1 else '–'} | {judged} |"
            )
            if B == 1:
                headline.append(
                    {
                        "what": f"CMC static optimisation, 162 muscles, B = 1, {start} start",
                        "measured": f"{us:,.0f} us per solve",
                        "target": "<= 100 us",
                        "verdict": judged,
                    }
                )
            print(rows[-1], flush=True)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    torque_us = per_call_us(lambda: muscle_torque_model(model, data, ids, J), repeats)
    forward_us = per_call_us(lambda: mujoco.mj_forward(model, data), repeats)
    step_us = per_call_us(lambda: mujoco.mj_step(model, data), repeats)

    def raw_step_us() -> (
        float
    ):  # the host's speed now (it varies within minutes): a raw mj_step from the neutral posture
        fresh = mujoco.MjData(model)
        mujoco.mj_forward(model, fresh)
        return per_call_us(lambda: mujoco.mj_step(model, fresh), repeats)

    loop_rows, gains = closed_loop_rows(raw_step_us, headline)
    split_rows = [f"| {part} | {us:,.1f} | {raw:.2f} |" for part, us, raw in fused_split("direct", gains, raw_step_us)]
    text = "\n".join(
        [
            "## Computed muscle control (MyoTorso, 162 muscles)",
            "",
            f"Measured by `python perf/cmc.py` on {platform.machine()}, torch {torch.__version__} (1 thread), mujoco "
            f"{mujoco.__version__}, "
            f"{time.strftime('%Y-%m-%d')}. Static optimisation (metarl/modules/cmc.py) on MyoTorso problems along a "
            "flexion-extension sweep.",
            "",
            "| B | start | Newton iterations | per call (us) | per plant (us) | target | vs target |",
            "|---|---|---|---|---|---|---|",
            *rows,
            "",
            f"Per step besides: the torque model A, b (moment arms, gains, passive forces) {torque_us:,.0f} us; "
            f"mj_forward {forward_us:,.0f} us; "
            f"raw mj_step {step_us:,.0f} us ({1e6 / step_us:,.0f} steps/s = {2e-3 * 1e6 / step_us:.1f}x real time at "
            "dt = 2 ms).",
            "",
            "### The spine's closed loop (one spine, dt = 2 ms, every step logged; raw mj_step measured beside each "
            "row)",
            "",
            "| controller | engine | per control step (us) | raw mj_steps per control step | x real time | target | vs "
            "target "
            "| raw mj_step share |",
            "|---|---|---|---|---|---|---|---|",
            *loop_rows,
            "",
            "engine: modules = the TorchRL module chain of torch modules (metarl.loop.rollout.run_closed_loop), fused "
            "= the controller's step compiled "
            "(metarl/loop/fused/spine.py, tested equal to the chain; the recipes' default, engine=auto). Both include "
            "CMC, "
            "MuJoCo and the log of every step. raw mj_steps per control step = the step's time / a raw MyoTorso "
            "mj_step "
            "measured just before and after the row's runs (the host's speed divided out; every control step does one "
            'mj_step\'s work (mj_step2 + mj_step1), the torque model and a CMC solve: "Per step besides" above).',
            "",
            "A fused direct step (one spine, the same episode), split (each part timed in place; raw mj_steps as "
            "above):",
            "",
            "| part | per control step (us) | raw mj_steps |",
            "|---|---|---|",
            *split_rows,
            "",
        ]
    )
    if args.quick:
        print(text)
    else:
        write_section("cmc", text)
        headline.append(
            {
                "what": "raw MyoTorso mj_step (the host's speed)",
                "measured": f"{step_us:,.0f} us",
                "target": "–",
                "verdict": "–",
            }
        )
        record_headline("cmc", headline)


def closed_loop_rows(raw_step_us, headline: list) -> tuple[list[str], object]:
    """The table's rows: per controller and engine the median of 3 episodes after a warm-up, per control step, and in
    raw mj_steps (``raw_step_us()``, measured before and after the row's episodes: their mean divides the step's
    time)."""
    from pathlib import Path

    from metarl.data.spine_steady_state import SpineSteadyStateDataConfig
    from metarl.envs.spine_env import SpineEnvConfig
    from metarl.loop.fused.spine import FusedSpineLoop
    from metarl.loop.rollout import run_closed_loop
    from metarl.loop.spine import SpineGainsConfig, make_spine_loop, spine_gains_with_cgan
    from metarl.modules.cgan import CGANConfig
    from metarl.training.cgan import CGANTrainConfig

    cache = Path(__file__).resolve().parents[1] / "checkpoints"
    data_cfg = SpineSteadyStateDataConfig()  # the recipe's defaults, so its cached CGAN is shared
    gains = spine_gains_with_cgan(
        SpineGainsConfig(), ["direct_paper"], data_cfg, CGANConfig(), CGANTrainConfig(steps=4000), cache, progress=False
    )
    rows = []
    labels = (
        ("rise", "RISE + CMC"),
        ("cgan_z0", "CGAN z = 0 (cgan_z0) + RISE + CMC"),
        ("direct", "windowed latent law (direct) + RISE + CMC"),
        ("direct_paper", "direct Meta-RL + RISE + CMC"),
    )
    for name, label in labels:
        for engine in ("modules", "fused"):
            env_cfg = SpineEnvConfig(t_final=4.0, load_time=2.0)
            if engine == "fused":
                fused = FusedSpineLoop(env_cfg, name, gains)
                run, n_steps = (lambda: fused.run(progress=False)), fused.env.n_steps
            else:
                loop, policy = make_spine_loop(env_cfg, name, gains)
                run, n_steps = (lambda: run_closed_loop(loop, policy, progress=False)), loop.base_env.n_steps
            run()  # warm-up (numba, caches)
            walls, step_us = [], raw_step_us()
            for _ in range(3):
                t0 = time.perf_counter()
                run()
                walls.append(time.perf_counter() - t0)
            step_us = (step_us + raw_step_us()) / 2
            us = sorted(walls)[1] / n_steps * 1e6
            factor = env_cfg.control_dt * 1e6 / us
            judged = verdict(factor, 5.0)
            rows.append(
                f"| {label} | {engine} | {us:,.0f} | {us / step_us:.2f} | {factor:.2f} | >= 5x | {judged} "
                f"| {100 * step_us / us:.0f} % |"
            )
            headline.append(
                {
                    "what": f"spine closed loop, {label}, one spine, {engine} engine",
                    "measured": f"{factor:.2f}x real time ({us:,.0f} us per 2 ms step)",
                    "target": ">= 5x real time",
                    "verdict": judged,
                }
            )
            print(rows[-1], flush=True)
    return rows, gains


def fused_split(name: str, gains, raw_step_us) -> list[tuple[str, float, float]]:
    """(part, us per control step, raw mj_steps) of a fused spine step of ``name``: each part timed in place by wrapping
    what does it (MuJoCo's mj_step1 and mj_step2, the env's read_state and physics_step, the compiled control step, the
    CMC solve, direct's block ends and generator refreshes), the rest the loop's own Python and its log."""
    import metarl.loop.fused.spine as fused_spine
    from metarl.envs.spine_env import SpineEnvConfig

    loop = fused_spine.FusedSpineLoop(SpineEnvConfig(t_final=4.0, load_time=2.0), name, gains)
    env, spent = loop.env, {}
    mujoco_part, physics_part = "MuJoCo's step (mj_step2 + mj_step1)", "physics_step besides (clip, controls, the load)"

    def timed(part, fn):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            spent[part] = spent.get(part, 0.0) + time.perf_counter() - t0
            return out

        return call

    module_fns = {
        "control_step": "the compiled control step (kernels.control_step)",
        "solve_batch": "CMC (solve_batch)",
    }
    saved = {fn: getattr(fused_spine, fn) for fn in module_fns}
    saved_mj, saved_sums = (mujoco.mj_step1, mujoco.mj_step2), fused_spine.FusedLatentLoop._accumulate
    for fn, part in module_fns.items():
        setattr(fused_spine, fn, timed(part, saved[fn]))
    env.read_state = timed("the torque model and state (read_state)", env.read_state)
    env.physics_step = timed(physics_part, env.physics_step)
    if loop.update is not None:
        loop.update.close_block = timed("direct: the block ends (close_block)", loop.update.close_block)
        fused_spine.FusedLatentLoop._accumulate = timed("direct: the block sums", saved_sums)
        loop.cgan.generate_with_jacobian = timed("direct: the generator refreshes", loop.cgan.generate_with_jacobian)
    try:
        loop.run(progress=False)  # warm-up
        step_us = raw_step_us()
        spent.clear()
        mujoco.mj_step1, mujoco.mj_step2 = (timed(mujoco_part, f) for f in saved_mj)
        t0 = time.perf_counter()
        loop.run(progress=False)
        whole = time.perf_counter() - t0
    finally:
        mujoco.mj_step1, mujoco.mj_step2 = saved_mj
        for fn in module_fns:
            setattr(fused_spine, fn, saved[fn])
        fused_spine.FusedLatentLoop._accumulate = saved_sums
    step_us = (step_us + raw_step_us()) / 2
    spent[physics_part] -= spent[mujoco_part]  # physics_step's MuJoCo is its own row
    spent["the rest (the loop's Python, the log, the state check)"] = whole - sum(spent.values())
    spent["the whole step"] = whole
    order = [mujoco_part, "the torque model and state (read_state)", physics_part, *module_fns.values()]
    parts = [*order, *(part for part in spent if part not in order)]  # the env's, the solve's, then the controller's
    return [(part, 1e6 * spent[part] / env.n_steps, 1e6 * spent[part] / env.n_steps / step_us) for part in parts]


if __name__ == "__main__":
    main()
