"""The analytic manipulator model against the paper's eq5.1111 written out independently, and the
two physics backends against each other."""

import math

import numpy as np
import pytest
import torch

from metarl.envs import FrictionConfig, Manipulator2DoF, TrackingEnv, TrackingEnvConfig


def eq5_1111_numpy(x, xd, xdd, m1, m2, l1, l2, fs1, fs2, fv1, fv2, g):
    """u of eq5.1111, typed from the paper (d = 0)."""
    e1, e2, e3, e4 = (m1 + m2) * l1**2, m2 * l2**2, m2 * l1 * l2, g / l1
    tf1 = fs1 * np.sign(xd[0]) + fv1 * xd[0]
    tf2 = fs2 * np.sign(xd[1]) + fv2 * xd[1]
    u1 = (
        (e1 + e2 + 2 * e3 * math.cos(x[1])) * xdd[0]
        + (e2 + e3 * math.cos(x[1])) * xdd[1]
        - e3 * (2 * xd[0] * xd[1] + xd[1] ** 2) * math.sin(x[1])
        + e4 * e1 * math.cos(x[0])
        + e3 * e4 * math.cos(x[0] + x[1])
        + tf1
    )
    u2 = (
        (e2 + e3 * math.cos(x[1])) * xdd[0]
        + e2 * xdd[1]
        + e3 * xd[0] ** 2 * math.sin(x[1])
        + e3 * e4 * math.cos(x[0] + x[1])
        + tf2
    )
    return np.array([u1, u2])


def random_states(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda s: (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * s  # noqa: E731
    return r(3.0), r(5.0), r(20.0)


def test_inverse_dynamics_matches_paper_equation():
    plant = Manipulator2DoF()
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=16, seed=3))
    params = env.base_params
    q, qd, qdd = random_states(16)
    u = plant.inverse_dynamics(q, qd, qdd, plant.prepare(params))
    for i in range(16):
        named = dict(zip(plant.param_names, params[i].tolist()))
        assert (named["com1"], named["com2"], named["gyr1"], named["gyr2"]) == (
            1.0,
            1.0,
            0.0,
            0.0,
        )  # point masses at the ends
        ref = eq5_1111_numpy(
            q[i].numpy(),
            qd[i].numpy(),
            qdd[i].numpy(),
            *(named[k] for k in ("m1", "m2", "l1", "l2", "fs1", "fs2", "fv1", "fv2", "g")),
        )
        np.testing.assert_allclose(u[i].numpy(), ref, rtol=1e-12, atol=1e-10)


def rigid_arm_numpy(x, xd, xdd, m1, m2, l1, l2, lc1, lc2, I1, I2, fv1, fv2, g):
    """u of a planar 2R arm with rigid links (centre of mass lc_i from joint i, inertia I_i about it), typed
    from Spong, Hutchinson & Vidyasagar (2006), eq. 7.87-7.89 (d11, d12, d22, the Christoffel terms and the
    potential energy's gradient), with x_1 from the horizontal; viscous friction only."""
    c2, s2 = math.cos(x[1]), math.sin(x[1])
    d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + I1 + I2
    d12 = m2 * (lc2**2 + l1 * lc2 * c2) + I2
    d22 = m2 * lc2**2 + I2
    h = -m2 * l1 * lc2 * s2
    phi2 = m2 * lc2 * g * math.cos(x[0] + x[1])
    phi1 = (m1 * lc1 + m2 * l1) * g * math.cos(x[0]) + phi2
    u1 = d11 * xdd[0] + d12 * xdd[1] + h * xd[1] * xd[0] + h * (xd[0] + xd[1]) * xd[1] + phi1 + fv1 * xd[0]
    u2 = d12 * xdd[0] + d22 * xdd[1] - h * xd[0] ** 2 + phi2 + fv2 * xd[1]
    return np.array([u1, u2])


