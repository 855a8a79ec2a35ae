"""Desired trajectories given by TFS coefficients and a frequency (eq3.13, eq_Kernel)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from metarl.fourier import from_offset_cos_sin, pad_harmonics, tfs_eval


@dataclass
class ReferenceConfig:
    """x_d,i(t) = offset_i + sum_k cos[i][k] cos((k+1) omega t) + sin[i][k] sin((k+1) omega t): a designed TFS
    reference."""

    offset: list[float] = field(default_factory=lambda: [math.pi / 4, 0.0])
    """constant part of each joint's reference (rad); the paper: [pi/4, 0]"""
    cos: list[Any] = field(default_factory=lambda: [[0.2], [0.0]])
    """cosine amplitudes per joint and harmonic (rad), a list of lists; the paper: [[0.2], [0]]"""
    sin: list[Any] = field(default_factory=lambda: [[0.0], [1.0]])
    """sine amplitudes per joint and harmonic (rad), a list of lists; the paper: [[0], [1]]"""
    omega: float = 2 * math.pi
    """fundamental frequency (rad/s); the paper: 2 pi"""

    def designed(self) -> ReferenceConfig:
        """The designed TFS part alone (offset, cos, sin, omega), a plain ReferenceConfig."""
        return ReferenceConfig(
            offset=list(self.offset), cos=[list(r) for r in self.cos], sin=[list(r) for r in self.sin], omega=self.omega
        )


REFERENCE_SOURCES = ("designed", "encoder")


@dataclass
class RecordingConfig:
    """The designed reference as a recording gives it: sampled, noisy, its frequency drifting (off while rate_hz =
    0)."""

    rate_hz: float = 0.0
    """sampling rate of the recording (Hz); 0: no recording, the designed reference itself"""
    noise: float = 0.0
    """standard deviation of the recorder's encoder noise on every sample (rad)"""
    drift: float = 0.0
    """relative change of the frequency over the episode: omega rises linearly from omega to omega (1 + drift) at
    t_final"""
    seed: int = 0
    """seed of the noise"""

    def __post_init__(self):
        if not (
            math.isfinite(self.rate_hz)
            and self.rate_hz >= 0
            and math.isfinite(self.noise)
            and self.noise >= 0
            and math.isfinite(self.drift)
            and self.drift > -1
        ):
            raise ValueError(
                f"reference.recording needs rate_hz >= 0, noise >= 0 and drift > -1, all finite; got {self}"
            )


@dataclass
class TrackedReferenceConfig(ReferenceConfig):
    """The reference an env's plants track: designed (offset, cos, sin, omega), or known only as samples (a file, or the
    designed one recorded), and what its controllers are told of it (metarl.envs.sampled_reference)."""

    samples: str | None = None
    """a CSV or .npz of t and q_d (one column per joint): the reference known only as samples (implies
    source=encoder)"""
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    """with rate_hz > 0, the designed reference resampled as a recorder gives it (implies source=encoder)"""
    knot_spacing: float = 0.1
    """a sampled reference's x_d, x_d_dot, x_d_ddot: the least-squares quintic spline through the samples with a knot
    every this many seconds (smooths their noise); 0: the spline through every sample"""
    source: str | None = None
    """what the controllers read as (C_xd, omega): designed (the env publishes the TFS description; of a sampled
    reference: the designed one it records, or a file's offline fit) or encoder (the FourierEncoder, eq3.13, encodes x_d
    online at the head of the chain); None: encoder for a sampled reference, designed otherwise"""

    def __post_init__(self):
        if self.source is not None and self.source not in REFERENCE_SOURCES:
            raise ValueError(f"unknown reference.source {self.source!r}; choose one of {REFERENCE_SOURCES}")
        if self.samples is not None and self.recording.rate_hz > 0:
            raise ValueError("give reference.samples (a file) or reference.recording.rate_hz > 0, not both")
        if not (math.isfinite(self.knot_spacing) and self.knot_spacing >= 0):
            raise ValueError(f"reference.knot_spacing must be finite and >= 0, got {self.knot_spacing}")

    @property
    def sampled(self) -> bool:
        """Known only as samples (a file or a recording)."""
        return self.samples is not None or self.recording.rate_hz > 0

    @property
    def encoded(self) -> bool:
        """The controllers read the FourierEncoder's (C_xd, omega), not the env's."""
        return self.source == "encoder" or (self.source is None and self.sampled)


class TFSReference:
    """A periodic reference x_d(t) = C_xd Phi_omega(t) with analytic derivatives: one for every plant (``coeffs`` (n, 2
    n_x + 1)), or one per plant (:meth:`per_plant`: ``coeffs`` (B, n, 2 n_x + 1)) on a shared omega."""

    def __init__(self, cfg: ReferenceConfig, n_dof: int):
        if not (math.isfinite(cfg.omega) and cfg.omega > 0):
            raise ValueError(f"reference omega must be finite and > 0, got {cfg.omega}")
        try:
            self.coeffs = from_offset_cos_sin(cfg.offset, cfg.cos, cfg.sin)
        except ValueError as err:
            raise ValueError(f"reference.offset, cos and sin: {err}") from err
        if self.coeffs.shape[0] != n_dof:
            raise ValueError(
                f"reference.offset, cos and sin have {self.coeffs.shape[0]} rows (joints), the plant has {n_dof}"
            )
        if not torch.isfinite(self.coeffs).all():
            raise ValueError(
                f"reference coefficients must be finite, got offset {cfg.offset}, cos {cfg.cos}, sin {cfg.sin}"
            )
        self.omega = float(cfg.omega)

    @classmethod
    def per_plant(cls, cfgs: list[ReferenceConfig], n_dof: int) -> "TFSReference":
        """One reference per plant (their harmonics padded to the most any has), all on the same omega: a latent law's
        block follows the reference's period, which the plants of one batch share."""
        refs = [cls(c, n_dof) for c in cfgs]
        omegas = sorted({r.omega for r in refs})
        if len(omegas) > 1:
            raise ValueError(
                f"the plants' references must share omega (a batch has one period); got {omegas[:4]}: run each omega "
                "as its own batch"
            )
        m = max(r.n_harmonics for r in refs)
        out = cls.__new__(cls)
        out.coeffs = torch.stack([pad_harmonics(r.coeffs, m) for r in refs])
        out.omega = omegas[0]
        return out

    @property
    def shared(self) -> bool:
        """Every plant tracks the same reference."""
        return self.coeffs.dim() == 2

    @property
    def n_harmonics(self) -> int:
        return (self.coeffs.shape[-1] - 1) // 2

    def __call__(self, t: torch.Tensor, order: int = 0) -> torch.Tensor:
        """d^order x_d / dt^order at times t of shape (B,) -> (B, n)."""
        return tfs_eval(self.coeffs, t, self.omega, order)
