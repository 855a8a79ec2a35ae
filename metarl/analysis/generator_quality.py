"""What a generator offers a latent law: its error off the reference and the conditioning of its regressor.

- The best-z error: min_z |Gen(z | C_xd, omega) - C_uss| / |C_uss| per plant
  (:func:`metarl.modules.cgan_policy.best_latent`), on the paper's reference and on references drawn within the CGAN's
  ranges (off the reference the generator errs most: docs/adaptation.md).
- The conditioning of the tracking law's regressor Y_z = Phi^T dGen/dz: M = (1/T) int_T Y_z^T Y_z dt at each plant's
  best z (where the law should settle), lambda_min(M) / lambda_max(M); z converges along a direction only where M
  excites it.
"""

from __future__ import annotations

import torch

from metarl.analysis.adaptation_metrics import true_coefficients
from metarl.data.family import draw_references
from metarl.data.steady_state import pad_harmonics
from metarl.envs import ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.modules.cgan_policy import best_latent
from metarl.modules.latent_tracking import period_gram


def generator_quality(cgan, data_cfg, n_plants: int, n_references: int, seed: int) -> dict:
    """Medians over ``n_plants`` plants of the CGAN's family (seeded) of the best-z error and of lambda_min / lambda_max
    of M, on the paper's reference ("on") and on ``n_references`` references within the CGAN's ranges, the plants split
    over them ("off")."""
    refs = {
        "on": [ReferenceConfig()] * n_plants,
        "off": [
            r
            for r in draw_references(data_cfg.trajectories, n_references, 2, 2 * torch.pi, seed + 1)
            for _ in range(n_plants // n_references)
        ],
    }
    out = {}
    for where, plant_refs in refs.items():
        env = TrackingEnv(
            TrackingEnvConfig(
                backend="torch",
                batch_size=len(plant_refs),
                params=dict(data_cfg.params),
                uncertainty_pct=data_cfg.uncertainty_pct,
                seed=seed,
                t_final=0.01,
                plant_references=plant_refs,
            )
        )
        B = env.batch_size[0]
        label = pad_harmonics(env.reference.coeffs.expand(B, -1, -1), cgan.n_x)
        omega = torch.full((B,), env.reference.omega, dtype=torch.float64)
        z, err = best_latent(cgan, label, omega, true_coefficients(env, env.base_params, cgan.n_u))
        with torch.no_grad():
            _, J = cgan.generate_with_jacobian(z, label, omega)
        eig = torch.linalg.eigvalsh(period_gram(J))
        out[where] = {
            "best_z_error": float(err.median()),
            "conditioning": float((eig[:, 0] / eig[:, -1]).median()),
            "lambda_min": float(eig[:, 0].median()),
            "plants": B,
        }
    return out
