"""Trajectory planning in TFS space: the convex plan against its closed form, bounds, the obstacle (DCCP)."""

import math

import numpy as np
import pytest

from metarl.fourier import tfs_kernel
from metarl.planning.tfs_planning import TrajectoryPlanConfig, analytic_symmetric_plan, kernel, plan_tfs

Q0, QF = np.array([0.0, 0.0, 0.0]), np.array([-0.8, 0.2, 0.1])


def test_kernel_is_the_fourier_modules():
    import torch

    t = np.linspace(0, 3, 7)
    np.testing.assert_allclose(kernel(t, 1.3, 3), tfs_kernel(torch.tensor(t), 1.3, 3).numpy())


@pytest.mark.parametrize("nx", [1, 2, 3, 4])
def test_obstacle_free_plan_is_the_closed_form_minimum(nx):
    C, report = plan_tfs(Q0, QF, TrajectoryPlanConfig(n_harmonics=nx))
    np.testing.assert_allclose(C, analytic_symmetric_plan(Q0, QF, nx), atol=1e-7)
    w = 2 * math.pi / 5.0
    ends = C @ kernel(np.array([0.0, 2.5, 5.0]), w, nx).T
    np.testing.assert_allclose(ends.T, [Q0, QF, Q0], atol=1e-8)
    assert report["status"] == "optimal"


def test_range_of_motion_is_kept():
    # q_min is q_f itself on the flexion DoF (active at T / 2) and 0.3 rad below it on the others
    free, _ = plan_tfs(Q0, QF, TrajectoryPlanConfig())
    cfg = TrajectoryPlanConfig(q_min=list(QF - [0.0, 0.3, 0.3]), q_max=[0.5, 0.5, 0.5])
    C, report = plan_tfs(Q0, QF, cfg)
    tau = np.arange(cfg.samples) * cfg.period / cfg.samples
    path = C @ kernel(tau, 2 * math.pi / cfg.period, cfg.n_harmonics).T
    assert (path >= np.asarray(cfg.q_min)[:, None] - 1e-7).all() and (path <= 0.5 + 1e-7).all()
    assert report["cost"] >= float((np.array([0, 1, 4, 9, 1, 4, 9]) * free**2).sum()) - 1e-9


def test_obstacle_is_avoided_by_dccp():
    cfg = TrajectoryPlanConfig(obstacle=[-0.4, 0.15, 0.05], obstacle_distance=0.04)
    free, free_report = plan_tfs(Q0, QF, TrajectoryPlanConfig(obstacle=cfg.obstacle, obstacle_distance=1e-12))
    assert free_report["min_obstacle_distance2"] < 0.01  # the straight plan runs through the obstacle
    C, report = plan_tfs(Q0, QF, cfg)
    tau = np.arange(cfg.samples) * cfg.period / cfg.samples
    path = C @ kernel(tau, 2 * math.pi / cfg.period, cfg.n_harmonics).T
    d2 = ((path - np.asarray(cfg.obstacle)[:, None]) ** 2).sum(0)
    assert d2.min() >= cfg.obstacle_distance - 2e-3  # DCCP's slack tolerance
    ends = C @ kernel(np.array([0.0, 2.5]), 2 * math.pi / cfg.period, cfg.n_harmonics).T
    np.testing.assert_allclose(ends.T, [Q0, QF], atol=1e-6)
    np.testing.assert_allclose(C[:, 4:], 0.0, atol=1e-8)  # no sine terms
    assert report["cost"] > free_report["cost"]


def test_bad_plans_are_rejected():
    with pytest.raises(ValueError, match="outside the range of motion"):
        plan_tfs(Q0, QF, TrajectoryPlanConfig(q_min=[-0.5, -1, -1]))
    with pytest.raises(ValueError, match="inside the obstacle"):
        plan_tfs(Q0, QF, TrajectoryPlanConfig(obstacle=[-0.79, 0.2, 0.1], obstacle_distance=0.01))
    with pytest.raises(ValueError, match="needs 3 finite values"):
        plan_tfs(Q0, QF, TrajectoryPlanConfig(q_max=[1.0]))
    with pytest.raises(ValueError, match="period"):
        TrajectoryPlanConfig(period=0.0)
