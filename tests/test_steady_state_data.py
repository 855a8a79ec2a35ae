import math

import numpy as np
import pytest
import torch
from test_plant import eq5_1111_numpy

from metarl.data.steady_state import SteadyStateDataConfig, TrajectoryRanges, dataset_hash, make_steady_state_data


def small(**kw):
    return SteadyStateDataConfig(**{"n_samples": 40, "samples_per_period": 32, "n_u": 5, **kw})


def test_targets_are_the_inverse_dynamics_along_the_reference():
    d = make_steady_state_data(small(friction_laws=["coulomb_viscous"]))
    for i in (0, 17, 39):  # j avoids the instants where x_d_dot = 0 exactly (sgn there is round-off)
        C, w = d["x_coeffs"][i].numpy(), float(d["omega"][i])
        for j in (3, 5, 29):
            t = j / 32 * 2 * math.pi / w
            x = 0.5 * C[:, 0] + C[:, 1] * np.cos(w * t) + C[:, 2] * np.sin(w * t)
            xd = -w * C[:, 1] * np.sin(w * t) + w * C[:, 2] * np.cos(w * t)
            xdd = -(w**2) * C[:, 1] * np.cos(w * t) - w**2 * C[:, 2] * np.sin(w * t)
            ref = eq5_1111_numpy(
                x, xd, xdd, *d["params"][i, :9].tolist()
            )  # m1 .. g; the rest (com, gyr) are the point masses' 1, 1, 0, 0
            np.testing.assert_allclose(d["u"][i, j].numpy(), ref, rtol=1e-10, atol=1e-9)


def test_u_coefficients_match_numpy_fft():
    d = make_steady_state_data(small())
    u = d["u"].numpy()  # (N, S, n)
    X = np.fft.rfft(u, axis=1) * 2 / u.shape[1]
    C = d["u_coeffs"].numpy()
    np.testing.assert_allclose(C[..., 0], X[:, 0].real, atol=1e-9)
    np.testing.assert_allclose(C[..., 1:6], np.swapaxes(X[:, 1:6].real, 1, 2), atol=1e-9)
    np.testing.assert_allclose(C[..., 6:], np.swapaxes(-X[:, 1:6].imag, 1, 2), atol=1e-9)


def test_draws_are_seeded_and_within_ranges():
    a, b, c = (make_steady_state_data(small(seed=s)) for s in (1, 1, 2))
    assert dataset_hash(a) == dataset_hash(b) != dataset_hash(c)
    ratio = a["params"][:, :8] / torch.tensor([7.0, 4.0, 0.5, 0.5, 0.8, 0.8, 4.0, 4.0], dtype=torch.float64)
    assert ratio.min() >= 0.5 and ratio.max() <= 1.5
    r = TrajectoryRanges()
    n_default = round(r.default_fraction * 40)
    default = torch.tensor([[math.pi / 2, 0.2, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(a["x_coeffs"][:n_default], default.expand(n_default, -1, -1))
    assert torch.all(a["omega"][:n_default] == 2 * math.pi)
    rest = a["x_coeffs"][n_default:]
    offset = rest[..., 0] / 2
    assert (offset >= torch.tensor(r.offset_low)).all() and (offset <= torch.tensor(r.offset_high)).all()
    assert (rest[..., 1:].abs() <= torch.tensor(r.amplitude)[:, None]).all()
    w = a["omega"][n_default:]
    assert (w >= r.omega_low).all() and (w <= r.omega_high).all()
    assert set(a["friction_law"].tolist()) == {0, 1}


def test_perturbed_references_lie_around_the_default_and_higher_harmonics_are_scaled():
    """With perturbed_fraction, the samples after the default's lie within +-perturbation x each coefficient's random
    range around the default trajectory (padded to 3 harmonics), on its omega, and are not the default; the random
    references' harmonics k >= 2 stay within higher_harmonics x amplitude / k, the first within amplitude."""
    r = TrajectoryRanges(
        n_harmonics=3, default_fraction=0.2, perturbed_fraction=0.3, perturbation=0.25, higher_harmonics=0.1
    )
    data = make_steady_state_data(small(n_samples=100, trajectories=r))
    n_def, n_pert = 20, 30
    amp = torch.tensor(r.amplitude, dtype=torch.float64)[:, None]
    k = torch.tensor([1, 2, 3, 1, 2, 3], dtype=torch.float64)
    per_harmonic = amp / k * torch.where(k > 1, 0.1, 1.0)  # (n, 6): the random references' bounds of cos_k, sin_k
    default = torch.zeros(2, 7, dtype=torch.float64)
    default[0, 0], default[0, 1], default[1, 4] = (
        math.pi / 2,
        0.2,
        1.0,
    )  # [pi/4 + 0.2 cos, sin] padded: cos_1..3 at 1..3, sin_1..3 at 4..6
    pert = data["x_coeffs"][n_def : n_def + n_pert]
    dev = (pert - default).abs()
    assert (dev[..., 0] <= 0.25 * 2 * amp[:, 0]).all() and (dev[..., 1:] <= 0.25 * per_harmonic).all()
    assert (dev[..., 1:] > 0.5 * 0.25 * per_harmonic).any() and torch.all(
        data["omega"][: n_def + n_pert] == 2 * math.pi
    )
    torch.testing.assert_close(data["x_coeffs"][:n_def], default.expand(n_def, -1, -1))
    rest = data["x_coeffs"][n_def + n_pert :]
    assert (rest[..., 1:].abs() <= per_harmonic).all() and (rest[..., 1:].abs() > 0.5 * per_harmonic).any()


@pytest.mark.parametrize(
    "kw",
    [
        dict(n_samples=0),
        dict(n_u=20),
        dict(friction_laws=["magic"]),
        dict(trajectories=dict(omega_low=-1.0)),
        dict(trajectories=dict(default_fraction=0.6, perturbed_fraction=0.5)),
        dict(trajectories=dict(higher_harmonics=-1.0)),
    ],
)
def test_bad_data_config_is_rejected(kw):
    with pytest.raises(ValueError):  # the reference ranges refuse themselves on construction, the rest the data config
        if "trajectories" in kw:
            kw = {**kw, "trajectories": TrajectoryRanges(**kw["trajectories"])}
        small(**kw)


def test_distilled_steady_state_matches_the_inverse_dynamics():
    """Source (b) against source (a): two independent ways to the same C_uss."""
    from metarl.envs import Manipulator2DoF, ReferenceConfig
    from metarl.loop.distillation import DistillationConfig, distill_steady_state

    plant = Manipulator2DoF()
    g = torch.Generator().manual_seed(5)
    params = plant.sample_params(4, plant.nominal_params(1)[0], plant.uncertain, 50.0, g)
    data, dropped = distill_steady_state(
        "manipulator2dof",
        params,
        ReferenceConfig(),
        n_u=5,
        samples_per_period=64,
        cfg=DistillationConfig(settle_periods=4),
    )
    assert dropped == 0 and data.batch_size[0] == 4
    from metarl.data.steady_state import steady_state_control
    from metarl.fourier import tfs_fit_period

    _, u_id = steady_state_control(plant, params, data["x_coeffs"], data["omega"], 64)
    C_id = tfs_fit_period(u_id, 5, 0.0, 2 * math.pi)
    rel = (data["u_coeffs"] - C_id).flatten(1).norm(dim=1) / C_id.flatten(1).norm(dim=1)
    assert rel.max() < 0.03, rel
    assert data["settle_error"].max() < 0.02
