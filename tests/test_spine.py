"""MyoTorso: muscle sets, the virtual-DoF coupling, the muscles' torque model and CMC on it."""

import collections

import mujoco
import numpy as np
import pytest
import torch
from test_cmc import osqp_solution

from metarl.envs.spine import (
    SPINE_DOFS,
    SpineModelConfig,
    build_spine_model,
    muscle_group,
    muscle_torque_model,
    select_muscles,
    virtual_jacobian,
)
from metarl.modules.cmc import CMCConfig, static_optimisation


@pytest.fixture(scope="module")
def spine():
    model = build_spine_model(SpineModelConfig())
    return model, select_muscles(model, "paper162"), virtual_jacobian(model)


def posture(model, J, q_virtual, qd_virtual=(0.0, 0.0, 0.0)):
    data = mujoco.MjData(model)
    data.qpos[:] = J @ np.asarray(q_virtual)  # every joint is a hinge: qpos and qvel share the indexing
    data.qvel[:] = J @ np.asarray(qd_virtual)
    mujoco.mj_forward(model, data)
    return data


def test_muscle_sets(spine):
    model, ids, _ = spine
    names = [model.actuator(i).name for i in ids]
    groups = collections.Counter(muscle_group(n) for n in names)
    assert groups == {"rect_abd": 2, "EO": 12, "IO": 12, "IL": 24, "LTpT": 42, "LTpL": 10, "QL": 36, "MF": 24}
    assert sum(groups.values()) == 162
    mf = {n[:-2] for n in names if n.startswith("MF")}
    assert {n for n in names if n.startswith("MF")} == {s + side for s in mf for side in ("_r", "_l")}  # symmetric
    assert not any("laminar" in n for n in names if n.startswith("MF_m1") or n.startswith("MF_m2"))
    assert len(select_muscles(model, "all210")) == 210
    with pytest.raises(ValueError, match="unknown muscle set"):
        SpineModelConfig(muscles="most")


def test_virtual_jacobian_satisfies_the_joint_equalities(spine):
    model, _, J = spine
    data = posture(model, J, (-0.4, 0.2, 0.3))
    eq_rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    assert eq_rows.sum() == model.neq and float(np.abs(data.efc_pos[eq_rows]).max()) < 1e-12
    assert [model.joint(int(np.argmax(J[:, v] * (np.abs(J[:, v]) == 1)))).name for v in range(3)] == list(SPINE_DOFS)


def test_torque_model_is_mujocos(spine):
    model, ids, J = spine
    rng = np.random.default_rng(0)
    for q, qd in [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((-0.6, 0.1, -0.2), (1.0, -0.3, 0.2)),
        ((0.3, -0.2, 0.4), (-0.5, 0.4, 0.0)),
    ]:
        data = posture(model, J, q, qd)
        A, b = muscle_torque_model(model, data, ids, J)
        a = rng.random(len(ids))
        data.ctrl[:] = 0.0
        data.ctrl[ids] = a
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(A @ a + b, J.T @ data.qfrc_actuator, rtol=1e-10, atol=1e-9)
    # flexion is negative flex_extension: the rectus abdominis pulls it negative, the iliocostalis positive
    names = [model.actuator(i).name for i in ids]
    A, _ = muscle_torque_model(model, posture(model, J, (0.0, 0.0, 0.0)), ids, J)
    assert all(A[0, k] < 0 for k, n in enumerate(names) if n.startswith("rect_abd"))
    assert all(A[0, k] > 0 for k, n in enumerate(names) if n.startswith("IL"))


def test_cmc_on_the_spine_matches_osqp(spine):
    model, ids, J = spine
    cfg = CMCConfig()
    problems = [
        ((-0.5, 0.0, 0.0), (-40.0, 0.0, 0.0)),
        ((0.2, 0.1, 0.0), (60.0, -10.0, 3.0)),
        ((-0.9, -0.2, 0.3), (-300.0, 50.0, 20.0)),
    ]
    As, bs, taus = [], [], []
    for q, tau in problems:
        A, b = muscle_torque_model(model, posture(model, J, q), ids, J)
        As.append(A)
        bs.append(b)
        taus.append(np.asarray(tau))
    A, b, tau = (torch.tensor(np.stack(x)) for x in (As, bs, taus))
    a, _, achieved, _ = static_optimisation(A, b, tau, cfg)
    for i in range(len(problems)):
        np.testing.assert_allclose(a[i].numpy(), osqp_solution(As[i], bs[i], taus[i], cfg.torque_weight), atol=1e-6)
    assert float((achieved[:2] - tau[:2]).abs().max()) < 1e-4


def spine_loop(cfg):
    from metarl.loop.spine import SPINE_RISE, SpineGainsConfig, make_spine_loop

    return make_spine_loop(cfg, "rise", SpineGainsConfig(rise=SPINE_RISE, cmc=CMCConfig()))


