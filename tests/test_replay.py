def test_the_monitor_of_a_plant_whose_features_blew_up_is_nan_not_an_abort():
    # eq4.11's lambda_min over a batch in which one plant's matrix is past 1e100 or not finite (its state left the box):
    # NaN there, LAPACK's value for the others (LAPACK itself may fail to converge on such a matrix)
    import math

    import torch

    from metarl.data.replay import min_eigenvalue

    g = torch.Generator().manual_seed(0)
    a = torch.randn(4, 6, 3, dtype=torch.float64, generator=g)
    Pi = a @ a.transpose(-1, -2)
    want = torch.linalg.eigvalsh(Pi)[:, :1]
    torch.testing.assert_close(min_eigenvalue(Pi), want, rtol=0, atol=0)
    bad = Pi.clone()
    bad[1] = 1e200
    bad[2, 0, 0] = math.nan
    lam = min_eigenvalue(bad)
    assert torch.isnan(lam[1:3]).all() and torch.equal(lam[[0, 3]], want[[0, 3]])
