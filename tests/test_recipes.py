"""The recipes end to end on tiny settings (subprocesses, as a user runs them)."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def run(script, *overrides, cwd):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / script), *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_manipulator_recipe_writes_table_figures_and_logs(tmp_path):
    out = tmp_path / "run"
    tiny_cgan = [
        "cgan.data.n_samples=400",
        "cgan.data.samples_per_period=32",
        "cgan.model.hidden=16",
        "cgan.train.steps=20",
        "cgan.train.batch_size=32",
        f"cgan.cache={tmp_path / 'cache'}",
        "gains.indirect.steps=20",
        "gains.indirect.batch_size=32",
    ]
    res = run(
        "manipulator.py",
        "env.t_final=0.6",
        "env.events.load_time=0.3",
        "run.progress=false",
        "population.n_plants=3",
        "logger.backend=none",
        *tiny_cgan,
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (
        "%|" not in res.stderr + res.stdout
    )  # progress=false: no bar, also not the CGAN's or the indirect adaptor's training
    table = (out / "table.md").read_text()
    assert (
        "sim1/baseline" in table
        and "sim2/oracle" in table
        and "sim1/cgan_best" in table
        and "Ratio to the baseline" in table
    )
    assert (
        "| N_p | 0.00 | 0.00 | 0.00 | 31.00 |" in table
        and "sim2/direct" in table
        and "sim2/direct_paper" in table
        and "Paired ratio to the baseline" in table
    )
    assert (
        "direct z(0) = 0 (the latent prior's centre)" in table and "indirect theta-hat(0) = the nominal plant" in table
    )  # the priors, said
    assert "direct (law tracking_composite) starts from z(0) = [0.0, 0.0] (zero prior)" in res.stdout + res.stderr
    population = (out / "table_population.md").read_text()
    assert (
        "sim1/indirect" in population
        and "sim2/direct_paper" in population
        and "| eta |" in population
        and "Median [95 % CI" in population
    )
    cached = list((tmp_path / "cache").glob("cgan_*.pt"))
    assert (
        len(cached) == 2 and len([p for p in cached if "_indirect_" in p.name]) == 1
    )  # the CGAN and its indirect adaptor
    # a second run reuses the cached CGAN
    res = run(
        "manipulator.py",
        "env.t_final=0.6",
        "env.events.load_time=0.3",
        "run.progress=false",
        "controllers=[cgan_z0]",
        "simulations=[sim1]",
        "population.n_plants=0",
        "logger.backend=none",
        *tiny_cgan,
        f"hydra.run.dir={tmp_path / 'again'}",
        cwd=tmp_path,
    )
    assert res.returncode == 0 and "using the cached CGAN" in res.stdout + res.stderr
    for sim in ("sim1", "sim2"):
        for fig in ("F_Result_x", "F_Result_u", "F_z"):
            assert (out / f"{fig}_{sim}.png").stat().st_size > 10_000
    metrics = json.loads((out / "metrics.json").read_text())
    names = (
        "rise",
        "oracle",
        "oracle_nod",
        "baseline",
        "cgan_z0",
        "cgan_best",
        "indirect",
        "direct_paper",
        "direct",
        "nominal_id",
        "slotine_li",
        "slotine_li_composite",
    )
    assert set(metrics["summary"]) == {f"{s}/{c}" for s in ("sim1", "sim2") for c in names}
    assert len(metrics["population"]["per_plant"]["sim1/direct"]["J_p"]) == 3
    eta = metrics["population"]["per_plant"]["sim1/direct"]["eta"]  # eta from the per-plant IAEs of the same run
    iae = {c: metrics["population"]["per_plant"][f"sim1/{c}"]["IAE"] for c in ("direct", "cgan_z0", "oracle_nod")}
    for i, e in enumerate(eta):
        gap = iae["cgan_z0"][i] - iae["oracle_nod"][i]
        assert (e != e) if gap <= 0 else abs(e - (iae["cgan_z0"][i] - iae["direct"][i]) / gap) < 1e-9
    assert metrics["summary"]["sim1/baseline"]["J_p"]["mean"] > 0
    log = torch.load(out / "log_sim1_rise.pt", weights_only=True)
    assert log["action"].shape == (1, 60, 2) and int(log["every"]) == 10


def test_manipulator_recipe_on_another_arm_trains_and_caches_its_own_cgan(tmp_path):
    # a lighter, shorter forearm: the CGAN's data follow the env (metarl.data.family.covering_data), so the run trains
    # and
    # caches a CGAN of that arm's family (its file name hashes its data: another entry than the paper arm's)
    tiny_cgan = [
        "cgan.data.n_samples=300",
        "cgan.data.samples_per_period=32",
        "cgan.model.hidden=16",
        "cgan.train.steps=10",
        "cgan.train.batch_size=32",
        f"cgan.cache={tmp_path / 'cache'}",
    ]
    common = [
        "env.t_final=0.3",
        "env.events.load_time=0.15",
        "run.progress=false",
        "population.n_plants=0",
        "simulations=[sim1]",
        "logger.backend=none",
        "controllers=[cgan_z0,direct_paper]",
        *tiny_cgan,
    ]
    res = run(
        "manipulator.py", *common, "env.params={m2: 1.5, l2: 0.3}", f"hydra.run.dir={tmp_path / 'arm'}", cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "sim1/direct_paper" in (tmp_path / "arm" / "table.md").read_text()
    (arm_cgan,) = list((tmp_path / "cache").glob("cgan_*.pt"))
    meta = torch.load(arm_cgan, weights_only=True)["meta"]
    assert (
        meta["data_config"]["params"] == {"m2": 1.5, "l2": 0.3} and meta["data_config"]["plant"] == "manipulator2dof"
    )  # this arm's family
    assert meta["data_config"]["n_samples"] == 300  # and the fields given on the command line as given


def test_manipulator_recipe_runs_a_preset_arm_with_its_own_cgan(tmp_path):
    # plant=spong_acrobot (metarl/conf/plant): Spong's acrobot arm, rigid links, no Coulomb friction (the indirect
    # controller's EKF and adaptor meet zero nominals); every controller, single runs and a population
    from metarl.envs.presets import preset_params

    tiny_cgan = [
        "cgan.data.n_samples=300",
        "cgan.data.samples_per_period=32",
        "cgan.model.hidden=16",
        "cgan.train.steps=10",
        "cgan.train.batch_size=32",
        f"cgan.cache={tmp_path / 'cache'}",
        "gains.indirect.steps=10",
        "gains.indirect.batch_size=32",
    ]
    out = tmp_path / "acrobot"
    res = run(
        "manipulator.py",
        "plant=spong_acrobot",
        "env.t_final=0.4",
        "env.events.load_time=0.2",
        "run.progress=false",
        "population.n_plants=2",
        "logger.backend=none",
        *tiny_cgan,
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["env"]["params"] == preset_params("spong_acrobot")
    for name in ("rise", "oracle", "baseline", "cgan_z0", "indirect", "direct_paper", "direct"):
        for sim in ("sim1", "sim2"):
            assert math.isfinite(metrics["summary"][f"{sim}/{name}"]["IAE"]["mean"]), (sim, name)
    assert all(math.isfinite(v) for v in metrics["population"]["per_plant"]["sim2/indirect"]["IAE"])
    cgans = [p for p in (tmp_path / "cache").glob("cgan_*.pt") if "_indirect_" not in p.name]
    assert len(cgans) == 1
    data_cfg = torch.load(cgans[0], weights_only=True)["meta"]["data_config"]
    assert data_cfg["params"] == preset_params("spong_acrobot")  # its own CGAN, trained on the acrobot's family


TINY_AGENT = [
    "agents.env.batch_size=4",
    "agents.env.t_final=0.3",
    "agents.sac.total_frames=240",
    "agents.sac.frames_per_batch=120",
    "agents.sac.updates_per_batch=2",
    "agents.sac.batch_size=32",
    "agents.sac.eval_every=0",
]


@pytest.mark.slow
def test_manipulator_recipe_runs_the_sac_agent_and_caches_it(tmp_path):
    # controller sac: the recipe trains the residual SAC agent once (cached by its settings' hash), runs it beside RISE
    common = [
        "env.t_final=0.4",
        "env.events.load_time=0.2",
        "run.progress=false",
        "simulations=[sim1]",
        "population.n_plants=2",
        "population.controllers=[rise,sac]",
        "logger.backend=none",
        "controllers=[rise,sac]",
        f"cgan.cache={tmp_path / 'cache'}",
        *TINY_AGENT,
    ]
    res = run("manipulator.py", *common, f"hydra.run.dir={tmp_path / 'a'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    (agent,) = list((tmp_path / "cache").glob("agent_sac_*.pt"))
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert (
        math.isfinite(metrics["summary"]["sim1/sac"]["IAE"]["mean"])
        and len(metrics["population"]["per_plant"]["sim1/sac"]["IAE"]) == 2
    )
    res = run("manipulator.py", *common, f"hydra.run.dir={tmp_path / 'b'}", cwd=tmp_path)
    assert res.returncode == 0 and "using the cached sac agent" in res.stdout + res.stderr
    again = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert (
        again["summary"]["sim1/sac"] == metrics["summary"]["sim1/sac"]
    )  # the loaded checkpoint reproduces its evaluation


def test_train_agent_recipe_writes_curves_and_checkpoints(tmp_path):
    out = tmp_path / "run"
    tiny = [o.replace("agents.env.", "env.").replace("agents.sac.", "sac.") for o in TINY_AGENT]
    res = run(
        "train_agent.py",
        "seeds=[0,1]",
        *tiny,
        "eval_episodes=1",
        "progress=false",
        "logger.backend=csv",
        f"cache={tmp_path / 'cache'}",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "agent.json").read_text())
    assert set(summary["seeds"]) == {"0", "1"} and all(
        math.isfinite(s["eval_return"]) for s in summary["seeds"].values()
    )
    assert len(list((tmp_path / "cache").glob("agent_sac_*.pt"))) == 2
    assert (out / "F_agent_learning_curve_sac.png").stat().st_size > 10_000


def test_train_agent_recipe_trains_ppo(tmp_path):
    out = tmp_path / "run"
    tiny = [
        "env.batch_size=4",
        "env.t_final=0.3",
        "ppo.total_frames=240",
        "ppo.frames_per_batch=120",
        "ppo.minibatch_size=40",
        "ppo.epochs=2",
        "ppo.eval_every=0",
    ]
    res = run(
        "train_agent.py",
        "kind=ppo",
        "seeds=[0]",
        *tiny,
        "eval_episodes=1",
        "progress=false",
        "logger.backend=none",
        f"cache={tmp_path / 'cache'}",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "agent.json").read_text())
    assert math.isfinite(summary["seeds"]["0"]["eval_return"]) and summary["seeds"]["0"]["env_steps"] == 240
    (path,) = list((tmp_path / "cache").glob("agent_ppo_*.pt"))
    assert (out / "F_agent_learning_curve_ppo.png").stat().st_size > 10_000


def test_manipulator_recipe_rejects_bad_input_before_simulating(tmp_path, monkeypatch):
    # in this process, the recipe's config from the same overrides and its check (what runs before any work);
    # the command line's own path is the recipe test above and test_recipe_command_line_error_is_clear below
    import pytest
    from recipe_config import recipe_config

    from metarl.benchmark.paper import check_paper_runs as check

    monkeypatch.chdir(tmp_path)
    for overrides, message in [
        (["controllers=[rise,pid]"], "unknown controllers"),
        (["gains.rise.k=-3"], "must be finite and > 0"),
        (["env.t_final=10"], "not before t_final"),
        (["env.plant=nope"], "unknown plant"),
        (["gains.rise.lambda0=[1.0]"], "rise.lambda0 and rise.lambda1 need one entry per joint"),
        (
            ["gains.rise.lambda0=[1.0,1.0,1.0]", "gains.rise.lambda1=[1.0,1.0,1.0]"],
            "gains.rise.lambda0 and gains.rise.lambda1 need 2 entries",
        ),
        (
            ["agents.env.rise.lambda0=[1.0,1.0,1.0]", "agents.env.rise.lambda1=[1.0,1.0,1.0]"],
            "agents.env.rise.lambda0 and agents.env.rise.lambda1 need 2",
        ),
        (["agents.env.backend=nope"], "unknown agents.env.backend"),
        (["controllers=[rise,direct,direct]"], "controllers must not repeat"),
        (["simulations=[sim1,sim1]"], "simulations must not repeat"),
        (["run.engine=jit"], "unknown run.engine"),
        (["env.on_divergence=skip"], "unknown env.on_divergence"),
        (["cgan.data.plant=nope"], "unknown plant"),
        (["cgan.data.reference.offset=[0.0,0.0,0.0]"], "reference.offset, cos and sin"),
        (["env.seed=-1"], "env.seed must be >= 0"),
        (["gains.generator_refresh=0"], "gains.generator_refresh must be >= 1"),
        (
            ["simulations=[sim1]", "env.events.dist_omega=nan"],
            "dist_omega must be finite and > 0",
        ),  # checked while the disturbance is off
        (["simulations=[sim1]", "env.events.dist_omega=-10"], "dist_omega must be finite and > 0"),
        (["env.events.dist_sin=[1.0,inf]"], "dist_sin and dist_cos must be finite"),
        (["env.events.load_frac=-1.5"], "load_frac must be finite and > -1"),
    ]:
        with pytest.raises(ValueError, match=message):
            check(recipe_config("manipulator.py", "manipulator", [*overrides, f"cgan.cache={tmp_path / 'cache'}"]))
        assert not list((tmp_path / "cache").glob("*.pt"))  # failed before training a CGAN
    assert not list(tmp_path.rglob("log_*")) and not list(tmp_path.rglob("partial_*"))


def test_recipe_command_line_error_is_clear(tmp_path):
    out = tmp_path / "bad"
    res = run(
        "manipulator.py",
        "controllers=[rise,pid]",
        f"cgan.cache={tmp_path / 'cache'}",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode != 0 and "unknown controllers" in res.stderr, res.stderr[-2000:]
    assert not list(out.glob("log_*")) and not list((tmp_path / "cache").glob("*.pt"))


def test_calibration_recipe(tmp_path):
    out = tmp_path / "cal"
    res = run(
        "calibrate_metrics.py",
        "env.t_final=0.6",
        "env.events.load_time=0.3",
        "run.progress=false",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    cal = json.loads((out / "calibration.json").read_text())
    for w, m in (("q", "IAE"), ("r1", "CE"), ("r2", "IAR")):
        assert abs(cal["weights"][w] * cal["unit_weight_metrics"][m] - cal["target"][m]) < 1e-9


def _in_a_process(expression: str) -> str:
    """``expression`` printed by a fresh Python on the machine's default threads, as the recipe runs (a data set's bits,
    and so its hash, depend on the thread count of the FFT that fits its u_coeffs)."""
    imports = (
        "import torch; from metarl.data.lookup import load_lookup_table; from metarl.envs import make_plant; "
        "from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash; "
        "from metarl.loop.distillation import DistillationConfig, distill_steady_state; "
        "plant = make_plant('manipulator2dof'); "
    )
    res = subprocess.run([sys.executable, "-c", imports + f"print({expression})"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout.strip().splitlines()[-1]


def test_train_cgan_recipe_takes_d1_from_a_lookup_table_or_from_distillation(tmp_path):
    """The paper's sources (c) and (b) of D1: the checkpoint's data hash is that of the table the recipe was given,
    and of the distillation of the data's plants (drawn from data.seed) run here, not of the model's data."""
    from metarl.data.lookup import save_lookup_table
    from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data

    small = ["data.samples_per_period=32", "cgan.hidden=16", "train.steps=3", "train.batch_size=16", "held_out=20"]
    table = tmp_path / "table.npz"
    save_lookup_table(table, make_steady_state_data(SteadyStateDataConfig(n_samples=64, samples_per_period=32, seed=9)))
    out = tmp_path / "lookup"
    res = run(
        "train_cgan.py",
        *small,
        "data_source=lookup",
        f"data_file={table}",
        "progress=false",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    stored = torch.load(out / "cgan.pt", weights_only=True)["meta"]["data"]
    assert stored == _in_a_process(f"dataset_hash(load_lookup_table({str(table)!r}, 5))")
    assert stored != dataset_hash(make_steady_state_data(SteadyStateDataConfig(n_samples=64, samples_per_period=32)))
    dist = [
        "distillation.plants=3",
        "distillation.k=60",
        "distillation.alpha=5",
        "distillation.control_dt=0.001",
        "distillation.settle_periods=1",
        "distillation.settle_tol=10",
    ]
    out = tmp_path / "distilled"
    res = run(
        "train_cgan.py",
        *small,
        "data_source=distillation",
        *dist,
        "progress=false",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    expected = _in_a_process(
        "dataset_hash(distill_steady_state('manipulator2dof', plant.sample_params(3, plant.nominal_params(1)[0], "
        "plant.uncertain, 50.0, torch.Generator().manual_seed(0)), SteadyStateDataConfig().reference, 5, 32, "
        "DistillationConfig(plants=3, k=60.0, alpha=5.0, control_dt=1e-3, settle_periods=1, settle_tol=10.0))[0])"
    )
    assert torch.load(out / "cgan.pt", weights_only=True)["meta"]["data"] == expected
    res = run(
        "train_cgan.py", "data_source=lookup", "progress=false", f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path
    )
    assert res.returncode != 0 and "data_file is the look-up table of data_source=lookup" in res.stderr


def test_train_cgan_recipe_writes_figure_checkpoint_and_resumes(tmp_path):
    out = tmp_path / "cgan"
    args = [
        "data.n_samples=600",
        "data.samples_per_period=32",
        "cgan.hidden=32",
        "train.steps=40",
        "train.batch_size=64",
        "held_out=60",
        "progress=false",
    ]
    res = run("train_cgan.py", *args, f"hydra.run.dir={out}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (out / "F_CGAN.png").stat().st_size > 20_000
    diag = json.loads((out / "cgan_diagnostics.json").read_text())
    assert 0 < diag["d_real_held_out_mean"] < 1 and 0 < diag["d_fake_mean"] < 1
    ckpt = torch.load(out / "cgan.pt", weights_only=True)
    assert ckpt["step"] == 40 and ckpt["meta"]["data"] == diag["data_hash"]
    # more steps on the same checkpoint resume from step 40; other data is refused
    res = run(
        "train_cgan.py",
        *args[:-4],
        "train.steps=60",
        "train.batch_size=64",
        "held_out=60",
        "progress=false",
        f"checkpoint={out / 'cgan.pt'}",
        f"hydra.run.dir={tmp_path / 'again'}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert torch.load(out / "cgan.pt", weights_only=True)["step"] == 60
    res = run(
        "train_cgan.py",
        "data.n_samples=700",
        *args[1:],
        f"checkpoint={out / 'cgan.pt'}",
        f"hydra.run.dir={tmp_path / 'other'}",
        cwd=tmp_path,
    )
    assert res.returncode != 0 and "other data" in res.stderr


def test_latent_study_recipe(tmp_path):
    out = tmp_path / "ls"
    res = run(
        "cgan_latent_study.py",
        "latent_dims=[1,2]",
        "data.n_samples=1000",
        "data.samples_per_period=32",
        "cgan.hidden=32",
        "train.steps=30",
        "train.batch_size=64",
        "held_out=40",
        "pca_fit=100",
        "progress=false",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    rows = json.loads((out / "latent_study.json").read_text())
    assert set(rows) == {"1", "2"} and rows["2"]["pca_median"] < rows["1"]["pca_median"]  # more rank, less error
    assert (out / "F_latent_study.png").stat().st_size > 10_000
    res = run("cgan_latent_study.py", "latent_dims=[0]", f"hydra.run.dir={tmp_path / 'bad'}", cwd=tmp_path)
    assert res.returncode != 0 and "latent_dims" in res.stderr


def test_direct_paper_analysis_recipe(tmp_path, checkpoint):
    out = tmp_path / "dpa"
    res = run(
        "direct_paper_analysis.py",
        "env.t_final=2.0",
        "times=[1.0,2.0]",
        "settle=1.0",
        "progress=false",
        f"gains.cgan_checkpoint={checkpoint}",
        f"hydra.run.dir={out}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (out / "F_critic_gradient.png").stat().st_size > 10_000
    study = json.loads((out / "critic_gradient.json").read_text())
    assert set(study) == {"no probing", "probing noise 2 N m"}
    for s in study.values():
        critic, fd, cos = torch.tensor(s["critic"]), torch.tensor(s["fd"]), torch.tensor(s["cosine"])
        assert critic.shape == fd.shape == (2, 2) and torch.isfinite(fd).all()
        assert (cos.abs() <= 1 + 1e-12).all()
    res = run(
        "direct_paper_analysis.py",
        "env.batch_size=2",
        f"gains.cgan_checkpoint={checkpoint}",
        f"hydra.run.dir={tmp_path / 'bad'}",
        cwd=tmp_path,
    )
    assert res.returncode != 0 and "one plant" in res.stderr


def test_period_cost_gradient_is_a_converged_central_difference(checkpoint):
    """The twin plants' central difference with h and h / 2 agree (the period cost is smooth in z there),
    and flipping the sign of a step flips nothing (a central difference is symmetric in h)."""
    from metarl.envs import TrackingEnvConfig
    from metarl.loop.controllers import GainsConfig
    from metarl.loop.critic_analysis import period_cost_gradient

    gains = GainsConfig(cgan_checkpoint=str(checkpoint))
    env_cfg = TrackingEnvConfig(backend="torch", uncertainty_pct=0.0, t_final=3.0)
    z = torch.tensor([[0.2, -0.1]], dtype=torch.float64)
    g1, g2, g3 = (period_cost_gradient(env_cfg, gains, z, h, settle=2.0) for h in (0.1, 0.05, -0.1))
    torch.testing.assert_close(g1, g3, rtol=1e-9, atol=1e-12)
    assert float((g1 - g2).norm() / g2.norm()) < 0.1, (g1, g2)


def test_single_run_riding_in_the_population_batch_gives_the_separate_runs_numbers(checkpoint):
    """The recipe's combined batch (plant 0 the Table 2 plant, plants 1.. the population) against
    each run on its own, and sim1's copied oracle_nod against its own closed loop."""
    import dataclasses

    sys.path.insert(0, str(ROOT / "recipes"))
    import manipulator as recipe

    from metarl.benchmark import paper
    from metarl.loop.controllers import GainsConfig
    from metarl.loop.experiment import run_closed_loops, run_controller
    from metarl.modules.latent_window import LatentAdaptationConfig

    # direct's windowed law: the tracking law integrates the batched generator's float32 rounding every step, so its
    # population
    # rows differ from the separate runs' by more than rounding (its batch against alone: tests/test_latent_tracking.py)
    cfg = recipe.ManipulatorRecipe(
        controllers=["oracle", "cgan_z0", "direct"],
        gains=GainsConfig(cgan_checkpoint=str(checkpoint), direct=LatentAdaptationConfig(law="realized")),
        run=paper.RunConfig(replay_history=False, progress=False),
    )
    cfg.env = dataclasses.replace(cfg.env, t_final=0.6, events=dataclasses.replace(cfg.env.events, load_time=0.3))
    cfg.population = dataclasses.replace(
        cfg.population, n_plants=3, controllers=["oracle", "oracle_nod", "cgan_z0", "direct"]
    )
    env_cfgs = paper.check_paper_runs(cfg)
    assert paper.single_rides_along(cfg)
    singles, populations = paper.simulation_results(
        cfg,
        env_cfgs,
        run_closed_loops(
            [
                {**job, "gains": cfg.gains, "metrics": cfg.metrics, "progress": False}
                for job in paper.simulation_jobs(cfg, env_cfgs)
            ],
            1,
        ),
    )

    def apart(
        env_cfg, names, log_every
    ):  # each controller's own closed loop on these plants, with the recipe's adaptation measures
        runs = {
            name: run_controller(name, env_cfg, cfg.gains, cfg.metrics, progress=False, log_every=log_every)
            for name in names
        }
        return paper.adaptation_metrics(cfg, env_cfg, runs)[0], runs

    for sim, env_cfg in env_cfgs.items():
        assert set(singles[sim][0]) == set(cfg.controllers) and set(populations[sim]) == set(cfg.population.controllers)
        single_values, single_runs = apart(env_cfg, cfg.controllers, cfg.run.log_every)
        pop_values, _ = apart(
            paper.population_env_config(env_cfg, cfg.population, cfg.env.uncertainty_pct),
            cfg.population.controllers,
            paper.POPULATION_LOG_EVERY,
        )
        for name, (log, values) in singles[sim][0].items():
            log_apart, values_apart = single_runs[name][0], single_values[name]
            assert log.batch_size == log_apart.batch_size
            # exact for the oracle; the generator's float32 batched kernels round unlike one row's
            tol = dict(rtol=0, atol=0) if name == "oracle" else dict(rtol=1e-6, atol=1e-7)
            torch.testing.assert_close(log["x"], log_apart["x"], **tol)
            for metric in ("IAE", "CE", "J_p"):
                torch.testing.assert_close(values[metric], values_apart[metric], **tol, equal_nan=True)
        for name, values in populations[sim].items():
            for metric in ("IAE", "IAR", "eta", "gen_err_5"):
                if metric in pop_values[name]:
                    torch.testing.assert_close(
                        values[metric], pop_values[name][metric], rtol=1e-6, atol=1e-7, equal_nan=True
                    )
    env1 = paper.combined_env_config(env_cfgs["sim1"], cfg.population, cfg.env.uncertainty_pct)
    _, own = run_controller("oracle_nod", env1, cfg.gains, cfg.metrics, progress=False)
    torch.testing.assert_close(own["IAE"][1:], populations["sim1"]["oracle_nod"]["IAE"], rtol=0, atol=0)