def test_spine_env_specs_fast_path_and_seeding():
    from torchrl.envs.utils import check_env_specs

    from metarl.envs.spine_env import ACTIVATION, SpineEnvConfig
    from metarl.loop.rollout import run_closed_loop

    cfg = SpineEnvConfig(batch_size=2, uncertainty_pct=20.0, seed=3, t_final=0.1, load_time=0.05)
    loop, policy = spine_loop(cfg)
    check_env_specs(loop)
    f = loop.base_env.factors
    assert not np.allclose(f["mass"][0], f["mass"][1]) and np.abs(f["peak_force"] - 1).max() <= 0.2
    again, _ = spine_loop(cfg)
    assert all(np.array_equal(f[k], again.base_env.factors[k]) for k in f)  # the same seed, the same plants
    fast = run_closed_loop(loop, policy, log_keys=("x", ACTIVATION, ("plant", "load_on")), progress=False)
    slow = loop.rollout(loop.base_env.n_steps, policy, break_when_any_done=False)
    torch.testing.assert_close(fast["x"], slow["x"], rtol=0, atol=1e-12)
    torch.testing.assert_close(fast[ACTIVATION], slow[ACTIVATION], rtol=0, atol=1e-12)
    on = fast["plant", "load_on"][0, :, 0]
    assert not bool(on[:25].any()) and bool(on[26:].all())  # the load from t = 0.05 s (step 25) on


def test_rise_with_cmc_tracks_flexion_extension():
    # RISE producing virtual-DoF torques, CMC turning them into activations: flexion to 50 deg
    # and back every 1.5 s is tracked to well under the paper's 2 deg RMS within two periods
    from metarl.envs.spine_env import SpineEnvConfig
    from metarl.loop.rollout import run_closed_loop

    loop, policy = spine_loop(SpineEnvConfig(t_final=3.0))
    log = run_closed_loop(loop, policy, progress=False)
    err = torch.rad2deg(log["x"] - log["ref", "x"])[0]
    assert float(torch.rad2deg(log["ref", "x"][0, :, 0]).min()) == pytest.approx(-50.0, abs=0.1)  # negative = flexion
    second = err[err.shape[0] // 2 :]
    assert float(second[:, 0].pow(2).mean().sqrt()) < 2.0 and float(second[:, 1:].abs().max()) < 0.5


def test_bad_spine_settings_are_rejected():
    from metarl.envs.spine_env import SpineEnvConfig

    for bad, msg in [
        ({"batch_size": 0}, "batch_size"),
        ({"uncertainty_pct": 120.0}, "uncertainty_pct"),
        ({"load_time": 50.0}, "load_time"),
        ({"load_force": [1.0, 2.0]}, "load_force"),
        ({"control_dt": float("nan")}, "control_dt"),
    ]:
        with pytest.raises(ValueError, match=msg):
            SpineEnvConfig(**bad)


def test_p2p_recipe_plans_tracks_and_draws(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = str(root / "recipes" / "spine_p2p.py")
    small = [
        f"cgan.cache={tmp_path / 'cache'}",
        "cgan.data.n_samples=200",
        "cgan.train.steps=100",
    ]  # a small CGAN: the plumbing, not its quality
    for args, figs in [
        (["t_final=3.0", "plan.obstacle=null"], ("F_OSC_Mark", "F_OSC_Flex", "F_OSC_Ext", "F_P2POSC_q")),
        (
            ["mode=P2PREG", "reg_reach_time=1.0", "t_final=2.0", "plan.obstacle=null", "controllers=[direct_paper]"],
            ("F_REG", "F_P2PREG_q"),
        ),
    ]:
        out = tmp_path / ("reg" if "mode=P2PREG" in args else "osc")
        res = subprocess.run(
            [sys.executable, script, *args, *small, "progress=false", "logger.backend=none", f"hydra.run.dir={out}"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert res.returncode == 0, res.stderr[-3000:]
        for fig in figs:
            assert (out / f"{fig}.png").stat().st_size > 10_000
        mode = "P2PREG" if "mode=P2PREG" in args else "P2POSC"
        result = json.loads((out / f"{mode}.json").read_text())
        for name in ("direct_paper",) if mode == "P2PREG" else ("rise", "direct_paper"):
            summary = result["summary"][name]
            assert summary["marker_rms_mm"] < 5.0 and max(summary["rms_error_deg"]) < 2.0
            assert (out / f"log_{mode}_{name}.pt").is_file()
        np.testing.assert_allclose(
            result["q_f_deg"], np.degrees([-1.0, 0.15, 0.1]), atol=1e-3
        )  # the IK of the default final markers
    res = subprocess.run(
        [
            sys.executable,
            script,
            "controllers=[rise,oracle]",
            f"cgan.cache={tmp_path / 'fresh'}",
            f"hydra.run.dir={tmp_path / 'bad'}",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode != 0 and "unknown controllers" in res.stderr and not (tmp_path / "fresh").exists()


def test_held_reference_is_labelled_by_its_constant():
    # P2PREG: from hold_after on the reference holds its value at rest, and the observed TFS coefficients
    # (the CGAN controllers' label) describe that constant
    from metarl import keys
    from metarl.envs.spine_env import SpineEnv, SpineEnvConfig
    from metarl.fourier import tfs_eval

    env = SpineEnv(SpineEnvConfig(t_final=0.6, hold_after=0.3))
    env.reset()
    act = torch.full((1, env.n_muscles), 0.05, dtype=torch.float64)
    for k in range(1, 300):
        obs = env.advance(act)
        t = obs[keys.TIME][:, 0]
        described = tfs_eval(obs[keys.REF_COEFFS], t, obs[keys.REF_OMEGA][:, 0])
        if k >= 150:
            torch.testing.assert_close(
                described, obs[keys.REF_POS]
            )  # the constant's coefficients give the held posture
            assert float(obs[keys.REF_VEL].abs().max()) == 0.0
        elif k == 149:
            assert not torch.allclose(obs[keys.REF_COEFFS], env._coeffs_hold)
            torch.testing.assert_close(described, obs[keys.REF_POS])  # the periodic plan before the hold
