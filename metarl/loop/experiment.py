"""The manipulator experiments of the paper: simulations, controllers, metrics, tables, figures."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import sys
from pathlib import Path

import torch

from metarl import keys
from metarl.analysis.metrics import MetricsConfig, PerformanceAccumulator
from metarl.data.replay import ReplayHistory
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.io import atomic_save
from metarl.loop.controllers import CONTROLLERS, GainsConfig, make_closed_loop, same_without_disturbance
from metarl.loop.fused import fused_loop, resolve_engine
from metarl.loop.rollout import LOG_KEYS, RunOptions, run_closed_loop
from metarl.modules.meta_rl import CriticUpdate
from metarl.outcomes import DIVERGED

SIMULATIONS = ("sim1", "sim2")
log = logging.getLogger(__name__)


def simulation_env_config(
    sim: str, env_cfg: TrackingEnvConfig, load_time: float = 22.0, load_frac: float = 0.25
) -> TrackingEnvConfig:
    """sim1: payload step (m2 x (1 + load_frac) at load_time), no disturbance; sim2: disturbance eq5.2."""
    if sim == "sim1":
        events = dataclasses.replace(env_cfg.events, load_time=load_time, load_frac=load_frac, disturbance=False)
    elif sim == "sim2":
        events = dataclasses.replace(env_cfg.events, load_time=None, disturbance=True)
    else:
        raise ValueError(f"unknown simulation {sim!r}; choose from {SIMULATIONS}")
    return dataclasses.replace(env_cfg, events=events)


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """How :func:`run_controller` runs one closed loop and what it keeps (not what it computes)."""

    progress: bool = True
    """show a progress bar"""
    out_dir: Path | None = None
    """where the partial log of a diverging run and the replay history go (None: nowhere)"""
    tag: str = ""
    """prefix of the files' labels (e.g. the simulation)"""
    log_every: int = 1
    """keep every n-th control period in the returned log (the metrics see every period)"""
    replay_history: bool = False
    """with out_dir: save what a concurrent-learning replay was offered and held"""
    engine: str = "auto"
    """modules, fused or auto (metarl.loop.fused.engine)"""
    history_plants: slice | None = None
    """the plants whose replay history is saved (None: all)"""


def run_controller(
    name: str, env_cfg: TrackingEnvConfig, gains: GainsConfig, metrics: MetricsConfig, fault_detector=None, **options
):
    """Run one controller on the plants of ``env_cfg``; return (log, per-plant metrics).

    ``options`` are :class:`LoopOptions`' fields. The metrics see every control period; the returned log keeps every
    ``log_every``-th. A :class:`~metarl.modules.fault_detector.FaultDetectorConfig` adds the discriminator's fault
    detector to the loop. With ``replay_history`` and an ``out_dir``, a controller with a concurrent-learning replay
    (direct) saves what its replay was offered and held to ``out_dir/replay_<tag>_<name>.pt``
    (:class:`~metarl.data.replay.ReplayHistory`; of the plants ``history_plants`` only, when given). ``engine``
    (:mod:`metarl.loop.fused.engine`): "modules" steps the TorchRL module chain, "fused" the compiled closed loop of
    :mod:`metarl.loop.fused` (the controllers whose registration names a fused loop, on an analytic plant), "auto" the
    fused loop where it applies, else the module chain; the same numbers (to float32 rounding of the generator)."""
    opts = LoopOptions(**options)
    progress, out_dir, log_every, replay_history, history_plants = (
        opts.progress,
        opts.out_dir,
        opts.log_every,
        opts.replay_history,
        opts.history_plants,
    )
    env = TrackingEnv(env_cfg)
    engine = resolve_engine(opts.engine, name, env, gains, fault_detector)
    label = f"{opts.tag}_{name}" if opts.tag else name
    partial = None if out_dir is None else out_dir / f"partial_log_{label}.pt"
    acc = PerformanceAccumulator(metrics, env.dt, env_cfg.events.load_time)
    log_keys = (*LOG_KEYS, *CONTROLLERS[name].log_keys)  # a registered controller may log keys of its own
    if env.encoded:  # what the FourierEncoder told the controllers, where it ran
        log_keys = (*log_keys, keys.REF_COEFFS, keys.REF_OMEGA)
    keep_history = replay_history and out_dir is not None
    kept = []  # (critic, its ReplayHistory) of each concurrent-learning replay whose history is saved
    run = RunOptions(log_keys, progress, label, partial, log_every, acc.update)  # the episode's, either engine
    if engine == "fused":
        loop = fused_loop(env, gains, name)
        critic = getattr(loop, "critic", None)  # direct_paper's (FusedFeedforwardLoop)
        if keep_history and critic is not None and critic.replay.buffer is not None:
            kept.append((critic, ReplayHistory()))
        trajectory = loop.run(run._replace(desc=f"{label} (fused)"), **({"replay_history": kept[0][1]} if kept else {}))
    else:
        closed_loop, policy = make_closed_loop(name, env, gains, fault_detector, progress)
        if keep_history:
            kept = [
                (m, ReplayHistory())
                for m in policy.modules()
                if isinstance(m, CriticUpdate) and m.replay.buffer is not None
            ]
        for critic, history in kept:
            critic.replay.history = history
        trajectory = run_closed_loop(closed_loop, policy, run)
    values = with_bound_hits(acc.result(), trajectory, label)
    for critic, history in kept:
        replay = critic.replay
        held = history.as_dict(slice(None) if history_plants is None else history_plants)
        atomic_save(
            {
                **held,
                "p": torch.tensor(replay.size),
                "gamma": torch.tensor(replay.gamma, dtype=torch.float64),
                "dt": torch.tensor(env.dt, dtype=torch.float64),
                "record_every": torch.tensor(critic.cfg.record_every),
            },
            out_dir / f"replay_{label}.pt",
        )
    return trajectory, mark_diverged(values, env, label)


