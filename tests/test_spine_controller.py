"""The spine's CGAN data (MuJoCo inverse dynamics), its CGAN feedforward and the direct Meta-RL controller on
MyoTorso."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from generator_forms import with_fused_generator

from metarl import keys
from metarl.data.spine_steady_state import (
    SpineInverseDynamics,
    SpineSteadyStateDataConfig,
    cached_spine_data,
    make_spine_steady_state_data,
)
from metarl.envs.spine_env import ACTIVATION, SpineEnvConfig
from metarl.fourier import tfs_fit_period
from metarl.loop.rollout import run_closed_loop
from metarl.loop.spine import SpineGainsConfig, make_spine_loop
from metarl.modules.latent_window import LatentAdaptationConfig

SPINE_CGAN = pytest.mark.xdist_group("spine_cgan")  # the tests on the small CGAN run on one worker: it is set up once
SMALL_DATA = dict(n_samples=200)  # the recipe test passes the same settings, so it reuses this CGAN
SMALL_STEPS = 1500
SMALL_HIDDEN = 64  # the recipe's CGAN has 256: a quarter of the width trains ~4x faster and is enough for these tests


@pytest.fixture(scope="module")
def spine_cgan():
    """A small CGAN on spine data (200 samples, 1500 steps, 64 wide), and its cache folder. Cached under
    checkpoints/ (file names carry the settings' hash); the caches' own locks make the pytest-xdist
    workers that each set this module fixture up generate and train it once."""
    from pathlib import Path

    from metarl.modules.cgan import CGANConfig
    from metarl.training.cgan import CGANTrainConfig, ensure_cgan

    cache = Path(__file__).resolve().parents[1] / "checkpoints" / "test_spine"
    cfg = SpineSteadyStateDataConfig(**SMALL_DATA)
    data = cached_spine_data(cfg, cache, progress=False)
    return cache, ensure_cgan(
        cfg, CGANConfig(hidden=SMALL_HIDDEN), CGANTrainConfig(steps=SMALL_STEPS), cache, progress=False, data=data
    )


def last_period_coeffs(log, omega, dt, n_u=5):
    steps = round(2 * math.pi / omega / dt)
    last = log[:, -steps:]
    return tfs_fit_period(last[keys.ACTION], n_u, float(last[keys.TIME][0, 0, 0]), omega)[0]


def test_inverse_dynamics_torque_is_what_the_closed_loop_settles_on():
    # An uncertain spine under an 80 N load from t = 0: the virtual-DoF torque RISE + CMC requests over the
    # third period (no model: the loop finds it through the tracking error) == MuJoCo's inverse dynamics of
    # the same plant along the reference, and differs clearly from the unloaded plant's
    cfg = SpineEnvConfig(uncertainty_pct=20.0, seed=3, load_time=0.0, load_force=[0.0, 0.0, -80.0], t_final=4.5)
    loop, policy = make_spine_loop(cfg, "rise")
    env = loop.base_env
    closed = last_period_coeffs(
        run_closed_loop(loop, policy, log_keys=(keys.TIME, keys.ACTION), progress=False), env.reference.omega, env.dt
    )
    inv = SpineInverseDynamics(cfg.model)
    S = 64
    t = torch.arange(S, dtype=torch.float64) / S * (2 * math.pi / env.reference.omega)
    x, xd, xdd = (env.reference(t, r).numpy() for r in range(3))

    def coeffs(load):
        u = inv(env.factors["mass"][0], np.asarray(load), x, xd, xdd)
        return tfs_fit_period(torch.from_numpy(u)[None], 5, 0.0, env.reference.omega)[0]

    loaded, unloaded = coeffs([0.0, 0.0, -80.0]), coeffs([0.0, 0.0, 0.0])
    rel = lambda a, b: float((a - b).norm() / b.norm())  # noqa: E731
    assert rel(closed, loaded) < 0.04
    assert rel(unloaded, loaded) > 0.15
    # the plant's masses matter too: the nominal spine's torque is off by more than the loop's agreement
    nominal = tfs_fit_period(
        torch.from_numpy(inv(np.ones(inv.model.nbody), np.array([0.0, 0.0, -80.0]), x, xd, xdd))[None],
        5,
        0.0,
        env.reference.omega,
    )[0]
    assert rel(nominal, loaded) > rel(closed, loaded)


def test_spine_data_is_seeded_cached_and_checked(tmp_path):
    cfg = SpineSteadyStateDataConfig(n_samples=12, seed=4)
    a, b = make_spine_steady_state_data(cfg), make_spine_steady_state_data(cfg)
    assert all(torch.equal(a[k], b[k]) for k in a.keys())
    assert a["u_coeffs"].shape == (12, 3, 11) and a["x_coeffs"].shape == (12, 3, 3) and a["params"].shape == (12, 17)
    loaded = a["params"][:, -1] > 0
    assert bool(loaded.any()) and bool((~loaded).any())
    torch.testing.assert_close(a["load"][:, 2], -a["params"][:, -1])  # straight down, of the sampled size
    # the stored u is the TFS of the coefficients (the D1 <-> D2 encoding)
    torch.testing.assert_close(tfs_fit_period(a["u"], 5, 0.0, a["omega"][:, None, None]), a["u_coeffs"])
    first = cached_spine_data(cfg, tmp_path, progress=False)
    files = list(tmp_path.glob("spine_data_*.pt"))
    assert len(files) == 1 and all(torch.equal(first[k], a[k]) for k in a.keys())
    assert all(torch.equal(cached_spine_data(cfg, tmp_path, progress=False)[k], a[k]) for k in a.keys())
    deep = dataclasses.replace(cfg.trajectories, amplitude=[1.5, 0.1, 0.1])
    with pytest.raises(ValueError, match="range of motion"):
        make_spine_steady_state_data(dataclasses.replace(cfg, trajectories=deep))
    for bad, msg in [
        ({"load_direction": [0.0, 0.0, 0.0]}, "load_direction"),
        ({"load_fraction": 2.0}, "load_fraction"),
        ({"n_u": 40}, "cannot resolve"),
        ({"uncertainty_pct": 100.0}, "uncertainty_pct"),
    ]:
        with pytest.raises(ValueError, match=msg):
            SpineSteadyStateDataConfig(**bad)


@SPINE_CGAN
def test_spine_cgan_feedforward_beats_rise_alone(spine_cgan):
    # the CGAN's steady-state torque (learned from inverse dynamics of other spines) as feedforward, z = 0:
    # the flexion-extension error over the second period is well below RISE's alone on the same spine
    _, ckpt = spine_cgan
    cfg = SpineEnvConfig(t_final=3.0)
    rms = {}
    for name in ("rise", "cgan_z0"):
        loop, policy = make_spine_loop(cfg, name, SpineGainsConfig(cgan_checkpoint=str(ckpt)))
        log = run_closed_loop(loop, policy, log_keys=(keys.TIME, keys.POS, keys.REF_POS), progress=False)
        fe = torch.rad2deg(log[keys.POS] - log[keys.REF_POS])[0, 750:, 0]
        rms[name] = float(fe.pow(2).mean().sqrt())
    assert rms["cgan_z0"] < 0.6 * rms["rise"], rms


@SPINE_CGAN
def test_direct_on_the_spine_two_plants_adapt_as_each_alone(spine_cgan):
    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt))
    cfg = SpineEnvConfig(batch_size=2, uncertainty_pct=20.0, seed=5, t_final=0.4, load_time=0.2)
    lk = (keys.LATENT_Z, ACTIVATION, keys.POS, keys.CRITIC_V)
    loop, policy = make_spine_loop(cfg, "direct_paper", gains)
    both = run_closed_loop(loop, policy, log_keys=lk, progress=False)
    assert float(both[keys.LATENT_Z].abs().max()) > 1e-4  # z adapts
    assert not torch.allclose(both[keys.LATENT_Z][0], both[keys.LATENT_Z][1])
    factors = loop.base_env.factors
    for i in range(2):
        single, policy1 = make_spine_loop(dataclasses.replace(cfg, batch_size=1), "direct_paper", gains)
        single.base_env.set_factors({k: v[i : i + 1] for k, v in factors.items()})
        alone = run_closed_loop(single, policy1, log_keys=lk, progress=False)
        for (
            key
        ) in lk:  # the generator runs in float32, whose batched kernels round unlike one row's (as on the manipulator)
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=1e-5, atol=1e-6)


@SPINE_CGAN
def test_spine_controller_settings_are_checked(spine_cgan):
    _, ckpt = spine_cgan
    cfg = SpineEnvConfig(t_final=0.1)
    with pytest.raises(ValueError, match="unknown spine controller"):
        make_spine_loop(cfg, "oracle")
    with pytest.raises(ValueError, match="cgan_checkpoint"):
        make_spine_loop(cfg, "direct_paper")
    with pytest.raises(FileNotFoundError, match="no CGAN checkpoint"):
        make_spine_loop(cfg, "direct_paper", SpineGainsConfig(cgan_checkpoint="/nonexistent/cgan.pt"))
    with pytest.raises(ValueError, match="z_init"):
        make_spine_loop(cfg, "cgan_z0", SpineGainsConfig(cgan_checkpoint=str(ckpt), z_init=[0.0]))
    loop, _ = make_spine_loop(cfg, "rise")
    with pytest.raises(ValueError, match="factors"):
        loop.base_env.set_factors({"mass": np.ones((1, 3))})


@SPINE_CGAN
def test_spine_recipe_writes_table_figures_and_logs(tmp_path, spine_cgan):
    import subprocess
    import sys
    from pathlib import Path

    cache, _ = spine_cgan
    root = Path(__file__).resolve().parents[1]
    script = str(root / "recipes" / "spine.py")
    small = [
        f"cgan.cache={cache}",
        f"cgan.data.n_samples={SMALL_DATA['n_samples']}",
        f"cgan.train.steps={SMALL_STEPS}",
        f"cgan.model.hidden={SMALL_HIDDEN}",
    ]
    before = sorted(p.name for p in cache.iterdir() if p.suffix == ".pt")
    out = tmp_path / "run"
    res = subprocess.run(
        [
            sys.executable,
            script,
            "env.t_final=1.6",
            "env.load_time=0.8",
            "progress=false",
            "logger.backend=csv",
            *small,
            f"hydra.run.dir={out}",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (
        sorted(p.name for p in cache.iterdir() if p.suffix == ".pt") == before
    )  # the cached data set and CGAN were reused
    table = (out / "table_spine.md").read_text()
    assert "FE RMS once re-converged" in table and all(
        f"| {c} |" in table for c in ("rise", "cgan_z0", "direct_paper", "direct")
    )
    for fig in ("F_FE_q", "F_FE_Flex", "F_FE_Ext", "F_FE_z", "F_FE_error"):
        assert (out / f"{fig}.png").stat().st_size > 10_000
    for c in ("rise", "cgan_z0", "direct_paper"):
        log = torch.load(out / f"log_spine_{c}.pt", weights_only=True)
        assert log["muscle/activation"].shape == (1, 160, 162)
    assert torch.load(out / "log_spine_direct_paper.pt", weights_only=True)["latent/z"].shape == (1, 160, 2)
    # the logger's FE tracking error and z, every 100 control periods, are the logged ones
    log = torch.load(out / "log_spine_direct_paper.pt", weights_only=True)
    scalars = out / "csv" / "spine" / "scalars" / "spine" / "direct_paper"
    err = np.loadtxt(scalars / "tracking_error_0.csv", delimiter=",")
    np.testing.assert_array_equal(err[:, 0], np.arange(0, 800, 100))
    idx = err[:, 0].astype(int) // 5
    np.testing.assert_allclose(err[:, 1], (log["ref/x"] - log["x"])[0, idx, 0].numpy(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        np.loadtxt(scalars / "z_1.csv", delimiter=",")[:, 1], log["latent/z"][0, idx, 1].numpy(), rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(
        np.loadtxt(scalars / "u_2.csv", delimiter=",")[:, 1], log["action"][0, idx, 2].numpy(), rtol=1e-12, atol=1e-12
    )  # the torque command
    for args, msg in [
        (["gains.rise.lambda0=[1.0]"], "rise.lambda0 and rise.lambda1 need one entry per joint"),
        (["gains.rise.lambda0=[1.0,1.0]", "gains.rise.lambda1=[1.0,1.0]"], "need 3 entries"),
        (["controllers=[rise,oracle]"], "unknown controllers"),
    ]:
        res = subprocess.run(
            [sys.executable, script, *args, f"cgan.cache={tmp_path / 'fresh'}", f"hydra.run.dir={tmp_path / 'bad'}"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode != 0 and msg in res.stderr, res.stderr[-2000:]
        assert not (tmp_path / "fresh").exists()  # failed before generating data or training a CGAN


def test_point_to_point_references_are_plans_and_holds():
    from metarl.data.spine_steady_state import PointToPointRanges, sample_point_to_point
    from metarl.fourier import tfs_eval

    r = PointToPointRanges(jitter=0.0, static_fraction=0.3)
    C, omega = sample_point_to_point(r, 400, torch.Generator().manual_seed(1))
    assert C.shape == (400, 3, 7) and bool((C[..., 4:] == 0).all())  # zero sine terms (eq:cons_sym_TP)
    static = (C[..., 1:] == 0).all(-1).all(-1)
    assert 0.2 < float(static.float().mean()) < 0.4
    period = 2 * math.pi / omega
    assert float(period.min()) >= 4.0 and float(period.max()) <= 12.0
    start = tfs_eval(C, torch.zeros(400, dtype=torch.float64), omega)
    half = tfs_eval(C, period / 2, omega)
    moving = ~static
    torch.testing.assert_close(start[moving], torch.zeros_like(start[moving]))  # from upright ...
    lo, hi = torch.tensor(r.final_low, dtype=torch.float64), torch.tensor(r.final_high, dtype=torch.float64)
    assert bool(((half >= lo - 1e-12) & (half <= hi + 1e-12)).all())  # ... to a final posture in the box at T / 2
    torch.testing.assert_close(start[static], half[static])  # a hold stays put


def direct_within(law: str = "realized", **settings) -> LatentAdaptationConfig:
    """direct's law with z adapting within a short episode: blocks of half the 1.5 s reference's period (375 control
    periods), steps from the first block on (the defaults wait for a full 3 s window and t = 2 s)."""
    return LatentAdaptationConfig(law=law, blocks_per_period=2, start=0.0, min_blocks=1, **settings)


FUSED_CASES = {  # controller, direct's law (None: the default), t_final, hold_after (P2PREG's held posture)
    "rise": ("rise", None, 0.5, None),
    "direct_paper": ("direct_paper", None, 0.5, None),
    "cgan_z0-hold": ("cgan_z0", None, 1.0, 0.75),  # Gen(z(0)) anew for the held posture's label at t = 0.75 s
    "direct": ("direct", direct_within(), 1.6, None),  # z steps at the blocks' ends, t = 0.75 s and 1.5 s
    "direct-advantage": ("direct", direct_within("advantage", horizon=1), 1.6, None),  # the dither and block cost
    "direct-fel-hold": ("direct", direct_within("fel"), 1.6, 0.75),  # the held posture's label from t = 0.75 s
}


@SPINE_CGAN
@pytest.mark.parametrize("law", ["tracking", "tracking_composite"])
def test_the_tracking_laws_run_on_the_spine_in_the_module_chain(spine_cgan, law):
    """The spine's fused loop has direct's windowed laws only: auto runs a tracking law on the module chain, fused says
    why."""
    from metarl.loop.fused.spine import spine_engine

    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt), direct=direct_within(law, tracking_gain=3.0))
    assert spine_engine("auto", "direct", gains) == "modules"
    with pytest.raises(ValueError, match="windowed laws on the spine"):
        spine_engine("fused", "direct", gains)
    cfg = SpineEnvConfig(batch_size=2, uncertainty_pct=20.0, seed=5, t_final=0.8, load_time=0.2)
    log = run_closed_loop(*make_spine_loop(cfg, "direct", gains), progress=False)
    z = log[keys.LATENT_Z]
    assert (
        float((z[:, -1] - z[:, 0]).abs().max()) > 1e-4 and torch.isfinite(log["action"]).all()
    )  # z adapts, every step
    assert log[keys.ADAPT_UPDATES][:, -1, 0].tolist() == [z.shape[1] - 1] * 2


@SPINE_CGAN
@pytest.mark.parametrize("case", list(FUSED_CASES))
def test_fused_spine_loop_equals_the_module_chain(spine_cgan, case):
    from metarl.envs.spine_env import MARKERS
    from metarl.loop.fused.spine import FusedSpineLoop
    from metarl.loop.rollout import LOG_KEYS
    from metarl.modules.cmc import CMC_TORQUE

    controller, direct, t_final, hold_after = FUSED_CASES[case]
    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt), **({"direct": direct} if direct is not None else {}))
    cfg = SpineEnvConfig(
        batch_size=2, uncertainty_pct=20.0, seed=5, t_final=t_final, load_time=0.2, hold_after=hold_after
    )
    lk = (*LOG_KEYS, ACTIVATION, CMC_TORQUE, MARKERS)
    loop, policy = make_spine_loop(cfg, controller, gains)
    # the torch modules with the fused loop's generator (tests/generator_forms.py): the laws meet their compiled forms
    # to float64 rounding
    chain = run_closed_loop(loop, with_fused_generator(policy), log_keys=lk, progress=False, log_every=3, chunk=64)
    fused_loop = FusedSpineLoop(cfg, controller, gains)
    fused = fused_loop.run(log_keys=lk, progress=False, log_every=3, chunk=64)
    assert set(chain.keys(True, True)) == set(fused.keys(True, True))
    assert chain.shape == fused.shape == (2, math.ceil(round(t_final / cfg.control_dt) / 3))
    if controller in ("direct_paper", "direct"):
        assert float(fused[keys.LATENT_Z].abs().max()) > 1e-3  # z adapts
    if controller == "direct":
        assert {*fused[keys.ADAPT_UPDATES][:, -1, 0].tolist()} == {2.0}  # at both blocks' ends
        assert fused.get(keys.CRITIC_VALUE, None) is None  # the compiled step's critic columns: not this law's
    for key in chain.keys(True, True):
        # lambda_min ~1e-8 of lambda_max: rounding relative to lambda_max
        atol = 1e-12 if key == keys.REPLAY_LAMBDA_MIN else 1e-8
        torch.testing.assert_close(fused[key], chain[key], rtol=1e-7, atol=atol, msg=lambda m: f"{key}: {m}")
    if controller == "direct":  # a second run of the loop gives the same numbers (its replay, state and dither anew)
        again = fused_loop.run(log_keys=lk, progress=False, log_every=3, chunk=64)
        assert all(torch.equal(again[key], fused[key]) for key in fused.keys(True, True))


@SPINE_CGAN
def test_fused_direct_on_two_spines_adapts_as_each_alone(spine_cgan):
    from metarl.loop.fused.spine import FusedSpineLoop

    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt), direct=direct_within())
    cfg = SpineEnvConfig(batch_size=2, uncertainty_pct=20.0, seed=5, t_final=1.6, load_time=0.2)
    lk = (keys.LATENT_Z, keys.POS, keys.ACTION, keys.ADAPT_RESIDUAL, ACTIVATION)
    both_loop = FusedSpineLoop(cfg, "direct", gains)
    both = both_loop.run(log_keys=lk, progress=False)
    assert not torch.allclose(both[keys.LATENT_Z][0, -1], both[keys.LATENT_Z][1, -1])  # each spine its own z
    for i in range(2):
        single = FusedSpineLoop(dataclasses.replace(cfg, batch_size=1), "direct", gains)
        single.env.set_factors({k: v[i : i + 1] for k, v in both_loop.env.factors.items()})
        alone = single.run(log_keys=lk, progress=False)
        for key in lk:  # the update's batched solves and einsums round unlike one row's
            torch.testing.assert_close(both[key][i], alone[key][0], rtol=1e-7, atol=1e-8, msg=lambda m: f"{key}: {m}")


@SPINE_CGAN
def test_fused_spine_loop_equals_the_torch_module_chain_at_a_large_batch(spine_cgan):
    # 128 spines: the chain of torch modules against the fused loop's kernels, at a batch where both refresh the
    # generator with torch's GEMMs (GENERATOR_BELOW)
    from metarl.envs.spine_env import MARKERS
    from metarl.loop.fused.generator import GENERATOR_BELOW
    from metarl.loop.fused.spine import FusedSpineLoop
    from metarl.loop.rollout import LOG_KEYS
    from metarl.modules.cmc import CMC_TORQUE

    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt))
    cfg = SpineEnvConfig(batch_size=128, uncertainty_pct=20.0, seed=5, t_final=0.04)
    assert cfg.batch_size >= GENERATOR_BELOW
    lk = (*LOG_KEYS, ACTIVATION, CMC_TORQUE, MARKERS)
    chain = run_closed_loop(*make_spine_loop(cfg, "direct_paper", gains), log_keys=lk, progress=False, chunk=32)
    fused = FusedSpineLoop(cfg, "direct_paper", gains).run(log_keys=lk, progress=False, chunk=32)
    for key in chain.keys(True, True):
        atol = 1e-12 if key == keys.REPLAY_LAMBDA_MIN else 1e-8
        torch.testing.assert_close(fused[key], chain[key], rtol=1e-7, atol=atol, msg=lambda m: f"{key}: {m}")


@SPINE_CGAN
def test_fused_spine_divergence_names_the_time_as_the_chain(spine_cgan):
    from metarl.envs.tracking_env import SimulationDiverged
    from metarl.loop.fused.spine import FusedSpineLoop

    _, ckpt = spine_cgan
    gains = SpineGainsConfig(cgan_checkpoint=str(ckpt))
    cfg = SpineEnvConfig(t_final=1.0, max_angle=0.05)  # the flexion reaches 0.05 rad within ~0.1 s
    errors = []

    def chain_run():
        loop, policy = make_spine_loop(cfg, "direct_paper", gains)
        return run_closed_loop(loop, with_fused_generator(policy), progress=False)  # the generator as the fused loop's

    for run in (chain_run, lambda: FusedSpineLoop(cfg, "direct_paper", gains).run(progress=False)):
        with pytest.raises(SimulationDiverged) as info:
            run()
        errors.append(info.value)
    chain, fused = errors
    assert fused.t == chain.t and str(fused).split("; state")[0] == str(chain).split("; state")[0]
    assert fused.log.shape == chain.log.shape
    torch.testing.assert_close(fused.log[keys.POS], chain.log[keys.POS], rtol=1e-7, atol=1e-8)
    with pytest.raises(ValueError, match="spine controllers"):
        FusedSpineLoop(cfg, "oracle", gains)
    with pytest.raises(ValueError, match="fixed RISE beta"):
        FusedSpineLoop(cfg, "direct", dataclasses.replace(gains, rise=dataclasses.replace(gains.rise, beta_rate=1.0)))


def test_auto_runs_every_spine_controller_fused():
    from metarl.loop.fused.spine import SPINE_FUSED, spine_engine

    gains = SpineGainsConfig()
    assert {"rise", "cgan_z0", "direct_paper", "direct"} <= set(SPINE_FUSED)
    assert all(spine_engine("auto", c, gains) == "fused" for c in SPINE_FUSED)
    probing = dataclasses.replace(gains, direct_paper=dataclasses.replace(gains.direct_paper, probe_std=0.1))
    assert spine_engine("auto", "direct_paper", probing) == "modules"
    assert spine_engine("auto", "direct", probing) == "fused"  # direct_paper's probing is not direct's
