"""D1 generation rate and CGAN training time to the diagnostics -> the "cgan" section of BENCHMARKS.md.

    python benchmarks/cgan.py

Targets (issue 3): 100 k inverse-dynamics samples in <= 10 s; training to the diagnostics in
<= 2 min. The diagnostics measured after training with the default recipe settings: mean D on
held-out real and on generated samples of the default trajectory (wanted in [0.45, 0.55]) and
the median relative coefficient error of the best z on held-out plants beside the rank-l_z PCA
bound (wanted within 1.1x).
"""

from __future__ import annotations

import dataclasses
import platform
import time

import torch

from metarl.cgan_training import CGANTrainConfig, build_cgan, train_cgan
from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.modules.cgan import CGANConfig
from metarl.modules.cgan_policy import best_latent

from report import write_section  # benchmarks/report.py


def pca_bound(train: torch.Tensor, test: torch.Tensor, rank: int) -> torch.Tensor:
    """Relative error of the best rank-``rank`` affine (PCA) reconstruction of ``test``."""
    X, Y = train.flatten(1), test.flatten(1)
    mu = X.mean(0)
    V = torch.linalg.svd(X - mu, full_matrices=False).Vh[:rank].T
    rec = (Y - mu) @ V @ V.T + mu
    return (rec - Y).norm(dim=1) / Y.norm(dim=1)


def main() -> None:
    rates = []
    for _ in range(3):
        t0 = time.perf_counter()
        make_steady_state_data(SteadyStateDataConfig(n_samples=100_000))
        rates.append(100_000 / (time.perf_counter() - t0))
    rate = sorted(rates)[1]
    cfg = SteadyStateDataConfig(n_samples=40_000)
    data = make_steady_state_data(cfg)
    on_default = dataclasses.replace(cfg.trajectories, default_fraction=1.0)
    held = make_steady_state_data(dataclasses.replace(cfg, n_samples=500, seed=10_000, trajectories=on_default))
    fit_set = make_steady_state_data(dataclasses.replace(cfg, n_samples=4000, seed=20_000, trajectories=on_default))
    train_cfg = CGANTrainConfig()
    cgan = build_cgan(CGANConfig(), data, train_cfg.seed)
    t0 = time.perf_counter()
    train_cgan(cgan, data, train_cfg, {"data": dataset_hash(data)}, progress=False)
    wall = time.perf_counter() - t0
    x, w, C = held["x_coeffs"], held["omega"], held["u_coeffs"]
    with torch.no_grad():
        d_real = float(cgan.score(C, x, w).mean())
        d_fake = float(cgan.score(cgan.generate(torch.randn(500, cgan.cfg.latent_dim), x, w), x, w).mean())
    _, err = best_latent(cgan, x, w, C)
    gen, pca = float(err.median()), float(pca_bound(fit_set["u_coeffs"], C, cgan.cfg.latent_dim).median())
    d_ok = 0.45 <= min(d_real, d_fake) and max(d_real, d_fake) <= 0.55
    fit_ok = gen <= 1.1 * pca
    if wall > 120:
        train_verdict = f"missed by {wall / 120:.1f}x"
    elif d_ok and fit_ok:
        train_verdict = "met"
    else:
        train_verdict = "time met, but not every diagnostic below is reached"
    lines = [
        "## CGAN",
        "",
        f"Measured by `python benchmarks/cgan.py` on {platform.machine()}, torch {torch.__version__} ({torch.get_num_threads()} threads), {time.strftime('%Y-%m-%d')}.",
        "",
        "| what | measured | target | vs target |",
        "|---|---|---|---|",
        f"| D1 inverse-dynamics samples (one period, 64 points) | {rate:,.0f} samples/s (100 k in {100_000 / rate:.1f} s) | 100 k in <= 10 s | {'met' if 100_000 / rate <= 10 else 'missed'} |",
        f"| CGAN training to the diagnostics, defaults ({train_cfg.steps} steps, 40 k samples) | {wall:.0f} s | <= 120 s | {train_verdict} |",
        f"| mean D, held-out real / generated | {d_real:.3f} / {d_fake:.3f} | in [0.45, 0.55] | {'met' if d_ok else 'missed'} |",
        f"| best-z median relative error, l_z = {cgan.cfg.latent_dim} (PCA rank-{cgan.cfg.latent_dim} bound) | {gen:.3f} ({pca:.3f}) | <= 1.1 x bound | {'met' if fit_ok else f'missed: {gen / pca:.2f}x the bound'} |",
    ]
    write_section("cgan", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
