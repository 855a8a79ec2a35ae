"""D1 generation rate and CGAN training time to the diagnostics -> the "cgan" section of PERFORMANCE.md.

    python perf/cgan.py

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
from report import record_headline, verdict, write_section  # perf/report.py

from metarl.analysis.latent_fit import latent_fit
from metarl.data.steady_state import SteadyStateDataConfig, dataset_hash, make_steady_state_data
from metarl.modules.cgan import CGANConfig
from metarl.training.cgan import CGANTrainConfig, build_cgan, train_cgan
from metarl.training.cgan_loss import CGANLoss


def step_phases(data, train_cfg: CGANTrainConfig, steps: int = 200, warmup: int = 20) -> dict:
    """ms per training step in each phase of train_cgan's step (the same calls, timed apart; the EMA and history left
    out)."""
    cgan = build_cgan(CGANConfig(), data, train_cfg.seed)
    rng = torch.Generator().manual_seed(train_cfg.seed)
    loss_fn = CGANLoss(cgan, rng, train_cfg.r1_gamma, train_cfg.reconstruction_weight, train_cfg.kl_weight)
    g_params = list(cgan.generator.parameters()) + list(cgan.encoder.parameters())
    d_params = list(cgan.discriminator.parameters())
    opt_g, opt_d = (
        torch.optim.Adam(g_params, lr=train_cfg.lr_generator),
        torch.optim.Adam(d_params, lr=train_cfg.lr_discriminator),
    )
    phases = [
        "batch",
        "losses forward (with R1's gradient)",
        "generator backward",
        "discriminator backward (R1's double backward)",
        "Adam steps",
    ]
    spent = dict.fromkeys(phases, 0.0)
    for step in range(warmup + steps):
        marks = [time.perf_counter()]
        batch = data[torch.randint(data.batch_size[0], (train_cfg.batch_size,), generator=rng)]
        marks.append(time.perf_counter())
        out = loss_fn(batch)
        marks.append(time.perf_counter())
        opt_g.zero_grad()
        out["loss_generator"].backward(inputs=g_params)
        marks.append(time.perf_counter())
        opt_d.zero_grad()
        out["loss_discriminator"].backward(inputs=d_params)
        marks.append(time.perf_counter())
        opt_g.step()
        opt_d.step()
        marks.append(time.perf_counter())
        if step >= warmup:
            for name, a, b in zip(phases, marks, marks[1:]):
                spent[name] += b - a
    return {name: 1e3 * v / steps for name, v in spent.items()}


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
    phases = step_phases(data, train_cfg)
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
        f"Measured by `python perf/cgan.py` on {platform.machine()}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), {time.strftime('%Y-%m-%d')}.",
        "",
        "| what | measured | target | vs target |",
        "|---|---|---|---|",
        f"| D1 inverse-dynamics samples (one period, 64 points) | {rate:,.0f} samples/s (100 k in {100_000 / rate:.1f} "
        f"s) | 100 k in <= 10 s | {'met' if 100_000 / rate <= 10 else 'missed'} |",
        f"| CGAN training to the diagnostics, defaults ({train_cfg.steps} steps, 40 k samples) | {wall:.0f} s | <= 120 "
        f"s | {train_verdict} |",
        f"| mean D, held-out real / generated | {d_real:.3f} / {d_fake:.3f} | in [0.45, 0.55] | "
        f"{'met' if d_ok else 'missed'} |",
        f"| best-z median relative error, l_z = {cgan.cfg.latent_dim} (PCA rank-{cgan.cfg.latent_dim} bound) | "
        f"{gen:.3f} ({pca:.3f}) | <= 1.1 x bound | {'met' if fit_ok else f'missed: {gen / pca:.2f}x the bound'} |",
    ]
    total = sum(phases.values())
    lines += [
        "",
        f"One training step ({train_cfg.batch_size} samples), {total:.1f} ms, by phase:",
        "",
        "| phase | ms per step | share |",
        "|---|---|---|",
        *(f"| {name} | {ms:.2f} | {100 * ms / total:.0f} % |" for name, ms in phases.items()),
    ]
    write_section("cgan", "\n".join(lines))
    record_headline(
        "cgan",
        [
            {
                "what": "D1 inverse-dynamics data generation",
                "measured": f"{rate:,.0f} samples/s (100 k in {100_000 / rate:.1f} s)",
                "target": "100 k in <= 10 s",
                "verdict": verdict(100_000 / rate, 10.0, higher_is_better=False),
            },
            {
                "what": f"CGAN training to the diagnostics ({train_cfg.steps} steps, 40 k samples)",
                "measured": f"{wall:.0f} s",
                "target": "<= 120 s",
                "verdict": train_verdict,
            },
            {
                "what": "CGAN: mean D, held-out real / generated",
                "measured": f"{d_real:.3f} / {d_fake:.3f}",
                "target": "in [0.45, 0.55]",
                "verdict": "met" if d_ok else "missed",
            },
        ],
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