BOUND_HIT_WARNING = 0.5  # a latent whose updates were cut by the trust region or the box this often is reported


def with_bound_hits(values: dict, trajectory, label: str) -> dict:
    """``values`` with "bound_hit_frac" (B,), the share of a latent law's updates that the trust region or the box cut,
    and a warning naming the plants where it exceeds BOUND_HIT_WARNING (of at least 10 updates): a z that keeps hitting
    its bound is not adapting, it is saturated. ``values`` as they are for a controller without such a law."""
    if keys.ADAPT_BOUND_HITS not in trajectory.keys(True, True) or trajectory.batch_size[1] == 0:
        return values
    hits, updates = trajectory.get(keys.ADAPT_BOUND_HITS)[:, -1, 0], trajectory.get(keys.ADAPT_UPDATES)[:, -1, 0]
    frac = hits / updates.clamp(min=1)
    values = {**values, "bound_hit_frac": frac}
    bad = ((frac > BOUND_HIT_WARNING) & (updates >= 10)).nonzero().flatten().tolist()
    if bad:
        log.warning(
            "%s: the latent's updates hit the trust region or the box on plant(s) %s (%s of their updates)",
            label,
            bad,
            ", ".join(f"{100 * float(frac[p]):.0f} %" for p in bad),
        )
    return values


def mark_diverged(values: dict, env: TrackingEnv, label: str) -> dict:
    """Under on_divergence="hold": the metrics of each plant that left the box set to NaN (the statistics run over
    the rest) and its time under DIVERGED, with a warning naming the plants, times and states. Otherwise ``values``."""
    if env.cfg.on_divergence != "hold":
        return values
    gone = torch.isfinite(env.diverged_at)
    out = {m: torch.where(gone.view(-1, *[1] * (v.ndim - 1)), math.nan, v) for m, v in values.items()}
    out[DIVERGED] = env.diverged_at.clone()
    for p, d in sorted(env.divergence.items()):
        log.warning(
            "%s: plant %d left the box at t = %.4f s (%s; x = %s, x_dot = %s); its metrics are excluded",
            label,
            p,
            d["t"],
            d["what"],
            d["x"],
            d["x_dot"],
        )
    return out


def save_log(trajectory, path: Path, every: int) -> None:
    """A (decimated) log, keys flattened with "/", saved atomically; ``every`` = control periods
    between entries. ``torch.load(path, weights_only=True)`` reads it."""
    atomic_save(_flat(trajectory, every), path)


def _flat(trajectory, every: int) -> dict:
    out = {"every": torch.tensor(every)}
    for key in trajectory.keys(True, True):
        name = "/".join(key) if isinstance(key, tuple) else key
        out[name] = trajectory.get(key).clone()
    return out


