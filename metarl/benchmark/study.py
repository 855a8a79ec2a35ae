"""The study runner: controllers x scenarios x plants, in batches, resumable, on local processes or a Ray cluster.

A study is a list of jobs, one per (scenario, controller, batch of plants). A job runs one closed loop over its batch
(:func:`metarl.loop.experiment.run_controller`) and returns one row per plant: the scenario, the controller, the plant's
index, parameters and reference, and every metric (eq5.1, recovery, the RMS windows, for a latent controller the Gen(z)
errors and the settle time, for a Slotine-Li estimate the same against its implied model (estimate_errors); for any
controller with a feedforward its error against the true u_ss (metarl.analysis.adaptation_metrics.feedforward_errors);
a plant that left the box has ``failed`` set, with the time and state, its metrics NaN).
Each finished job's rows are written atomically to ``<out>/rows/<key>.json``, the key a hash of everything that sets
its numbers (the scenario's settings, the controller, its gains, the CGAN, the plants), so a study started again after
a kill runs only the jobs without a file and ends with every row exactly once and the same numbers (each plant is the
same whatever batch it runs in: ``TrackingEnvConfig.population``/``first_plant``). The best latents the Gen(z) errors
measure against (a search per plant, the same for every latent controller of a scenario) are found once per scenario and
batch and cached in ``<out>/targets``.

eta and the oracle's hold are per plant across controllers, so they are formed by :mod:`metarl.benchmark.leaderboard`
from the rows, not by the jobs.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from metarl import keys
from metarl.analysis.adaptation_metrics import (
    LatentTargets,
    estimate_errors,
    feedforward_errors,
    generator_errors,
    latent_settle_time,
)
from metarl.analysis.metrics import MetricsConfig, write_json
from metarl.analysis.sweeps import config_record
from metarl.benchmark.scenarios import ScenarioConfig, scenario_env_config
from metarl.data.steady_state import TrajectoryRanges
from metarl.envs import TrackingEnv
from metarl.io import BrokenArtefact, atomic_save, cached, load_artefact
from metarl.loop.controllers import GainsConfig, cgan_controllers
from metarl.loop.experiment import RUN_COST, run_controller, share_of_cores, worker_threads
from metarl.loop.registry import CONTROLLERS, register_controller
from metarl.outcomes import DIVERGED
from metarl.plugins import load_plugins
from metarl.training.cgan import load_cgan

log = logging.getLogger(__name__)

LAUNCHERS = ("local", "ray")
ROW_VERSION = 1  # bump when a row's meaning changes: old row files then no longer match a job's key


@dataclass(frozen=True)
class Job:
    """One closed loop of a study: a controller on plants first .. first + n - 1 of a scenario's population."""

    scenario: str
    settings: ScenarioConfig
    controller: str
    gains: GainsConfig
    population: int
    seed: int
    first: int
    n: int
    ranges: TrajectoryRanges
    metrics: MetricsConfig
    backend: str = "torch"
    engine: str = "auto"
    registration: object = None
    """the controller's registry entry when it is not built in (a worker process registers it before the run)"""
    same_as: str | None = None
    """a controller whose closed loop this one's equals exactly here (the oracle and oracle_nod without a disturbance):
    its rows, renamed, not a second run"""
    targets_dir: str | None = None
    """where the Gen(z) errors' best latents are cached, per scenario and plant batch (the study's ``targets`` folder;
    None: not cached)"""
    imports: tuple[str, ...] = ()
    """the study's ``imports`` (metarl.plugins): a worker process imports them, and loads the installed plugins, before
    the run"""

    def _plants_record(self) -> dict:
        """What sets the job's plants and their references: the scenario, the plant draw, the ranges, the physics and
        the CGAN's bytes (not its path: a retrained CGAN is another study), with the row layout's version."""
        record = {
            "v": ROW_VERSION,
            "scenario": dataclasses.asdict(self.settings),
            "plants": [self.population, self.seed, self.first, self.n],
            "ranges": dataclasses.asdict(self.ranges),
            "backend": self.backend,
        }
        digest = _checkpoint_digest(self.gains.cgan_checkpoint)
        if digest is not None:
            record["cgan"] = digest
        return record

    @property
    def key(self) -> str:
        """A hash of everything that sets the job's numbers (and the row layout's version)."""
        record = {
            **self._plants_record(),
            "controller": self.controller,
            "same_as": self.same_as,
            "gains": config_record(self.gains),
            "metrics": dataclasses.asdict(self.metrics),
        }
        return f"{self.scenario}__{self.controller}__{self.first:05d}_{self.n}__" + _digest(record)

    @property
    def targets_key(self) -> str:
        """A hash of what sets the best latents of the job's plants: the scenario, the plants and the CGAN (not the
        controller)."""
        return f"{self.scenario}__{self.first:05d}_{self.n}__" + _digest(self._plants_record())

    def env_config(self):
        return scenario_env_config(
            self.settings, self.population, self.seed, self.ranges, self.backend, self.first, self.n
        )


