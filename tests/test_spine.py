"""MyoTorso: muscle sets, the virtual-DoF coupling, the muscles' torque model and CMC on it."""

import collections

import mujoco
import numpy as np
import pytest
import torch

from metarl.envs.spine import SPINE_DOFS, SpineModelConfig, build_spine_model, muscle_group, muscle_torque_model, select_muscles, virtual_jacobian
from metarl.modules.cmc import CMCConfig, static_optimisation
from test_cmc import osqp_solution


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
    for q, qd in [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((-0.6, 0.1, -0.2), (1.0, -0.3, 0.2)), ((0.3, -0.2, 0.4), (-0.5, 0.4, 0.0))]:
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
    problems = [((-0.5, 0.0, 0.0), (-40.0, 0.0, 0.0)), ((0.2, 0.1, 0.0), (60.0, -10.0, 3.0)), ((-0.9, -0.2, 0.3), (-300.0, 50.0, 20.0))]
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
