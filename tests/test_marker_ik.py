"""The trunk markers' kinematics (pytorch-kinematics on the single-joint MJCF) against MuJoCo, and their IK."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest
import torch

from metarl.envs.spine import SpineModelConfig, build_spine_model, virtual_jacobian
from metarl.planning.marker_ik import MarkerIK, MarkerKinematics, single_joint_mjcf

SITES = ["C7_marker_r", "C7_marker_l"]


@pytest.fixture(scope="module")
def kinematics():
    from myo_sim.build.compose import build_spec

    xml = build_spec("myotorso").to_xml()
    model = build_spine_model(SpineModelConfig())
    J = virtual_jacobian(model)
    names = [model.joint(i).name for i in range(model.njnt)]
    return model, J, xml, MarkerKinematics(xml, J, names, SITES)


def test_single_joint_mjcf_keeps_every_joint_one_per_body(kinematics):
    _, _, xml, _ = kinematics
    split = ET.fromstring(single_joint_mjcf(xml))
    assert all(len([c for c in b if c.tag == "joint"]) <= 1 for b in split.iter("body"))
    body_joints = lambda root: sorted(j.get("name") for b in root.iter("body") for j in b if j.tag == "joint")  # noqa: E731
    assert body_joints(split) == body_joints(ET.fromstring(xml)) and len(body_joints(split)) == 18


def test_marker_positions_match_mujoco_and_ik_recovers_the_posture(kinematics):
    model, J, _, fk = kinematics
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor([-1.2, -0.4, -0.7], dtype=torch.float64), torch.tensor([0.7, 0.4, 0.7], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(5, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        pos = fk(q)
    data = mujoco.MjData(model)
    ids = [model.site(s).id for s in SITES]
    for i in range(5):
        data.qpos[:] = J @ q[i].numpy()
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(
            pos[i].numpy(), data.site_xpos[ids], atol=1e-7
        )  # the MJCF text round trip rounds at ~1e-9 m
    q_ik, residual = MarkerIK(fk)(pos)
    torch.testing.assert_close(q_ik, q, atol=1e-6, rtol=0)
    assert float(residual.max()) < 1e-9
