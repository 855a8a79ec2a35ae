import math

import pytest
import torch
from tensordict import TensorDict

from metarl import keys
from metarl.analysis.metrics import MetricsConfig, markdown_table, performance, recovery_time, summarize


def synthetic_log(x_tilde, u, dt):
    T = x_tilde.shape[0]
    t = torch.arange(T, dtype=torch.float64) * dt
    return TensorDict(
        {
            keys.TIME: t[None, :, None],
            keys.POS: x_tilde[None],
            keys.REF_POS: torch.zeros_like(x_tilde)[None],
            keys.ACTION: u[None],
        },
        batch_size=[1, T],
    )


def test_metrics_of_sinusoids_match_closed_form():
    dt, w, T = 1e-4, 2 * math.pi, 30000  # three whole periods
    t = torch.arange(T, dtype=torch.float64) * dt
    x_tilde = torch.stack([0.1 * torch.sin(w * t), -0.3 * torch.ones_like(t)], -1)
    u = torch.stack([5 * torch.cos(w * t), 2 * torch.sin(2 * w * t)], -1)
    cfg = MetricsConfig(q=[2.0, 1.0], r1=[1.0, 3.0], r2=[0.5, 0.5])
    m = performance(synthetic_log(x_tilde, u, dt), dt, cfg)
    # int |a sin| over n periods = n * 4a / w ... = 2 a * (2/pi) * n T / 2
    iae = 2.0 * 0.1 * (2 / math.pi) * 3.0 + 1.0 * 0.3 * 3.0
    ce = 1.0 * 5 * (2 / math.pi) * 3.0 + 3.0 * 2 * (2 / math.pi) * 3.0
    iar = 0.5 * (4 * 5 * 3) + 0.5 * (4 * 2 * 6)  # total variation: 4 amplitudes per period
    assert float(m["IAE"]) == pytest.approx(iae, rel=1e-3)
    assert float(m["CE"]) == pytest.approx(ce, rel=1e-3)
    assert float(m["IAR"]) == pytest.approx(iar, rel=1e-3)
    assert float(m["J_p"]) == pytest.approx(iae + ce + iar, rel=1e-3)


def test_recovery_time():
    dt = 0.01
    t = torch.arange(1000, dtype=torch.float64) * dt
    err = torch.where((t > 3.0) & (t < 4.5), 0.2, 0.001) * torch.ones(2, 1000, dtype=torch.float64)
    err[1, 900:] = 1.0  # plant 1 never recovers
    x_tilde = err.T.unsqueeze(0).expand(2, -1, -1).clone()
    x_tilde[0, :, 1] = err[0]
    x_tilde[1, :, 1] = err[1]
    log = TensorDict(
        {keys.TIME: t[None, :, None].expand(2, -1, -1), keys.POS: x_tilde, keys.REF_POS: torch.zeros_like(x_tilde)},
        batch_size=[2, 1000],
    )
    rec = recovery_time(log, 3.0, tol=0.05)
    assert float(rec[0]) == pytest.approx(1.5, abs=dt + 1e-9)
    assert math.isinf(float(rec[1]))
    assert float(recovery_time(log[:1], 6.0, tol=0.05)[0]) == 0.0  # never leaves the band
    # settling 1.5 s after the event leaves 5.5 s of band before the end: with a 6 s hold, not recovered
    assert float(recovery_time(log[:1], 3.0, tol=0.05, hold=5.0)[0]) == pytest.approx(1.5, abs=dt + 1e-9)
    assert math.isinf(float(recovery_time(log[:1], 3.0, tol=0.05, hold=6.0)[0]))
    with pytest.raises(ValueError):
        recovery_time(log, 50.0, tol=0.05)


