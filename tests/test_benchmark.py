"""The study runner (metarl.benchmark): rows against single runs, a registered controller on the leaderboard, kill and
resume, the packaged scenarios, eta and the hold against a hand computation."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from metarl.analysis.metrics import MetricsConfig
from metarl.benchmark import (
    StudyConfig,
    leaderboard,
    load_scenario,
    plan_study,
    run_study,
    scenario_names,
    with_eta_and_hold,
    write_results,
)
from metarl.envs import TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller
from metarl.loop.registry import CONTROLLERS, ChainPart, Controller, register_controller
from metarl.modules.rise import RISEConfig

ROOT = Path(__file__).resolve().parent.parent
TINY = """description: "a test task: 1.5 s, +25 % of m2 at 1 s"
plant: table2
uncertainty_pct: 40.0
t_final: 1.5
events: {load_time: 1.0, load_frac: 0.25}
"""
METRICS = MetricsConfig(rms_windows=[[1.0, 1.5]])


@pytest.fixture()
def scenario_dir(tmp_path):
    d = tmp_path / "scenarios"
    d.mkdir()
    (d / "tiny.yaml").write_text(TINY)
    (d / "tiny_random.yaml").write_text(TINY + "references: random\nx0_on_reference: true\n")
    return d


def _study(scenario_dir, out, **kw):
    base = dict(
        scenarios=["tiny"],
        scenario_dir=str(scenario_dir),
        controllers=["oracle_nod", "rise"],
        n_plants=3,
        batch=2,
        workers=1,
        out=str(out),
        metrics=METRICS,
        progress=False,
        engine="modules",
    )  # modules: no numba compile in a tiny study
    return StudyConfig(**{**base, **kw})


def test_every_packaged_scenario_loads_and_builds_its_env():
    from metarl.benchmark.scenarios import scenario_env_config
    from metarl.data.steady_state import TrajectoryRanges
    from metarl.envs import TrackingEnv

    names = scenario_names()
    assert {"paper_sim1", "paper_sim2"} <= set(names)
    for name in names:
        s = load_scenario(name)
        assert s.description, name
        TrackingEnv(scenario_env_config(s, 4, 1, TrajectoryRanges()))


def test_an_unknown_scenario_or_field_is_refused(scenario_dir, tmp_path):
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        load_scenario("nope")
    (scenario_dir / "bad.yaml").write_text("plant: table2\nuncertainty: 3\n")
    with pytest.raises(Exception, match="uncertainty"):
        load_scenario("bad", scenario_dir)
    with pytest.raises(ValueError, match="unknown plant preset"):
        (scenario_dir / "bad2.yaml").write_text("plant: nope\n")
        load_scenario("bad2", scenario_dir)
    with pytest.raises(ValueError, match="unknown controllers"):
        plan_study(_study(scenario_dir, tmp_path / "o", controllers=["rise", "nope"]))
    for bad, message in [
        (dict(controllers=["rise", "rise"]), "controllers must not repeat"),
        (dict(engine="jit"), "unknown engine"),
        (dict(backend="nope"), "unknown backend"),
        (dict(gains=GainsConfig(rise=RISEConfig(k=30.0))), "gains.rise is each scenario's"),
        (dict(seed=-1), "seed must be >= 0"),
    ]:
        with pytest.raises(ValueError, match=message):
            plan_study(_study(scenario_dir, tmp_path / "o", **bad))


def test_rows_for_one_plant_equal_a_single_run_of_that_plant(scenario_dir, tmp_path):
    jobs, _, out = plan_study(_study(scenario_dir, tmp_path / "out"))
    rows = run_study(jobs, out, workers=1, progress=False)
    assert len(rows) == 2 * 3 and sorted((r["controller"], r["plant"]) for r in rows) == sorted(
        (c, p) for c in ("oracle_nod", "rise") for p in range(3)
    )
    row = next(r for r in rows if r["controller"] == "rise" and r["plant"] == 2)  # the second batch's only plant
    names = [k[len("param_") :] for k in row if k.startswith("param_")]
    alone = TrackingEnvConfig(
        backend="torch",
        uncertainty_pct=0.0,
        params={n: row[f"param_{n}"] for n in names},
        t_final=1.5,
        events=EventsConfig(load_time=1.0, load_frac=0.25),
    )
    _, values = run_controller("rise", alone, GainsConfig(rise=RISEConfig()), METRICS, progress=False, engine="modules")
    for metric in ("IAE", "CE", "IAR", "rms_1_1.5"):
        assert row[metric] == pytest.approx(float(values[metric][0]), rel=1e-12), metric


def test_eta_and_the_hold_from_the_rows():
    base = {"scenario": "s", "failed": False}
    rows = [
        {**base, "controller": "cgan_z0", "plant": 0, "IAE": 10.0, "rms_32_40": 0.2},
        {**base, "controller": "oracle_nod", "plant": 0, "IAE": 2.0, "rms_32_40": 0.01},
        {**base, "controller": "direct", "plant": 0, "IAE": 4.0, "rms_32_40": 0.02},
        {**base, "controller": "cgan_z0", "plant": 1, "IAE": 10.0, "rms_32_40": 0.3},
        {**base, "controller": "oracle_nod", "plant": 1, "IAE": 8.0, "rms_32_40": 0.5},
        {**base, "controller": "direct", "plant": 1, "IAE": 9.0, "rms_32_40": 0.4, "failed": True},
    ]
    out = with_eta_and_hold(rows)
    direct = [r for r in out if r["controller"] == "direct"]
    assert direct[0]["eta"] == pytest.approx((10 - 4) / (10 - 2)) and direct[1]["eta"] == pytest.approx(
        (10 - 9) / (10 - 8)
    )
    assert [r["oracle_holds"] for r in direct] == [True, False]
    board = leaderboard(out)["s"]["direct"]
    assert (
        board["failure_rate"] == 0.5 and board["held"] == 1 and board["IAE"]["median"] == 4.0 and board["IAE"]["n"] == 1
    )


def _half_rise(ctx):
    return ChainPart(
        rise_alone=True,
        rise=RISEConfig(k=ctx.gains.rise.k / 2, alpha=ctx.gains.rise.alpha, lambda0=ctx.gains.rise.lambda0),
    )


def test_a_controller_added_by_one_registration_appears_on_the_leaderboard(scenario_dir, tmp_path):
    spec = register_controller(Controller("half_rise_test", _half_rise))
    try:
        jobs, descriptions, out = plan_study(
            _study(
                scenario_dir,
                tmp_path / "out",
                controllers=["oracle_nod", "rise", "half_rise_test"],
                scenarios=["tiny", "tiny_random"],
            )
        )
        rows = run_study(jobs, out, workers=2, progress=False)
        text = write_results(rows, out, descriptions)
    finally:
        del CONTROLLERS[spec.name]
    assert "| half_rise_test |" in text and "## tiny_random" in text
    board = json.loads((out / "leaderboard.json").read_text())
    assert board["tiny"]["half_rise_test"]["plants"] == 3
    # a weaker regulator tracks worse, plant by plant
    by = {(r["scenario"], r["controller"], r["plant"]): r for r in rows}
    assert all(by[("tiny", "half_rise_test", p)]["IAE"] > by[("tiny", "rise", p)]["IAE"] for p in range(3))
    assert (out / "F_eta.png").stat().st_size > 0 and (out / "F_iae_cdf.png").stat().st_size > 0
    header = (out / "rows.csv").read_text().splitlines()[0].split(",")
    assert {"scenario", "controller", "plant", "IAE", "param_m2", "ref_coeffs"} <= set(header)
    # random references differ per plant (and from the paper's)
    refs = {json.dumps(by[("tiny_random", "rise", p)]["ref_coeffs"]) for p in range(3)}
    assert len(refs) == 3


def test_a_killed_study_resumes_with_every_row_once_and_the_same_numbers(scenario_dir, tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        str(ROOT / "recipes" / "benchmark.py"),
        f"scenario_dir={scenario_dir}",
        "scenarios=[tiny]",
        "controllers=[oracle_nod,rise]",
        "n_plants=4",
        "batch=1",
        "workers=1",
        f"out={out}",
        "engine=modules",
        "progress=false",
        "metrics.rms_windows=[[1.0,1.5]]",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    rows_dir = out / "rows"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(rows_dir.glob("*.json"))) < 3 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = {p.name: p.read_text() for p in rows_dir.glob("*.json")}
    assert 1 <= len(first) < 8, "the kill came before the first or after the last job"
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    after = {p.name: p.read_text() for p in rows_dir.glob("*.json")}
    assert len(after) == 8 and all(after[k] == v for k, v in first.items())  # the finished jobs were not run again
    rows = [r for text in after.values() for r in json.loads(text)]
    assert sorted((r["controller"], r["plant"]) for r in rows) == sorted(
        (c, p) for c in ("oracle_nod", "rise") for p in range(4)
    )
    fresh = tmp_path / "fresh"
    jobs, _, _ = plan_study(_study(scenario_dir, fresh, n_plants=4, batch=1))
    clean = {(r["controller"], r["plant"]): r for r in run_study(jobs, fresh, workers=1, progress=False)}
    for r in rows:
        assert r["IAE"] == clean[(r["controller"], r["plant"])]["IAE"]
    assert not list(rows_dir.glob(".*tmp*"))  # nothing half-written left behind


def test_the_ray_launcher_gives_the_rows_of_the_local_one(scenario_dir, tmp_path):
    """launcher=ray on a local cluster the run starts (and stops): the same rows as local processes (two jobs, each a
    Ray task)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    jobs, _, _ = plan_study(_study(scenario_dir, tmp_path / "local", controllers=["rise"], n_plants=2, batch=1))
    local = run_study(jobs, tmp_path / "local", workers=1, progress=False)
    on_ray = run_study(jobs, tmp_path / "ray", launcher="ray", progress=False)
    key = lambda r: (r["controller"], r["plant"])  # noqa: E731
    assert sorted(map(key, on_ray)) == sorted(map(key, local)) == [("rise", 0), ("rise", 1)]
    by = {key(r): r for r in local}
    assert all(r["IAE"] == by[key(r)]["IAE"] and r["CE"] == by[key(r)]["CE"] for r in on_ray)


