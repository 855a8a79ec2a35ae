"""Computed muscle control's static optimisation against OSQP on the same problems."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
import torch

from metarl.modules.cmc import CMCConfig, static_optimisation


def osqp_solution(A, b, tau, w):
    """min |a|^2 + w |r|^2 s.t. A a - r = tau - b, 0 <= a <= 1, in (a, r) (well conditioned for OSQP)."""
    d, m = A.shape
    P = sp.block_diag([2 * sp.eye(m), 2 * w * sp.eye(d)], format="csc")
    con = sp.vstack(
        [sp.hstack([sp.eye(m), sp.csc_matrix((m, d))]), sp.hstack([sp.csc_matrix(A), -sp.eye(d)])], format="csc"
    )
    rhs = tau - b
    solver = osqp.OSQP()
    solver.setup(
        P=P,
        q=np.zeros(m + d),
        A=con,
        l=np.concatenate([np.zeros(m), rhs]),
        u=np.concatenate([np.ones(m), rhs]),
        eps_abs=1e-10,
        eps_rel=1e-10,
        max_iter=400000,
        polishing=True,
        verbose=False,
    )
    res = solver.solve()
    assert res.info.status == "solved"
    return res.x[:m]


def problems(B=5, d=3, m=162, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = (
        -torch.randn(B, d, m, generator=g, dtype=torch.float64)
        * torch.rand(B, 1, m, generator=g, dtype=torch.float64)
        * 20
    )
    b = torch.randn(B, d, generator=g, dtype=torch.float64) * 5
    tau = torch.randn(B, d, generator=g, dtype=torch.float64) * torch.tensor([50.0, 20.0, 10.0], dtype=torch.float64)
    tau[0] *= 100  # out of the muscles' reach: the activations saturate
    return A, b, tau


def test_static_optimisation_matches_osqp():
    A, b, tau = problems()
    cfg = CMCConfig()
    a, lam, achieved, iterations = static_optimisation(A, b, tau, cfg)
    assert iterations <= 15
    for i in range(A.shape[0]):
        ref = osqp_solution(A[i].numpy(), b[i].numpy(), tau[i].numpy(), cfg.torque_weight)
        np.testing.assert_allclose(a[i].numpy(), ref, atol=1e-6)
    reachable = slice(1, None)
    assert float((achieved[reachable] - tau[reachable]).abs().max()) < 1e-5  # torques met when reachable
    assert int((a[0] >= 1).sum()) > 10 and float((achieved[0] - tau[0]).abs().max()) > 100  # saturated, not failed
    assert float(a.min()) >= 0 and float(a.max()) <= 1


def test_warm_start_converges_at_once_and_to_the_same_answer():
    A, b, tau = problems(seed=1)
    cfg = CMCConfig()
    _, lam, _, _ = static_optimisation(A, b, tau, cfg)
    a_cold, _, _, _ = static_optimisation(A, b, 1.01 * tau, cfg)
    a_warm, _, _, it = static_optimisation(A, b, 1.01 * tau, cfg, lam0=lam)
    assert it <= 3
    torch.testing.assert_close(a_warm, a_cold, atol=1e-9, rtol=0)


def test_bad_input_is_rejected():
    A, b, tau = problems(B=2)
    with pytest.raises(ValueError, match="need A"):
        static_optimisation(A, b[:, :2], tau, CMCConfig())
    with pytest.raises(ValueError, match="finite"):
        static_optimisation(A, b, tau * float("nan"), CMCConfig())
    with pytest.raises(ValueError, match="torque_weight"):
        CMCConfig(torque_weight=0.0)


def test_cmc_module_stops_a_diverged_loop_naming_the_time():
    from metarl.envs.tracking_env import SimulationDiverged
    from metarl.modules.cmc import ComputedMuscleControl

    rng = np.random.default_rng(3)
    A, b = torch.from_numpy(rng.normal(size=(2, 3, 8))), torch.zeros(2, 3, dtype=torch.float64)
    u = torch.tensor([[1.0, 0.0, 0.0], [float("nan"), 0.0, 0.0]], dtype=torch.float64)
    t = torch.full((2, 1), 1.25, dtype=torch.float64)
    with pytest.raises(SimulationDiverged, match=r"t = 1\.2500 s.*plants \[1\]") as err:
        ComputedMuscleControl(CMCConfig())(
            t, u, A, b, torch.ones(2, 1, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.float64)
        )
    assert err.value.t == 1.25
