"""Sweeps (Hydra multirun through joblib and through Ray on a local cluster), the sweep summary,
the run logger (CSV and offline wandb) and the replay-buffer notebook, end to end on tiny runs."""

import csv
import json
import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.xdist_group("sweeps")  # one worker builds the sweep the tests share
P_VALUES = (10, 40)
METRIC = "metrics/summary/sim1/direct_paper/J_p"


def tiny(checkpoint) -> list[str]:
    return [
        "controllers=[direct_paper]",
        "simulations=[sim1]",
        "population.n_plants=0",
        "env.t_final=1.5",
        "env.events.load_time=0.75",
        "run.progress=false",
        "run.workers=1",
        "logger.every=50",
        f"gains.cgan_checkpoint={checkpoint}",
    ]


def recipe(*overrides, cwd, env=None):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "manipulator.py"), *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )


@pytest.fixture(scope="module")
def sweep(checkpoint, tmp_path_factory):
    """A joblib sweep over the replay size p (CSV logger)."""
    tmp = tmp_path_factory.mktemp("sweep")
    res = recipe(
        "-m",
        *tiny(checkpoint),
        "logger.backend=csv",
        "gains.direct_paper.replay_size=" + ",".join(map(str, P_VALUES)),
        f"hydra.sweep.dir={tmp / 'joblib'}",
        cwd=tmp,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return tmp / "joblib"


def run_of(sweep_dir: Path, p: int) -> Path:
    for overrides in sweep_dir.glob("*/.hydra/overrides.yaml"):
        if f"gains.direct_paper.replay_size={p}" in yaml.safe_load(overrides.read_text()):
            return overrides.parent.parent
    raise AssertionError(f"no run with p = {p} in {sweep_dir}")


def j_p(run_dir: Path) -> float:
    return json.loads((run_dir / "metrics.json").read_text())["summary"]["sim1/direct_paper"]["J_p"]["mean"]


def test_joblib_sweep_runs_every_value_and_matches_a_single_run(sweep, checkpoint, tmp_path):
    launcher = yaml.safe_load((sweep / "multirun.yaml").read_text())["hydra"]["launcher"]["_target_"]
    assert "JoblibLauncher" in launcher
    values = {p: j_p(run_of(sweep, p)) for p in P_VALUES}
    assert values[P_VALUES[0]] != values[P_VALUES[1]]  # p reaches the controller
    # the same config outside a sweep (default logger: wandb, offline) gives the same numbers
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("WANDB_")
    }  # the recipe's own default, not the suite's
    res = recipe(
        *tiny(checkpoint),
        f"gains.direct_paper.replay_size={P_VALUES[1]}",
        f"hydra.run.dir={tmp_path / 'single'}",
        cwd=tmp_path,
        env=env,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert j_p(tmp_path / "single") == values[P_VALUES[1]]
    # wandb ran offline: its history holds the same per-step scalars as the CSV logger of the sweep's run
    from metarl.analysis.run_logging import read_wandb_history

    offline = list((tmp_path / "single" / "wandb").glob("offline-run-*"))
    assert len(offline) == 1 and not list(
        (tmp_path / "single" / "wandb").glob("run-*")
    )  # offline-run-*, never an online run-*
    rows = [r for r in read_wandb_history(offline[0]) if "sim1/direct_paper/td_error" in r]
    csv_rows = list(
        csv.reader(
            open(
                run_of(sweep, P_VALUES[1])
                / "csv"
                / "manipulator"
                / "scalars"
                / "sim1"
                / "direct_paper"
                / "td_error.csv"
            )
        )
    )
    assert len(rows) == len(csv_rows) == 30  # 1.5 s / (50 ms)
    for r, (step, value) in zip(rows, csv_rows):
        assert r["sim1/direct_paper/step"] == int(step) and r["sim1/direct_paper/td_error"] == pytest.approx(
            float(value), rel=1e-12, abs=1e-15
        )


def test_csv_scalars_are_the_logged_closed_loop(sweep):
    run = run_of(sweep, P_VALUES[0])
    log = torch.load(run / "log_sim1_direct_paper.pt", weights_only=True)
    every = int(log["every"])
    scalars = run / "csv" / "manipulator" / "scalars" / "sim1" / "direct_paper"

    def read(name):
        rows = list(csv.reader(open(scalars / f"{name}.csv")))
        return np.array([int(s) for s, _ in rows]), np.array([float(v) for _, v in rows])

    steps, err0 = read("tracking_error_0")
    assert (steps == np.arange(0, 1500, 50)).all()
    idx = steps // every
    np.testing.assert_allclose(err0, (log["ref/x"] - log["x"])[0, idx, 0].numpy(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(read("u_1")[1], log["action"][0, idx, 1].numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(read("z_0")[1], log["latent/z"][0, idx, 0].numpy(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        read("lambda_min")[1], log["critic/lambda_min"][0, idx, 0].numpy(), rtol=1e-12, atol=1e-300
    )
    np.testing.assert_allclose(read("t")[1], steps * 1e-3, rtol=1e-12)
    assert (run / "csv" / "manipulator" / "figures" / "F_Result_x_sim1.png").stat().st_size > 10_000


def test_replay_history_is_a_fifo_of_the_offered_points(sweep):
    for p in P_VALUES:
        h = torch.load(run_of(sweep, p) / "replay_sim1_direct_paper.pt", weights_only=True)
        assert int(h["p"]) == p
        t_off = h["offered/t"][:, 0].numpy()
        np.testing.assert_allclose(t_off, np.arange(len(t_off)) * int(h["record_every"]) * float(h["dt"]), atol=1e-9)
        a = h["offered/a"][:, 0].numpy()
        for k, t_now in enumerate(h["monitor/t"][:, 0].numpy()):
            held = h["monitor/held_t"][k, :, 0].numpy()
            held = np.sort(held[~np.isnan(held)])
            np.testing.assert_allclose(
                held, t_off[t_off <= t_now + 1e-9][-p:]
            )  # the p most recent, by construction of a FIFO
            A = a[np.searchsorted(t_off, held)]
            lam = np.linalg.eigvalsh(A.T @ A)
            assert abs(lam[0] - float(h["monitor/lambda_min"][k, 0])) <= 1e-9 * max(lam[-1], 1e-300)


def test_sweep_summary_command_writes_table_and_plot(sweep):
    cmd = [
        sys.executable,
        "-m",
        "metarl.analysis.sweeps",
        str(sweep),
        "--x",
        "gains.direct_paper.replay_size",
        "--metric",
        METRIC,
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    table = (sweep / "summary.md").read_text()
    for p in P_VALUES:
        assert f"| {p} | {j_p(run_of(sweep, p)):.6g} |" in table
    rows = list(csv.DictReader(open(sweep / "summary.csv")))
    assert sorted(float(r[METRIC]) for r in rows) == sorted(j_p(run_of(sweep, p)) for p in P_VALUES)
    assert (sweep / f"summary_{METRIC.replace('/', '_')}.png").stat().st_size > 10_000
    for args, message in [
        (["--metric", "metrics/summary/sim1/direct_paper/nope"], "no metric"),
        (["--x", "gains.rise.k", "--metric", METRIC], "was not swept"),
    ]:
        res = subprocess.run(
            [sys.executable, "-m", "metarl.analysis.sweeps", str(sweep), *args],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode != 0 and message in res.stderr
    res = subprocess.run(
        [sys.executable, "-m", "metarl.analysis.sweeps", str(sweep / "missing"), "--metric", METRIC],
        capture_output=True,
        text=True,
    )
    assert res.returncode != 0 and "no sweep folder" in res.stderr


def test_summary_ci_over_seeds_is_student_t(tmp_path):
    """Runs that differ only in a seed average into one point; its CI is Student t's over them."""
    from scipy import stats

    from metarl.analysis.sweeps import collect, grouped

    values = {(1, 1): 3.0, (1, 2): 4.0, (1, 3): 8.0, (2, 1): 1.0}
    for i, ((lz, seed), v) in enumerate(values.items()):
        run = tmp_path / str(i)
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "overrides.yaml").write_text(
            yaml.safe_dump([f"cgan.model.latent_dim={lz}", f"population.seed={seed}"])
        )
        (run / "metrics.json").write_text(
            json.dumps({"summary": {"J_p": {"mean": v, "ci95": 0.5 * v}}, "config": {"x": 1.0}})
        )
    (line,) = grouped(collect(tmp_path), "cgan.model.latent_dim", "metrics/summary/J_p").values()
    (x1, m1, h1, n1), (x2, m2, h2, n2) = line
    sample = np.array([3.0, 4.0, 8.0])
    lo, hi = stats.t.interval(0.95, 2, loc=sample.mean(), scale=stats.sem(sample))
    assert (x1, n1, x2, n2) == (1.0, 3, 2.0, 1) and m1 == pytest.approx(5.0) and h1 == pytest.approx((hi - lo) / 2)
    assert m2 == 1.0 and h2 == 0.5  # one run: its own CI over its plants


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_launcher_on_a_local_cluster_gives_the_joblib_numbers(sweep, checkpoint, tmp_path):
    port = _free_port()
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    ray = str(Path(sys.executable).with_name("ray"))
    start = subprocess.run(
        [
            ray,
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert start.returncode == 0, start.stderr[-2000:]
    try:
        res = recipe(
            "-m",
            "hydra/launcher=ray_cluster",
            *tiny(checkpoint),
            "logger.backend=none",
            "gains.direct_paper.replay_size=" + ",".join(map(str, P_VALUES)),
            f"hydra.sweep.dir={tmp_path / 'ray'}",
            cwd=tmp_path,
            env={**env, "RAY_ADDRESS": f"127.0.0.1:{port}"},
        )
        assert res.returncode == 0, res.stderr[-3000:]
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True, env=env, timeout=120)
    assert "Ray Launcher is launching 2 jobs" in res.stdout + res.stderr
    assert (
        "RayLauncher"
        in yaml.safe_load((tmp_path / "ray" / "multirun.yaml").read_text())["hydra"]["launcher"]["_target_"]
    )
    for p in P_VALUES:
        assert j_p(run_of(tmp_path / "ray", p)) == j_p(run_of(sweep, p))


def test_replay_buffer_notebook_executes_on_a_sweep(sweep):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(ROOT / "notebooks" / "replay_buffer_analysis.ipynb", as_version=4)
    old = {k: os.environ.get(k) for k in ("METARL_RUN", "METARL_SWEEP")}
    os.environ.update(METARL_RUN=str(run_of(sweep, P_VALUES[1])), METARL_SWEEP=str(sweep))
    try:
        NotebookClient(
            nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "notebooks")}}
        ).execute()
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert f"p = {P_VALUES[1]}, l_c = 32" in text and "logged vs recomputed lambda_min" in text and images == 4
    for p in P_VALUES:
        assert f"p = {p:4d}: J_p = {j_p(run_of(sweep, p)):.4f}" in text


def test_bad_logger_settings_fail_before_simulating(checkpoint, tmp_path):
    for overrides, message in [
        (["logger.backend=tensorboardx"], "unknown logger backend"),
        (["logger.every=15"], "must be a multiple of log_every"),
    ]:
        res = recipe(*tiny(checkpoint), *overrides, f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path)
        assert res.returncode != 0 and message in res.stderr, res.stderr[-2000:]
        assert not list((tmp_path / "bad").glob("log_*"))