# the presets' published values (the sources cited in metarl/conf/plant), as lc_i and I_i: no com/gyr conversion
PUBLISHED = {
    "corke_twolink": dict(m1=1.0, m2=1.0, l1=1.0, l2=1.0, lc1=0.5, lc2=0.5, I1=0.0, I2=0.0, fv1=0.0, fv2=0.0, g=9.8),
    "spong_acrobot": dict(
        m1=1.0, m2=1.0, l1=1.0, l2=2.0, lc1=0.5, lc2=1.0, I1=0.083, I2=0.33, fv1=0.1, fv2=0.1, g=9.81
    ),
}


@pytest.mark.parametrize("preset", sorted(PUBLISHED))
def test_preset_arms_match_the_textbook_rigid_arm(preset):
    """A preset's plant (com/gyr in its config file) against the rigid-arm equations written from the published lc_i,
    I_i."""
    from metarl.envs.presets import preset_params

    plant = Manipulator2DoF()
    params = plant.nominal_params(12, **preset_params(preset))
    q, qd, qdd = random_states(12, seed=4)
    u = plant.inverse_dynamics(q, qd, qdd, plant.prepare(params))
    pub = PUBLISHED[preset]
    for i in range(12):
        ref = rigid_arm_numpy(q[i].numpy(), qd[i].numpy(), qdd[i].numpy(), **pub)
        np.testing.assert_allclose(u[i].numpy(), ref, rtol=1e-12, atol=1e-10)


def test_link_parameters_are_checked():
    plant = Manipulator2DoF()
    for bad in ({"com1": -0.1}, {"gyr2": -0.2}, {"com2": 0.0, "gyr2": 0.0}):
        with pytest.raises(ValueError, match="link [12] needs com[12] >= 0"):
            plant.nominal_params(1, **bad)
    with pytest.raises(ValueError, match="unknown plant preset 'nope'"):
        from metarl.envs.presets import preset_params

        preset_params("nope")


def test_forward_dynamics_inverts_inverse_dynamics():
    plant = Manipulator2DoF()
    p = plant.prepare(plant.nominal_params(32))
    q, qd, qdd = random_states(32, seed=1)
    d = torch.randn(32, 2, dtype=torch.float64)
    u = plant.inverse_dynamics(q, qd, qdd, p, d)
    np.testing.assert_allclose(plant.forward_dynamics(q, qd, u, p, d).numpy(), qdd.numpy(), rtol=1e-10, atol=1e-10)
    # the generic Euler-Lagrange solve agrees with the closed-form 2x2 inverse
    generic = super(Manipulator2DoF, plant).forward_dynamics(q, qd, u, p, d)
    np.testing.assert_allclose(generic.numpy(), qdd.numpy(), rtol=1e-10, atol=1e-10)


def test_inverse_dynamics_is_differentiable():
    plant = Manipulator2DoF()
    params = plant.nominal_params(2).requires_grad_(True)
    q, qd, qdd = random_states(2)
    plant.inverse_dynamics(q, qd, qdd, plant.prepare(params)).sum().backward()
    assert torch.isfinite(params.grad).all() and params.grad.abs().sum() > 0


@pytest.mark.parametrize("preset", ["table2", "corke_twolink", "spong_acrobot"])
def test_mujoco_model_matches_analytic_terms(preset):
    """MuJoCo's mass matrix and bias forces of the plant's MJCF (its own rigid-body algorithms on the bodies'
    masses, centres of mass and inertias) against the closed form, for the paper's arm and each preset."""
    import mujoco

    from metarl.envs.presets import preset_params

    plant = Manipulator2DoF()
    env = TrackingEnv(
        TrackingEnvConfig(backend="mujoco", batch_size=4, seed=5, uncertainty_pct=50.0, params=preset_params(preset))
    )
    p = plant.prepare(env.base_params)
    q, qd, _ = random_states(4, seed=2)
    for i, physics in enumerate(env.backend.physics):
        m, d = physics.model.ptr, physics.data.ptr
        d.qpos[:] = q[i].numpy()
        d.qvel[:] = qd[i].numpy()
        mujoco.mj_forward(m, d)
        M = np.zeros((2, 2))
        mujoco.mj_fullM(m, d, M)
        sl = slice(i, i + 1)
        np.testing.assert_allclose(M, plant.mass_matrix(q[sl], {k: v[sl] for k, v in p.items()})[0].numpy(), rtol=1e-6)
        np.testing.assert_allclose(
            d.qfrc_bias,
            plant.bias_forces(q[sl], qd[sl], {k: v[sl] for k, v in p.items()})[0].numpy(),
            rtol=1e-6,
            atol=1e-9,
        )
        np.testing.assert_allclose(-d.qfrc_passive, (p["fv"][i] * qd[i]).numpy(), rtol=1e-12)