def test_summary_ci_and_table():
    s = summarize(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    # t_{0.975, 3} = 3.182446; std = 1.290994
    assert s["mean"] == 2.5 and s["ci95"] == pytest.approx(3.182446 * 1.290994 / 2, rel=1e-5)
    table = markdown_table({"a": {"IAE": s}, "b": {"IAE": {"mean": 1.0}}}, ["IAE", "CE"])
    assert "| IAE | 2.50 ± 2.05 | 1.00 |" in table and "| CE | – | – |" in table


def test_bad_weights_are_rejected():
    with pytest.raises(ValueError):
        MetricsConfig(q=[-1.0, 1.0])
    with pytest.raises(ValueError):
        MetricsConfig(recovery_tol=0.0)
    log = synthetic_log(torch.zeros(10, 2, dtype=torch.float64), torch.zeros(10, 2, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="one entry per joint"):
        performance(log, 0.1, MetricsConfig(q=[1.0, 1.0, 1.0]))


def test_median_ci_and_eta_against_independent_computations():
    import numpy as np
    from scipy import stats

    from metarl.analysis.metrics import adaptation_efficiency, summarize_median

    g = torch.Generator().manual_seed(0)
    v = torch.randn(20, generator=g, dtype=torch.float64)
    s = summarize_median(v)
    assert s["median"] == pytest.approx(float(np.median(v.numpy())))
    # the interval [v_(6), v_(15)] of 20 plants covers the median with P = 1 - 2 P(Bin(20, 1/2) <= 5) >= 0.95
    ranked = np.sort(v.numpy())
    assert (s["lo"], s["hi"]) == (ranked[5], ranked[14])
    assert 1 - 2 * stats.binom.cdf(5, 20, 0.5) >= 0.95 > 1 - 2 * stats.binom.cdf(6, 20, 0.5)
    eta = adaptation_efficiency(
        torch.tensor([10.0, 5.0, 3.0]), torch.tensor([20.0, 20.0, 3.0]), torch.tensor([0.0, 5.0, 4.0])
    )
    assert (
        eta[0] == pytest.approx(0.5) and eta[1] == pytest.approx(1.0) and torch.isnan(eta[2])
    )  # no room between cgan_z0 and the oracle


def test_rms_windows_equal_a_direct_computation():
    from tensordict import TensorDict

    from metarl import keys
    from metarl.analysis.metrics import MetricsConfig, PerformanceAccumulator

    g = torch.Generator().manual_seed(1)
    T, dt = 400, 0.05
    t = (torch.arange(T, dtype=torch.float64) * dt).view(1, T, 1).expand(2, T, 1)
    x = torch.randn(2, T, 2, generator=g, dtype=torch.float64)
    chunk = TensorDict(
        {keys.TIME: t, keys.POS: x, keys.REF_POS: torch.zeros_like(x), keys.ACTION: torch.zeros_like(x)},
        batch_size=[2, T],
    )
    acc = PerformanceAccumulator(MetricsConfig(rms_windows=[[5.0, 12.0]]), dt)
    acc.update(chunk[:, :150])
    acc.update(chunk[:, 150:])  # a window split across chunks
    inside = (t[0, :, 0] >= 5.0 - 1e-9) & (t[0, :, 0] < 12.0 - 1e-9)
    expected = x[:, inside].pow(2).mean((-1, -2)).sqrt()
    torch.testing.assert_close(acc.result()["rms_5_12"], expected, rtol=1e-12, atol=0)


def test_window_leakage_equals_the_fourier_integrals_over_a_whole_period():
    """Over one whole period the least-squares TFS coefficients are the Fourier integrals, here in closed form."""
    from metarl.analysis.adaptation_metrics import window_leakage

    A, wd, w, L = 80.0, 10.0, 2 * math.pi, 1.0
    expected = []
    for k in range(1, 4):
        b = k * w
        a_k = (
            (2 / L) * A * 0.5 * ((1 - math.cos((wd + b) * L)) / (wd + b) + (1 - math.cos((wd - b) * L)) / (wd - b))
        )  # int sin(wd t) cos(b t)
        b_k = (
            (2 / L) * A * 0.5 * (math.sin((wd - b) * L) / (wd - b) - math.sin((wd + b) * L) / (wd + b))
        )  # int sin(wd t) sin(b t)
        expected.append(math.hypot(a_k, b_k))
    got = window_leakage(A, wd, w, 3, L, starts=1, dt=1e-4)
    torch.testing.assert_close(got, torch.tensor(expected, dtype=torch.float64), rtol=2e-3, atol=0)