def test_oracle_nod_without_a_disturbance_is_the_oracles_rows(scenario_dir, tmp_path):
    """Where d = 0 the two oracles are the same closed loop: one runs, the other takes its rows (and equals a run of
    its own)."""
    jobs, _, out = plan_study(_study(scenario_dir, tmp_path / "out", controllers=["oracle", "oracle_nod"], n_plants=2))
    assert [j.same_as for j in jobs] == [None, "oracle"]
    rows = run_study(jobs, out, workers=1, progress=False)
    by = {(r["controller"], r["plant"]): r for r in rows}
    alone = plan_study(_study(scenario_dir, tmp_path / "alone", controllers=["oracle_nod"], n_plants=2))[0]
    assert alone[0].same_as is None
    for r in run_study(alone, tmp_path / "alone", workers=1, progress=False):
        assert r["IAE"] == by[("oracle", r["plant"])]["IAE"] == by[("oracle_nod", r["plant"])]["IAE"]


@pytest.mark.parametrize("sim", ["sim1", "sim2"])
def test_the_paper_scenarios_are_the_recipes_simulations(sim):
    # paper_sim1 / paper_sim2 pose the manipulator recipe's sim1 / sim2 (README's table): the same events, reference,
    # episode, x(0), no sensor or actuator model, Table 3's gains; the recipe's plant 0 (the Table 2 plant) run in the
    # scenario's env and in the recipe's gives the same closed loop (the oracle over 3 s, sim1's payload moved to 2 s)
    import dataclasses

    import torch

    from metarl.benchmark.scenarios import scenario_env_config
    from metarl.data.steady_state import TrajectoryRanges
    from metarl.envs import TrackingEnv
    from metarl.loop.experiment import simulation_env_config

    s = load_scenario(f"paper_{sim}")
    assert s.rise == RISEConfig() and s.references == "paper" and s.uncertainty_pct == 50.0 and s.plant == "table2"
    scen = scenario_env_config(s, 1, 1, TrajectoryRanges())
    recipe = simulation_env_config(sim, TrackingEnvConfig(backend="torch"))
    for field in (
        "events",
        "reference",
        "t_final",
        "x0_on_reference",
        "sensor",
        "actuator",
        "fault",
        "friction",
        "params",
        "plant",
    ):
        assert getattr(scen, field) == getattr(recipe, field), field
    short = dict(
        uncertainty_pct=0.0,
        t_final=3.0,
        events=dataclasses.replace(recipe.events, load_time=2.0 if recipe.events.load_time else None),
    )
    logs = [
        run_controller(
            "oracle",
            dataclasses.replace(c, **short),
            GainsConfig(),
            MetricsConfig(rms_windows=[]),
            progress=False,
            engine="modules",
        )[0]
        for c in (scen, recipe)
    ]
    assert TrackingEnv(dataclasses.replace(scen, **short)).base_params.equal(
        TrackingEnv(dataclasses.replace(recipe, **short)).base_params
    )
    torch.testing.assert_close(logs[0]["x"], logs[1]["x"], rtol=0, atol=0)