def validate_names(names, allowed, what: str) -> None:
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ValueError(f"unknown {what} {bad}; choose from {list(allowed)}")
    if not names:
        raise ValueError(f"no {what} selected")
    repeated = sorted({n for n in names if list(names).count(n) > 1})
    if repeated:
        raise ValueError(f"{what} must not repeat, got {repeated} more than once in {list(names)}")


def run_controllers(
    names,
    env_cfg: TrackingEnvConfig,
    gains: GainsConfig,
    metrics: MetricsConfig,
    keep_logs: bool = True,
    fault_detector=None,
    **options,
) -> dict:
    """Run each controller of ``names`` in turn on ``env_cfg``: {name: (log or None, per-plant metrics)}; ``options``
    are :class:`LoopOptions`' fields.

    A module-level function so that a process pool can run one simulation per worker."""
    runs = {}
    for name in names:
        trajectory, values = run_controller(name, env_cfg, gains, metrics, fault_detector, **options)
        runs[name] = (trajectory if keep_logs else None, values)
    return runs


def worker_threads(threads: int) -> None:
    """A worker's share of the cores (w processes with all the cores' threads each oversubscribe
    them), and its end with the run's: a killed run leaves no worker computing on."""
    die_with_parent()
    share_of_cores(threads)


def share_of_cores(threads: int) -> None:
    """This process's torch intra-op threads and numba's (the fused loops' parallel kernels): ``threads`` each. Numba's
    default, every core, in each of w workers oversubscribes the cores (measured: the fused jobs of the benchmark ran
    2-3x slower with 2 workers of 2 numba threads each on 2 cores)."""
    import numba

    torch.set_num_threads(threads)
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


def die_with_parent() -> None:
    """This process gets SIGKILL when its parent dies (Linux: prctl PR_SET_PDEATHSIG; elsewhere nothing), so the
    worker processes of a run killed by SIGKILL do not go on with their jobs, whose rows nobody would write."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the call
        os._exit(1)


def run_jobs(jobs: list[dict], workers: int) -> list[dict]:
    """``run_controllers(**job)`` for every job, in ``workers`` processes (1 = here, in order).

    The closed loops of a few plants run on one thread each (see metarl.loop.rollout), so on a
    machine with c cores up to c simulations run side by side; results come back in job order
    and are the same numbers as a sequential run (each run seeds its own plants)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1 or len(jobs) == 1:
        return [run_controllers(**job) for job in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)),
        mp_context=mp.get_context("spawn"),
        initializer=worker_threads,
        initargs=(max(1, torch.get_num_threads() // workers),),
    ) as pool:
        futures = [pool.submit(run_controllers, **job) for job in jobs]
        return [f.result() for f in futures]


RUN_COST = {
    "direct": 4.8,
    "direct_nominal": 4.8,
    "indirect": 2.6,
    "direct_paper": 1.6,
    "cgan_best": 1.2,
    "cgan_z0": 0.8,
    "cgan_nominal": 0.8,
    "baseline": 0.25,
    "oracle": 0.2,
    "oracle_nod": 0.2,
    "rise": 0.15,
}  # a closed loop's cost in ~10 s units (measured: 50 plants, 40 s, one thread, fused where it runs):
# the slow ones start first


def run_closed_loops(jobs: list[dict], workers: int) -> list[dict]:
    """run_controllers for every job, one closed loop (controller) per task so that ``workers``
    processes share the work evenly (the slowest first); a controller whose loop equals another's
    exactly under the job's env (same_without_disturbance) is not run twice."""
    tasks, copies = [], []
    for i, job in enumerate(jobs):
        no_d = not job["env_cfg"].events.disturbance
        for name in job["names"]:
            same = same_without_disturbance().get(name)
            if no_d and same in job["names"]:
                copies.append((i, name, same))
            else:
                tasks.append((i, name))
    tasks.sort(key=lambda task: -RUN_COST.get(task[1], 1.0))
    done = [{} for _ in jobs]
    for (i, name), runs in zip(tasks, run_jobs([{**jobs[i], "names": [name]} for i, name in tasks], workers)):
        done[i].update(runs)
    for i, name, same in copies:
        done[i][name] = done[i][same]
    return [{name: done[i][name] for name in job["names"]} for i, job in enumerate(jobs)]
