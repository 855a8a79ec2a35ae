"""D1 generation rate and CGAN training time to the diagnostics -> the "cgan" section of BENCHMARKS.md.

    python benchmarks/cgan.py

Targets (issue 3): 100 k inverse-dynamics samples in <= 10 s; training to the diagnostics in
<= 2 min. The diagnostics measured after training with the default recipe settings: mean D on
held-out real and on generated samples of the default trajectory (wanted in [0.45, 0.55]) and
the median relative coefficient error of the best z on held-out plants beside the rank-l_z PCA
bound (wanted within 1.1x).
"""

from __future__ import annotations

import platform
import time

import torch

from metarl.analysis.latent_fit import latent_fit
from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.modules.cgan import CGANConfig
from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan

from report import record_headline, verdict, write_section  # benchmarks/report.py


def main() -> None:
    rates = []
    for _ in range(3):
        t0 = time.perf_counter()
        make_steady_state_data(SteadyStateDataConfig(n_samples=100_000))
        rates.append(100_000 / (time.perf_counter() - t0))
    rate = sorted(rates)[1]
    cfg = SteadyStateDataConfig(n_samples=40_000)
    data = make_steady_state_data(cfg)
    train_cfg = CGANTrainConfig()
    cgan = build_cgan(CGANConfig(), data, train_cfg.seed)
    t0 = time.perf_counter()
    train_cgan(cgan, data, train_cfg, {"data": dataset_hash(data)}, progress=False)
    wall = time.perf_counter() - t0
    fit = latent_fit(cgan, cfg)
    d_real, d_fake = fit["d_real"], fit["d_fake"]
    gen, pca = float(fit["generator"].median()), float(fit["pca"].median())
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
    record_headline("cgan", [
        {"what": "D1 inverse-dynamics data generation", "measured": f"{rate:,.0f} samples/s (100 k in {100_000 / rate:.1f} s)", "target": "100 k in <= 10 s",
         "verdict": verdict(100_000 / rate, 10.0, higher_is_better=False)},
        {"what": f"CGAN training to the diagnostics ({train_cfg.steps} steps, 40 k samples)", "measured": f"{wall:.0f} s", "target": "<= 120 s", "verdict": train_verdict},
        {"what": "CGAN: mean D, held-out real / generated", "measured": f"{d_real:.3f} / {d_fake:.3f}", "target": "in [0.45, 0.55]", "verdict": "met" if d_ok else "missed"},
    ])
    print("\n".join(lines))


if __name__ == "__main__":
    main()