def test_the_workers_of_a_killed_run_die_with_it(tmp_path):
    # a run's worker processes (the initializer of metarl.benchmark and the recipes' pools) get SIGKILL with their
    # parent:
    # a parent killed in the middle of a long job leaves no worker computing on
    script = tmp_path / "parent.py"
    script.write_text(
        "import multiprocessing as mp, os, sys, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from metarl.loop.experiment import worker_threads\n"
        "if __name__ == '__main__':\n"
        "    with ProcessPoolExecutor(2, mp_context=mp.get_context('spawn'), initializer=worker_threads, "
        "initargs=(1,)) as pool:\n"
        "        futures = [pool.submit(time.sleep, 600) for _ in range(2)]\n"
        "        time.sleep(3)\n"
        "        print(' '.join(str(p.pid) for p in pool._processes.values()), flush=True)\n"
        "        time.sleep(600)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert len(workers) == 2 and all(Path(f"/proc/{p}").exists() for p in workers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has stopped


def test_the_best_latents_are_searched_once_per_batch_and_give_the_uncached_rows(scenario_dir, tmp_path, checkpoint):
    """Every latent controller of a scenario measures its Gen(z) errors against the same best latents: the study finds
    them once per plant batch (cached in <out>/targets) and its rows equal those of each job alone, uncached."""
    from metarl.benchmark.study import run_job

    cfg = _study(
        scenario_dir,
        tmp_path / "out",
        controllers=["cgan_z0", "cgan_nominal"],
        gains=GainsConfig(cgan_checkpoint=str(checkpoint)),
    )
    jobs, _, out = plan_study(cfg)
    rows = run_study(jobs, out, workers=1, progress=False)
    assert len(list((out / "targets").glob("*.pt"))) == 2  # the two batches (plants 0-1, 2), not one per controller
    alone = [row for job in jobs for row in run_job(job)]
    assert [job.targets_dir for job in jobs] == [None] * len(jobs)
    for a, b in zip(rows, alone):
        errors = [k for k in a if k.startswith("gen_err")]
        assert errors and all(a[k] == b[k] for k in errors)
        assert a["gen_err_ratio_5"] != a["gen_err_5"]  # measured against the best latent's error, not 1
