import math

import numpy as np
import pytest
import torch

from metarl.fourier import from_offset_cos_sin, tfs_eval, tfs_fit, tfs_fit_period, tfs_kernel, windowed_tfs


def test_kernel_matches_definition():
    t, w = torch.tensor([0.3, 1.7], dtype=torch.float64), 2.5
    phi = tfs_kernel(t, w, 3)
    expected = [
        [0.5] + [math.cos(k * w * ti) for k in (1, 2, 3)] + [math.sin(k * w * ti) for k in (1, 2, 3)]
        for ti in t.tolist()
    ]
    np.testing.assert_allclose(phi.numpy(), expected, rtol=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_kernel_derivatives_against_autograd(order):
    t = torch.linspace(0, 2, 7, dtype=torch.float64, requires_grad=True)
    C = torch.randn(2, 7, dtype=torch.float64)
    y = tfs_eval(C, t, 1.3)  # (7, 2)
    d = y
    for _ in range(order):
        d = torch.stack([torch.autograd.grad(d[:, j].sum(), t, create_graph=True)[0] for j in range(2)], -1)
    np.testing.assert_allclose(tfs_eval(C, t.detach(), 1.3, order).numpy(), d.detach().numpy(), rtol=1e-9, atol=1e-9)


def test_fit_period_matches_numpy_fft():
    rng = np.random.default_rng(0)
    N, n = 64, 5
    x = rng.normal(size=(N, 3))
    C = tfs_fit_period(torch.from_numpy(x), n).numpy()
    X = np.fft.rfft(x, axis=0)
    np.testing.assert_allclose(C[:, 0], 2 * X[0].real / N, atol=1e-12)
    np.testing.assert_allclose(C[:, 1 : n + 1], (2 * X[1 : n + 1].real / N).T, atol=1e-12)
    np.testing.assert_allclose(C[:, n + 1 :], (-2 * X[1 : n + 1].imag / N).T, atol=1e-12)


def test_known_signal_coefficients_with_time_offset():
    w, t0, N = 2 * math.pi, 0.37, 200
    t = t0 + torch.arange(N, dtype=torch.float64) / N  # one period, starting at t0
    x = (0.3 + 0.2 * torch.cos(w * t) - 0.5 * torch.sin(3 * w * t)).unsqueeze(-1)
    expected = np.array([[0.6, 0.2, 0.0, 0.0, 0.0, 0.0, -0.5]])
    np.testing.assert_allclose(tfs_fit_period(x, 3, t0=t0, omega=w).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(tfs_fit(t, x, w, 3).numpy(), expected, atol=1e-10)


def test_windowed_transform_tracks_changing_amplitude():
    dt, w = 1e-3, 2 * math.pi
    t = torch.arange(3000, dtype=torch.float64) * dt
    amp = torch.where(t < 1.5, 1.0, 2.0)
    x = (amp * torch.sin(w * t)).unsqueeze(-1)
    t_end, C = windowed_tfs(x, dt, w, 2, hop=100)
    sine = C[:, 0, 3]
    assert torch.allclose(sine[t_end < 1.5], torch.tensor(1.0, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(sine[t_end - 1.0 + dt >= 1.5], torch.tensor(2.0, dtype=torch.float64), atol=1e-9)
    # absolute-frame coefficients reproduce the signal at the end of each window that does not
    # straddle the amplitude change
    steady = (t_end < 1.5) | (t_end - 1.0 + dt >= 1.5)
    recon = tfs_eval(C, t_end, w)[:, 0]
    np.testing.assert_allclose(recon[steady].numpy(), x[(t_end / dt).round().long(), 0][steady].numpy(), atol=1e-9)


def test_offset_cos_sin_and_errors():
    C = from_offset_cos_sin([math.pi / 4, 0.0], [[0.2], [0.0]], [[0.0], [1.0]])
    t = torch.tensor([0.1], dtype=torch.float64)
    x = tfs_eval(C, t, 2 * math.pi)
    np.testing.assert_allclose(
        x.numpy(), [[math.pi / 4 + 0.2 * math.cos(0.2 * math.pi), math.sin(0.2 * math.pi)]], rtol=1e-12
    )
    with pytest.raises(ValueError):
        from_offset_cos_sin([0.0], [[1.0], [2.0]], [[0.0]])
    with pytest.raises(ValueError):
        from_offset_cos_sin([float("nan")], [[1.0]], [[0.0]])
    with pytest.raises(ValueError):
        tfs_fit_period(torch.zeros(8, 1), 4)
    with pytest.raises(ValueError):
        windowed_tfs(torch.zeros(100, 1), 1e-3, 2 * math.pi, 2)


def _drive(osc, signal, seconds, dt=1e-3):
    for k in range(int(round(seconds / dt))):
        osc.step(signal(k * dt), dt)
    return seconds


def test_adaptive_oscillator_locks_onto_unknown_frequency_and_amplitude():
    from metarl.fourier import AdaptiveFrequencyOscillator

    w, phase = 3.1, 0.4
    sig = lambda t: torch.tensor([0.5 + 1.2 * math.sin(w * t + phase) + 0.3 * math.cos(2 * w * t)], dtype=torch.float64)  # noqa: E731
    osc = AdaptiveFrequencyOscillator((1,), 3, omega0=2.5)  # 20 % off
    T = _drive(osc, sig, 40.0)
    assert float(osc.omega) == pytest.approx(w, abs=2e-3)
    # the learned series, in the absolute frame, against a least-squares TFS fit of the signal
    t = torch.linspace(T - 2 * math.pi / w, T, 400, dtype=torch.float64)
    fit = tfs_fit(t, torch.stack([sig(float(ti)) for ti in t]), w, 3)
    np.testing.assert_allclose(osc.coefficients(T).numpy(), fit.numpy(), atol=0.03)


def test_fixed_frequency_combiner_converges_to_the_tfs_coefficients():
    from metarl.fourier import AdaptiveFrequencyOscillator

    w = 2 * math.pi
    sig = lambda t: torch.tensor([math.pi / 4 + 0.2 * math.cos(w * t), math.sin(w * t)], dtype=torch.float64)  # noqa: E731
    osc = AdaptiveFrequencyOscillator((2,), 1, omega0=w, coupling=0.0)
    T = _drive(osc, sig, 15.0)
    expected = from_offset_cos_sin([math.pi / 4, 0.0], [[0.2], [0.0]], [[0.0], [1.0]])
    np.testing.assert_allclose(osc.coefficients(T).numpy(), expected.numpy(), atol=1e-3)
    assert float(osc.omega.max()) == w


def test_offset_cos_sin_round_trip():
    """to_offset_cos_sin inverts from_offset_cos_sin, for torch and numpy coefficients."""
    from metarl.fourier import from_offset_cos_sin, to_offset_cos_sin

    C = torch.randn(3, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    offset, cos, sin = to_offset_cos_sin(C)
    assert len(offset) == 3 and len(cos[0]) == len(sin[0]) == 3
    assert torch.equal(from_offset_cos_sin(offset, cos, sin), C)
    assert torch.equal(from_offset_cos_sin(*to_offset_cos_sin(C.numpy())), C)
