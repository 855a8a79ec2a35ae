"""A reference known only as samples, as the env's plants track it.

The samples come from a user's file (:func:`metarl.envs.reference_samples.load_reference_samples`) or from the designed
reference recorded (:func:`recorded_like`: resampled, with encoder noise and a slow drift of its frequency). The env
tracks the least-squares quintic spline through them (knots every ``knot_spacing`` s, which smooths the noise), so that
x_d, x_d_dot and x_d_ddot exist at every control period; what the controllers are told of the reference's TFS
description is the env's ``source`` (:class:`~metarl.envs.reference.TrackedReferenceConfig`).

:class:`SampledReference` answers like a :class:`~metarl.envs.reference.TFSReference`: ``reference(t, order)``, and a
TFS
description ``coeffs``/``omega`` for the analysis and the privileged rows (the designed reference a recording resamples,
or a file's offline fit, :func:`fit_tfs`), never read by the controllers when the source is the encoder.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.interpolate import make_interp_spline, make_lsq_spline
from scipy.optimize import minimize_scalar

from metarl.envs.reference import ReferenceConfig, TFSReference, TrackedReferenceConfig
from metarl.envs.reference_samples import ReferenceSamples, load_reference_samples
from metarl.fourier import from_offset_cos_sin, tfs_eval, tfs_fit

SPLINE_ORDER = 5  # quintic: x_d_ddot is twice continuously differentiable between knots, C^4 across them


def recorded_like(
    ref: ReferenceConfig, duration: float, rate: float = 100.0, noise: float = 0.0, drift: float = 0.0, seed: int = 0
) -> ReferenceSamples:
    """The reference ``ref`` sampled at ``rate`` Hz over ``duration`` s, its frequency drifting linearly from omega to
    omega (1 + drift) over the duration (phase omega (t + drift t^2 / (2 duration))), plus Gaussian noise of ``noise``
    rad."""
    if not (duration > 0 and rate > 0 and noise >= 0 and math.isfinite(drift)):
        raise ValueError(
            f"need duration > 0, rate > 0, noise >= 0 and a finite drift; got {duration}, {rate}, {noise}, {drift}"
        )
    C = from_offset_cos_sin(ref.offset, ref.cos, ref.sin)  # (n, 2 m + 1)
    t = torch.arange(0.0, duration + 0.5 / rate, 1.0 / rate, dtype=torch.float64)
    q = tfs_eval(C, t + drift * t**2 / (2 * duration), ref.omega)  # the series at the drifted phase's time, (T, n)
    if noise > 0:
        q = q + noise * torch.randn(q.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return ReferenceSamples(t, q)


def fit_tfs(samples: ReferenceSamples, n_harmonics: int, omega_low: float) -> tuple[torch.Tensor, float]:
    """The TFS (C (n, 2 n_harmonics + 1), omega) fitting ``samples`` best in least squares: omega from the periodogram's
    peak above ``omega_low`` (rad/s), refined by minimising the fit's residual within one bin of it."""
    t, q = samples.t.numpy() - float(samples.t[0]), samples.q_d.numpy()
    span = float(t[-1])
    grid = np.linspace(0.0, span, max(2048, 8 * len(t)))
    y = np.stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])], -1)
    power = (np.abs(np.fft.rfft(y - y.mean(0), axis=0)) ** 2).sum(-1)
    freqs = 2 * math.pi * np.fft.rfftfreq(len(grid), grid[1] - grid[0])
    power[freqs < omega_low] = 0.0
    peak, step = float(freqs[int(np.argmax(power))]), float(freqs[1])
    tt, qt = torch.from_numpy(t), torch.from_numpy(np.ascontiguousarray(q))

    def residual(omega: float) -> float:
        C = tfs_fit(tt, qt, omega, n_harmonics)
        return float((tfs_eval(C, tt, omega) - qt).pow(2).sum())

    best = minimize_scalar(
        residual,
        bounds=(max(peak - step, omega_low), peak + step),
        method="bounded",
        options={"xatol": 1e-9},
    )
    omega = float(best.x)
    return tfs_fit(tt, qt, omega, n_harmonics), omega