def _digest(record: dict) -> str:
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _checkpoint_digest(cgan: str | None) -> str | None:
    return (
        _file_digest(str(Path(cgan).resolve()), Path(cgan).stat().st_mtime_ns)
        if cgan is not None and Path(cgan).is_file()
        else None
    )


@functools.lru_cache(maxsize=None)
def _file_digest(path: str, mtime_ns: int) -> str:
    """The checkpoint's hash, read once per file version (every job's key asks for it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def plant_batches(n_plants: int, batch: int) -> list[tuple[int, int]]:
    """(first, n) of each batch of at most ``batch`` plants."""
    if n_plants < 1 or batch < 1:
        raise ValueError(f"n_plants and batch must be >= 1, got {n_plants}, {batch}")
    return [(first, min(batch, n_plants - first)) for first in range(0, n_plants, batch)]


def run_job(job: Job) -> list[dict]:
    """The rows of one job (see the module docstring)."""
    load_plugins(job.imports)  # a fresh worker process (local or Ray) knows the study's plugins as its driver does
    if (
        job.registration is not None and job.controller not in CONTROLLERS
    ):  # a user's controller, in a fresh worker process
        register_controller(job.registration)
    env_cfg = job.env_config()
    trajectory, values = run_controller(
        job.controller, env_cfg, job.gains, job.metrics, progress=False, log_every=100, engine=job.engine
    )
    env = TrackingEnv(env_cfg)
    values = dict(values)
    logged = trajectory is not None and trajectory.batch_size[1] > 0
    estimator = (
        logged and keys.SLI_THETA in trajectory.keys(True) and job.gains.cgan_checkpoint is not None
    )  # slotine_li's pi-hat
    if logged and (job.controller in cgan_controllers() or estimator):
        targets = latent_targets(job, env, load_cgan(job.gains.cgan_checkpoint)[0])
        if estimator:  # its model's error against the same targets and floor as a latent's
            values.update(estimate_errors(trajectory, env, targets))
        else:
            values.update(generator_errors(trajectory, targets))
            if targets.load_time is not None:
                values["settle_s"] = latent_settle_time(trajectory, targets)
    if (
        trajectory is not None
        and trajectory.batch_size[1] > 1
        and keys.FF_U in trajectory.keys(True)
        and bool(trajectory.get(keys.FF_U).abs().amax() > 0)
    ):
        values.update(feedforward_errors(trajectory, env))  # any controller with a feedforward
    return rows_of(job, env, values, trajectory)


def latent_targets(job: Job, env: TrackingEnv, cgan) -> LatentTargets:
    """The Gen(z) errors' targets of the job's plants; their best latents (a search per plant and phase, the costly
    part) found once per scenario and batch and cached under ``job.targets_dir`` for the study's other latent
    controllers."""
    if job.targets_dir is None:
        return LatentTargets(env, cgan)
    path = Path(job.targets_dir) / f"{job.targets_key}.pt"

    def load(p: Path) -> LatentTargets:
        saved = load_artefact(p, "best-latent cache", ("z", "error"))
        try:
            return LatentTargets(env, cgan, list(zip(saved["z"], saved["error"])))
        except (ValueError, TypeError) as err:
            raise BrokenArtefact(f"{p} does not hold this batch's best latents: {err}") from err

    def build() -> LatentTargets:
        targets = LatentTargets(env, cgan)
        atomic_save(targets.best_of_phases(), path)
        return targets

    return cached(path, load, build, "best latents")


def rows_of(job: Job, env: TrackingEnv, values: dict, trajectory) -> list[dict]:
    """One row per plant of the job's batch (a failed plant's state: where the env held it, its last logged x)."""
    coeffs = env.reference.coeffs.expand(job.n, -1, -1)
    failed_at = values.get(DIVERGED, torch.full((job.n,), math.inf))
    rows = []
    for b in range(job.n):
        failed = bool(math.isfinite(float(failed_at[b])))
        row = {
            "scenario": job.scenario,
            "controller": job.controller,
            "plant": job.first + b,
            "seed": job.seed,
            "failed": failed,
            "failed_t": float(failed_at[b]) if failed else None,
            "failed_x": last_finite(trajectory.get(keys.POS)[b]) if failed else None,
        }
        row.update({f"param_{name}": float(env.base_params[b, i]) for i, name in enumerate(env.plant.param_names)})
        row["ref_coeffs"] = coeffs[b].tolist()
        row["ref_omega"] = float(env.reference.omega)
        for metric, v in values.items():
            if metric != DIVERGED and torch.is_tensor(v) and v.numel() == job.n:
                row[metric] = float(v.reshape(-1)[b])
        rows.append(row)
    return rows


def last_finite(x: torch.Tensor) -> list[float] | None:
    """The last finite entry of a plant's logged positions (T, n): where a held plant was when it left the box (the
    module chain logs its held state, a fused loop NaN after the step that left)."""
    finite = torch.isfinite(x).all(-1).nonzero()
    return x[int(finite[-1])].tolist() if len(finite) else None


def done_keys(rows_dir: Path) -> set[str]:
    return {p.stem for p in rows_dir.glob("*.json")}


def run_study(
    jobs: list[Job],
    out: Path,
    workers: int = 2,
    launcher: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict]:
    """Run every job without a row file under ``out/rows`` (the others were done before a kill), each finished job's
    rows written atomically as it ends; returns every job's rows, in job order."""
    if launcher not in LAUNCHERS:
        raise ValueError(f"unknown launcher {launcher!r}; choose one of {LAUNCHERS}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    rows_dir = out / "rows"
    rows_dir.mkdir(parents=True, exist_ok=True)
    keys = [job.key for job in jobs]
    if len(set(keys)) != len(keys):
        raise ValueError("the study holds the same job twice")
    done = done_keys(rows_dir)
    source = {(job.scenario, job.controller, job.first): job for job in jobs}
    copies = [job for job in jobs if job.same_as is not None]
    for job in copies:
        if (job.scenario, job.same_as, job.first) not in source:
            raise ValueError(f"{job.controller} on {job.scenario} copies {job.same_as}, which the study does not run")
    targets = str(out / "targets")
    todo = [
        dataclasses.replace(job, targets_dir=targets)
        for job, key in zip(jobs, keys)
        if key not in done and job.same_as is None
    ]
    todo.sort(
        key=lambda job: -RUN_COST.get(job.controller, 1.0)
    )  # the slowest first: no worker idles at the end while one runs a long job
    already = sum(key in done for key in keys)  # the copies among them too: a copy not yet written counts when it is
    if already:
        log.info("resuming: %d of %d jobs already done under %s", already, len(jobs), rows_dir)
    bar = tqdm(total=len(jobs), initial=already, desc="benchmark jobs", disable=not progress)

    def finished(job: Job, rows: list[dict]) -> None:
        write_json(rows, rows_dir / f"{job.key}.json")
        bar.update(1)

    if launcher == "ray":
        _run_on_ray(todo, finished, ray_address)
    elif workers == 1 or len(todo) <= 1:
        for job in todo:
            finished(job, run_job(job))
    else:
        _run_on_processes(todo, finished, workers)
    for job in copies:  # the same closed loop as another job's: its rows under this controller's name
        if job.key not in done:
            twin = source[(job.scenario, job.same_as, job.first)]
            finished(
                job,
                [
                    {**row, "controller": job.controller}
                    for row in json.loads((rows_dir / f"{twin.key}.json").read_text())
                ],
            )
    bar.close()
    return [row for key in keys for row in json.loads((rows_dir / f"{key}.json").read_text())]


def _run_on_processes(todo: list[Job], finished, workers: int) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, torch.get_num_threads() // workers)
    with ProcessPoolExecutor(
        max_workers=min(workers, len(todo)),
        mp_context=mp.get_context("spawn"),
        initializer=worker_threads,
        initargs=(threads,),
    ) as pool:
        futures = {pool.submit(run_job, job): job for job in todo}
        for future in as_completed(futures):
            finished(futures[future], future.result())


def _run_on_ray(todo: list[Job], finished, address: str | None) -> None:
    """The jobs as Ray tasks (one CPU each) on the cluster at ``address`` (None: a local one, started here); the rows
    come back to this process, which writes them (the workers need no shared file system)."""
    import ray

    started = not ray.is_initialized()
    if started:
        # address None: a new local cluster ("local"), never one another process happens to run on this machine
        ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        remote = ray.remote(num_cpus=1)(_ray_job)
        pending = {remote.remote(job): job for job in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                finished(pending.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def _ray_job(job: Job) -> list[dict]:
    share_of_cores(1)  # the task's one CPU
    return run_job(job)
