"""How well the FourierEncoder (eq3.13) encodes a reference known only as samples: C_xd(t) and omega(t) against the
designed.

- :func:`~metarl.envs.sampled_reference.recorded_like`: a designed reference as a recording would give it: resampled at
  ``rate`` Hz, with encoder noise and a slow linear drift of its frequency.
- :func:`encode_samples`: the encoder module stepped every control period ``dt`` on the samples (linearly interpolated
  between them, as a controller reading the latest recorded point would see them).
- :func:`coefficient_error`: |C_xd(t) - C_designed| / |C_designed| per time, in the designed reference's frame.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from metarl.envs.reference_samples import ReferenceSamples
from metarl.modules.fourier_encoder import FourierEncoder, FourierEncoderConfig


def encode_samples(samples: ReferenceSamples, cfg: FourierEncoderConfig, dt: float) -> dict[str, torch.Tensor]:
    """The encoder's C_xd (T, n, 2 n_x + 1) and omega (T,) at every control period t_k = t_0 + k dt of the samples'
    span."""
    t0, t1 = float(samples.t[0]), float(samples.t[-1])
    steps = int(math.floor((t1 - t0) / dt + 1e-9))
    t = t0 + dt * torch.arange(steps, dtype=torch.float64)
    ts, qs = samples.t.numpy(), samples.q_d.numpy()
    x = torch.from_numpy(np.stack([np.interp(t.numpy(), ts, qs[:, j]) for j in range(qs.shape[1])], -1))  # (T, n)
    n = x.shape[1]
    encoder = FourierEncoder(cfg, dt)
    phi, omega = torch.zeros(1, 1, dtype=torch.float64), torch.full((1, 1), cfg.omega0, dtype=torch.float64)
    alpha = torch.zeros(1, n, cfg.n_harmonics + 1, dtype=torch.float64)
    beta = torch.zeros(1, n, cfg.n_harmonics, dtype=torch.float64)
    coeffs, omegas = [], []
    with torch.no_grad():
        for k in range(steps):
            out = encoder(t[k : k + 1, None], x[k : k + 1], phi, omega, alpha, beta)
            phi, omega, alpha, beta = out.next_phi, out.next_omega, out.next_alpha, out.next_beta
            coeffs.append(out.coeffs[0])
            omegas.append(out.omega[0, 0])
    return {"t": t + dt, "coeffs": torch.stack(coeffs), "omega": torch.stack(omegas)}


def coefficient_error(coeffs: torch.Tensor, designed: torch.Tensor) -> torch.Tensor:
    """|C(t) - C_designed| / |C_designed| (Frobenius over joints and harmonics) per time, coeffs (T, n, K), designed
    (n, K)."""
    return (coeffs - designed).flatten(1).norm(dim=-1) / designed.norm()


def amplitude_error(coeffs: torch.Tensor, designed: torch.Tensor) -> torch.Tensor:
    """The phase-free error per time: offsets and each harmonic's magnitude sqrt(a^2 + b^2) per joint against the
    designed, |.| / |designed's| (a drifting frequency rotates the absolute-frame coefficients, not these)."""

    def parts(C):
        m = (C.shape[-1] - 1) // 2
        return torch.cat([C[..., :1], torch.hypot(C[..., 1 : m + 1], C[..., m + 1 :])], -1)

    d = parts(designed)
    return (parts(coeffs) - d).flatten(1).norm(dim=-1) / d.norm()


def true_omega(t: torch.Tensor, omega: float, drift: float, duration: float) -> torch.Tensor:
    """The instantaneous frequency of :func:`recorded_like`'s reference, omega (1 + drift t / duration)."""
    return omega * (1 + drift * t / duration)