@pytest.mark.parametrize("law", ["coulomb_viscous", "tanh"])
def test_backends_agree_over_two_seconds(law):
    """Same torque sequence into both backends, random plants within +-50 %, friction on:
    joint trajectories agree to 1e-3 rad over 2 s (velocities reverse several times)."""
    cfg = dict(batch_size=3, seed=11, t_final=2.0, friction=FrictionConfig(law=law))
    envs = [TrackingEnv(TrackingEnvConfig(backend=b, **cfg)) for b in ("torch", "mujoco")]
    assert torch.equal(envs[0].base_params, envs[1].base_params)
    tds = [e.reset() for e in envs]
    t = torch.arange(2000, dtype=torch.float64) * 1e-3
    U = torch.stack([60 + 30 * torch.sin(4 * t), 10 * torch.sin(7 * t) + 5], -1)
    worst, reversals = 0.0, 0
    prev = None
    for k in range(2000):
        for j, e in enumerate(envs):
            tds[j].set("action", U[k].expand(3, -1).clone())
            tds[j] = e.step(tds[j])["next"]
        worst = max(worst, float((tds[0]["x"] - tds[1]["x"]).abs().max()))
        s = torch.sign(tds[0]["x_dot"])
        if prev is not None:
            reversals += int((s != prev).sum())
        prev = s
    assert reversals >= 6
    assert worst <= 1e-3, worst


@pytest.mark.parametrize("law", ["coulomb_viscous", "tanh", "stribeck"])
def test_compiled_backend_steps_as_the_torch_model(law):
    """The compiled backend (the plant's compiled_accel per plant) against the torch model (one batched
    solve): the same torques, random plants, the disturbance, the payload step and two substeps: equal to
    rounding over 2 s, and the torch backend's fresh tensors each step."""
    from metarl.envs import EventsConfig

    cfg = dict(
        batch_size=5,
        seed=4,
        t_final=2.0,
        substeps=2,
        friction=FrictionConfig(law=law),
        events=EventsConfig(disturbance=True, load_time=1.0),
    )
    envs = [TrackingEnv(TrackingEnvConfig(backend=b, **cfg)) for b in ("torch", "compiled")]
    tds = [e.reset() for e in envs]
    t = torch.arange(2000, dtype=torch.float64) * 1e-3
    U = (
        torch.stack([60 + 30 * torch.sin(4 * t), 10 * torch.sin(7 * t) + 5], -1)
        * torch.linspace(0.5, 1.5, 5, dtype=torch.float64)[:, None, None]
    )
    worst, moved, states = 0.0, 0.0, []
    for k in range(2000):
        for j, e in enumerate(envs):
            tds[j].set("action", U[:, k].clone())
            tds[j] = e.step(tds[j])["next"]
        worst = max(
            worst,
            float((tds[0]["x"] - tds[1]["x"]).abs().max()),
            float((tds[0]["x_dot"] - tds[1]["x_dot"]).abs().max()),
        )
        moved = max(moved, float(tds[1]["x"].abs().max()))
        if k < 2:
            states.append((envs[1].backend.q, envs[1].backend.q.clone()))
    assert moved > 0.5  # the plants went somewhere
    assert worst <= 1e-10, worst
    (first, kept), (second, _) = states
    assert first is not second and torch.equal(first, kept)  # a new tensor each step: a held state is not overwritten


def test_compiled_backend_needs_a_compiled_plant():
    from metarl.envs.backends import CompiledBackend

    class NoKernel(Manipulator2DoF):
        compiled_accel = None

    with pytest.raises(ValueError, match="has no compiled_accel"):
        CompiledBackend(NoKernel(), NoKernel().nominal_params(1), 1e-3)