def test_replay_history_of_plant_zero_in_a_batch_is_that_plants_own(checkpoint, tmp_path):
    """The replay history saved for plant 0 of a batch (history_plants) equals a run of plant 0 alone, every entry
    with its layout: the offered points (N, 1, ...) and the held slots (N, p, 1)."""
    from metarl.analysis.metrics import MetricsConfig
    from metarl.envs import TrackingEnvConfig
    from metarl.loop.controllers import GainsConfig
    from metarl.loop.experiment import run_controller, simulation_env_config

    gains = GainsConfig(cgan_checkpoint=str(checkpoint))
    alone = simulation_env_config(
        "sim1", TrackingEnvConfig(backend="torch", uncertainty_pct=0.0, t_final=0.6), load_time=0.3
    )
    batch = dataclasses.replace(alone, batch_size=3, uncertainty_pct=40.0, seed=2, nominal_first=True)
    for tag, cfg, plants in (("alone", alone, None), ("batch", batch, slice(0, 1))):
        run_controller(
            "direct_paper",
            cfg,
            gains,
            MetricsConfig(rms_windows=[]),
            progress=False,
            out_dir=tmp_path,
            tag=tag,
            replay_history=True,
            history_plants=plants,
        )
    a, b = (torch.load(tmp_path / f"replay_{tag}_direct_paper.pt", weights_only=True) for tag in ("alone", "batch"))
    assert set(a) == set(b) and b["monitor/held_t"].shape[1:] == (int(b["p"]), 1)
    for key in (
        a
    ):  # the torch generator's float32 GEMMs round a batch of 3 unlike one row: float32 rounding, carried by the critic
        torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, equal_nan=True)
        assert b[key].untyped_storage().nbytes() == b[key].numel() * b[key].element_size(), (
            key
        )  # plant 0's, not the batch's storage