class SampledReference:
    """x_d(t) of samples: the least-squares quintic spline through them, on the episode's clock (the first sample at t
    = 0).

    ``coeffs`` (n, 2 n_x + 1) and ``omega``: its TFS description for the analysis (see the module docstring)."""

    def __init__(self, samples: ReferenceSamples, knot_spacing: float, coeffs: torch.Tensor, omega: float, where: str):
        t = samples.t.numpy() - float(samples.t[0])
        q = samples.q_d.numpy()
        if len(t) <= SPLINE_ORDER:
            raise ValueError(f"{where}: {len(t)} samples; a quintic spline needs at least {SPLINE_ORDER + 1}")
        gap = float(np.diff(t).max())
        if knot_spacing == 0:
            self.spline = make_interp_spline(t, q, k=SPLINE_ORDER)
        else:
            if knot_spacing < 2 * gap:
                raise ValueError(
                    f"{where}: reference.knot_spacing = {knot_spacing:g} s is below twice the samples' largest gap "
                    f"({gap:.4g} s): choose at least {2 * gap:.4g} s, or 0 to pass through every sample"
                )
            inner = np.arange(knot_spacing, t[-1] - knot_spacing / 2, knot_spacing)
            knots = np.r_[[0.0] * (SPLINE_ORDER + 1), inner, [t[-1]] * (SPLINE_ORDER + 1)]
            self.spline = make_lsq_spline(t, q, knots, k=SPLINE_ORDER)
        self.duration = float(t[-1])
        self.samples = samples
        self.coeffs = coeffs
        self.omega = float(omega)

    shared = True  # every plant tracks it

    @property
    def n_harmonics(self) -> int:
        return (self.coeffs.shape[-1] - 1) // 2

    def __call__(self, t: torch.Tensor, order: int = 0) -> torch.Tensor:
        """d^order x_d / dt^order at times t (T,) within the samples' span -> (T, n)."""
        tt = t.detach().to(torch.float64).reshape(-1).numpy()
        if tt.size and (tt.min() < -1e-12 or tt.max() > self.duration + 1e-9):
            raise ValueError(
                f"the sampled reference spans [0, {self.duration:.4g}] s; asked for t in [{tt.min():.4g}, "
                f"{tt.max():.4g}] s"
            )
        return torch.from_numpy(np.ascontiguousarray(self.spline(tt, order)))


def sampled_reference(cfg: TrackedReferenceConfig, n_dof: int, t_final: float) -> SampledReference:
    """The env's reference of ``cfg`` known as samples (``cfg.sampled``), covering the episode [0, t_final]."""
    if cfg.samples is not None:
        samples = load_reference_samples(cfg.samples, n_dof, 2 * math.pi / cfg.omega)
        span = samples.duration
        if span < t_final - 1e-9:
            raise ValueError(
                f"{cfg.samples}: the samples span {span:.4g} s, the episode runs to t_final = {t_final:g} s: "
                "record longer or shorten env.t_final"
            )
        coeffs, omega = fit_tfs(samples, len(cfg.cos[0]) if cfg.cos else 1, 0.5 * 2 * math.pi / span)
        return SampledReference(samples, cfg.knot_spacing, coeffs, omega, str(cfg.samples))
    rec = cfg.recording
    designed = cfg.designed()
    coeffs = TFSReference(designed, n_dof).coeffs  # the design's checks: rows, finite values, omega
    samples = recorded_like(designed, t_final, rec.rate_hz, rec.noise, rec.drift, rec.seed)
    if samples.duration < t_final - 1e-9:  # a rate slower than 1 / t_final
        raise ValueError(f"reference.recording.rate_hz = {rec.rate_hz:g} gives no sample at t_final = {t_final:g} s")
    return SampledReference(samples, cfg.knot_spacing, coeffs, designed.omega, f"the recording at {rec.rate_hz:g} Hz")