def test_friction_laws():
    plant = Manipulator2DoF(FrictionConfig(law="coulomb_viscous"))
    p = plant.prepare(plant.nominal_params(1))
    v = torch.tensor([[0.5, -2.0]], dtype=torch.float64)
    np.testing.assert_allclose(plant.friction(v, p).numpy(), [[0.8 + 4 * 0.5, -0.8 - 8.0]])
    smooth = Manipulator2DoF(FrictionConfig(law="tanh", eps=0.1))
    np.testing.assert_allclose(
        smooth.friction(v, p).numpy(), [[0.8 * math.tanh(5) + 2, -0.8 * math.tanh(20) - 8]], rtol=1e-12
    )
    with pytest.raises(ValueError, match="unknown friction law"):
        FrictionConfig(law="magic")


@pytest.mark.parametrize("preset", ["table2", "corke_twolink", "spong_acrobot"])
def test_analytic_accel_jacobian_matches_central_differences(preset):
    """The plant's compiled_accel_jacobian (d q_ddot / d [q, q_dot, tau, pp]) against central differences of its
    compiled_accel, and compiled_kernel_params_jacobian (d pp / d params) against central differences of the torch
    kernel_params, and compiled_kernel_params against the torch kernel_params, for the paper's arm and each preset
    (com, gyr not 1, 0), 6 random plants and states each."""
    from numba import njit

    from metarl.envs.presets import preset_params

    plant = Manipulator2DoF()
    accel, accel_jac, pp_jac = (
        plant.compiled_accel,
        plant.compiled_accel_jacobian,
        plant.compiled_kernel_params_jacobian,
    )
    pp_fn = plant.compiled_kernel_params

    @njit
    def call_accel(q, qd, tau, pp, qdd):
        accel(q, qd, tau, pp, qdd)

    @njit
    def call_jac(q, qd, tau, pp, qdd, jac):
        accel_jac(q, qd, tau, pp, qdd, jac)

    @njit
    def call_pp_jac(params, dpp):
        pp_jac(params, dpp)

    @njit
    def call_pp(params, pp):
        pp_fn(params, pp)

    env = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=6, seed=4, uncertainty_pct=50.0, params=preset_params(preset))
    )
    params = env.base_params
    kp = plant.kernel_params(params)
    K, T = kp.shape[1], params.shape[1]
    rng = np.random.default_rng(1)
    for b in range(6):
        x = np.concatenate([rng.uniform(-3, 3, 2), rng.uniform(-4, 4, 2), rng.uniform(-100, 100, 2), kp[b]])
        qdd, jac = np.empty(2), np.empty(2 * (6 + K))
        call_jac(x[0:2].copy(), x[2:4].copy(), x[4:6].copy(), x[6:].copy(), qdd, jac)

        def f(v):
            out = np.empty(2)
            call_accel(v[0:2].copy(), v[2:4].copy(), v[4:6].copy(), v[6:].copy(), out)
            return out

        np.testing.assert_array_equal(qdd, f(x))
        fd = np.empty((2, 6 + K))
        for c in range(6 + K):
            h = 1e-6 * (1 + abs(x[c]))
            xp, xm = x.copy(), x.copy()
            xp[c] += h
            xm[c] -= h
            fd[:, c] = (f(xp) - f(xm)) / (2 * h)
        np.testing.assert_allclose(jac.reshape(2, -1), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
        dpp = np.empty(K * T)
        call_pp_jac(np.ascontiguousarray(params[b].numpy()), dpp)
        fd = np.empty((K, T))
        for c in range(T):
            h = 1e-6 * (1 + abs(float(params[b, c])))
            tp, tm = params[b : b + 1].clone(), params[b : b + 1].clone()
            tp[0, c] += h
            tm[0, c] -= h
            fd[:, c] = (plant.kernel_params(tp)[0] - plant.kernel_params(tm)[0]) / (2 * h)
        np.testing.assert_allclose(dpp.reshape(K, T), fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max())
        pp = np.empty(K)  # the compiled kernel_params row against the torch one
        call_pp(np.ascontiguousarray(params[b].numpy()), pp)
        np.testing.assert_allclose(pp, kp[b], rtol=1e-15, atol=0)