def test_latent_size_recipe_collects_an_lz_sweep(tmp_path):
    # step 1: the manipulator recipe swept over l_z (joblib), tiny CGANs; step 2: recipes/latent_size.py on the sweep's
    # folder
    tiny_cgan = [
        "cgan.data.n_samples=300",
        "cgan.data.samples_per_period=32",
        "cgan.model.hidden=16",
        "cgan.train.steps=10",
        "cgan.train.batch_size=32",
        f"cgan.cache={tmp_path / 'cache'}",
    ]
    names = "[oracle_nod,cgan_z0,cgan_ideal,direct]"
    res = run(
        "manipulator.py",
        "-m",
        "cgan.model.latent_dim=1,2",
        "env.t_final=0.6",
        "env.events.load_time=0.3",
        "run.progress=false",
        "population.n_plants=2",
        "simulations=[sim1]",
        "run.workers=1",
        "hydra.launcher.n_jobs=1",
        "env.backend=torch",
        "run.replay_history=false",
        "logger.backend=none",
        "env.x0=[0.985,0.0]",
        "metrics.rms_windows=[[0.3,0.6]]",
        f"controllers={names}",
        f"population.controllers={names}",
        *tiny_cgan,
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    res = run(
        "latent_size.py",
        f"sweep={tmp_path / 'sweep'}",
        "held_out=10",
        "pca_fit=40",
        "references=2",
        f"hydra.run.dir={tmp_path / 'study'}",
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    study = json.loads((tmp_path / "study" / "latent_size.json").read_text())
    assert set(study) == {"1", "2"}
    for job in (tmp_path / "sweep").glob("*/metrics.json"):
        metrics = json.loads(job.read_text())
        lz = str(metrics["config"]["cgan"]["model"]["latent_dim"])
        held = metrics["population"]["median_held"]
        assert (
            study[lz]["sim1/direct/eta"] == held["sim1/direct"]["eta"]
        )  # the job's own medians over the plants the oracle holds
        assert study[lz]["held"]["median"] == metrics["population"]["held"]["sim1"][0]
        assert 0 < study[lz]["best_z_error/held_out"]["median"] and 0 < study[lz]["pca_bound/tuned"]["median"]
    assert "l_z = 1" in (tmp_path / "study" / "latent_size.md").read_text()
    assert (tmp_path / "study" / "F_latent_size.png").stat().st_size > 10_000
