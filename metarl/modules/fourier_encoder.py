"""FourierEncoder: x_d samples -> (C_xd, omega) online, in the loop (eq3.13, Gams et al. 2009).

An adaptive-frequency oscillator (:class:`metarl.fourier.AdaptiveFrequencyOscillator`) with one
phase shared by all joints (x_d has one fundamental frequency) and a Fourier series per joint
learns the TFS of the measured reference while the loop runs; its state is per-plant carried
state. It writes ("ref", "coeffs") and ("ref", "omega") — the keys the CGAN policy reads —
replacing the designed TFS description the env publishes, for references known only as
samples. ``coupling = 0`` keeps omega at ``omega0`` (a known frequency).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Unbounded

from metarl import keys
from metarl.fourier import afo_coefficients, afo_step, tfs_eval
from metarl.modules.tensor_module import TensorModule

ENC_PHI = ("encoder", "phi")
ENC_OMEGA = ("encoder", "omega")
ENC_ALPHA = ("encoder", "alpha")
ENC_BETA = ("encoder", "beta")
log = logging.getLogger(__name__)


@dataclass
class FourierEncoderConfig:
    """The online encoder of the reference."""

    n_harmonics: int = 1
    """harmonics n_x learned"""
    omega0: float = 6.283185307179586
    """initial (or, with coupling = 0, the known) frequency (rad/s)"""
    coupling: float = 2.0
    """K of the frequency adaptation (0 = fixed frequency)"""
    learning_rate: float = 2.0
    """eta of the Fourier coefficients"""

    def __post_init__(self):
        if self.n_harmonics < 0 or not self.omega0 > 0 or self.coupling < 0 or not self.learning_rate > 0:
            raise ValueError(f"need n_harmonics >= 0, omega0 > 0, coupling >= 0, learning_rate > 0; got {self}")


class EncoderOutput(NamedTuple):
    """What :class:`FourierEncoder` returns each step."""

    coeffs: torch.Tensor
    """(B, n, 2 n_x + 1) C_xd, the reference's estimated TFS coefficients"""
    omega: torch.Tensor
    """(B, 1) the estimated frequency"""
    next_phi: torch.Tensor
    """(B, 1) the oscillator's phase, carried"""
    next_omega: torch.Tensor
    """(B, 1) its frequency, carried"""
    next_alpha: torch.Tensor
    """(B, n, n_x + 1) its cosine coefficients, carried"""
    next_beta: torch.Tensor
    """(B, n, n_x) its sine coefficients, carried"""


class FourierEncoder(nn.Module):
    """One oscillator step per control period on x_d; outputs C_xd (B, n, 2 n_x + 1) and omega (B, 1)."""

    def __init__(self, cfg: FourierEncoderConfig, dt: float):
        super().__init__()
        self.cfg, self.dt = cfg, dt

    def forward(self, t, x_d, phi, omega, alpha, beta, is_init=None) -> EncoderOutput:
        if is_init is not None and bool(
            is_init.any()
        ):  # a plant's first step: its oscillator starts at x_d(0), at rest
            fresh = is_init.reshape(-1, 1)
            phi = torch.where(fresh, 0.0, phi)
            omega = torch.where(fresh, self.cfg.omega0, omega)
            alpha = torch.where(
                fresh.unsqueeze(-1), torch.cat([2 * x_d.unsqueeze(-1), torch.zeros_like(alpha[..., 1:])], -1), alpha
            )
            beta = torch.where(fresh.unsqueeze(-1), 0.0, beta)
        _, phi, omega, alpha, beta = afo_step(
            phi, omega, alpha, beta, x_d, self.dt, self.cfg.coupling, self.cfg.learning_rate
        )
        coeffs = afo_coefficients(phi, omega, alpha, beta, t + self.dt)
        return EncoderOutput(coeffs, omega, phi, omega, alpha, beta)


def make_fourier_encoder(cfg: FourierEncoderConfig, dt: float) -> TensorModule:
    """The encoder at the head of a chain: it reads x_d and writes (C_xd, omega); at a plant's reset (InitTracker's
    is_init) its oscillator starts from the offset x_d(0) with no harmonics, at omega0."""
    return TensorModule(
        FourierEncoder(cfg, dt),
        in_keys={
            "t": keys.TIME,
            "x_d": keys.REF_POS,
            "phi": ENC_PHI,
            "omega": ENC_OMEGA,
            "alpha": ENC_ALPHA,
            "beta": ENC_BETA,
            "is_init": keys.IS_INIT,
        },
        out_keys={
            "coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "next_phi": ("next", *ENC_PHI),
            "next_omega": ("next", *ENC_OMEGA),
            "next_alpha": ("next", *ENC_ALPHA),
            "next_beta": ("next", *ENC_BETA),
        },
    )


def encoder_state(cfg: FourierEncoderConfig, n_dof: int, batch: int) -> dict:
    """Carried state, key -> (spec, initial value): phase 0, omega0, coefficients 0."""
    f64 = torch.float64
    return {
        ENC_PHI: (Unbounded((batch, 1), dtype=f64), 0.0),
        ENC_OMEGA: (Unbounded((batch, 1), dtype=f64), float(cfg.omega0)),
        ENC_ALPHA: (Unbounded((batch, n_dof, cfg.n_harmonics + 1), dtype=f64), 0.0),
        ENC_BETA: (Unbounded((batch, n_dof, cfg.n_harmonics), dtype=f64), 0.0),
    }


ENC_ERROR = ("encoder", "error")  # the guard's running relative prediction error of x_d


@dataclass
class EncodedFamilyCheck:
    """When the family check of an encoded reference runs (the encoder's estimate against the CGAN's trained ranges)."""

    settle_tol: float = 0.02
    """the oscillator has settled once its running error |x_d - C_xd Phi(t)| / |C_xd's harmonics| (over one period)
    is below this"""
    every_s: float = 0.1
    """seconds between checks"""

    def __post_init__(self):
        if not (self.settle_tol > 0 and self.every_s > 0):
            raise ValueError(f"need settle_tol > 0 and every_s > 0; got {self}")


class ReferenceOutsideFamily(RuntimeError):
    """The encoded reference, settled, lies outside the CGAN's trained family; names the time and the plants' (C_xd,
    omega)."""

    def __init__(self, message: str, t: float, state: dict):
        super().__init__(message)
        self.t, self.state, self.log = t, state, None

    def __reduce__(self):
        return type(self), (str(self), self.t, self.state), {"log": self.log}


class EncodedFamilyGuard(nn.Module):
    """Checks the encoder's (C_xd, omega) every ``every_s`` against ``problems`` (C (n, K), omega -> the ways it leaves
    the CGAN's family, metarl.data.family): while a plant's oscillator has not settled, a warning (once) that the check
    waits; once it has, a reference outside the family raises :class:`ReferenceOutsideFamily` (``mode="error"``) or
    warns once."""

    def __init__(self, cfg: EncodedFamilyCheck, problems, dt: float, omega0: float, mode: str = "error"):
        super().__init__()
        self.cfg, self.problems, self.dt, self.mode = cfg, problems, dt, mode
        self.rate = dt / (2 * math.pi / omega0)  # the running error's weight: an average over one period
        self.every = max(1, int(round(cfg.every_s / dt)))
        self.warned_unsettled = self.warned_outside = self.said_settled = False

    def forward(self, t, x_d, coeffs, omega, error) -> torch.Tensor:
        x_hat = tfs_eval(coeffs, t.squeeze(-1), omega.squeeze(-1))  # (B, n)
        scale = coeffs[..., 1:].flatten(1).norm(dim=-1, keepdim=True).clamp_min(1e-9)
        error = error + self.rate * ((x_d - x_hat).norm(dim=-1, keepdim=True) / scale - error)
        k = int(round(float(t[0, 0]) / self.dt))
        if k % self.every == 0 and k > 0:
            self._check(float(t[0, 0]), coeffs, omega, error)
        return error

    def _check(self, t: float, coeffs, omega, error) -> None:
        settled = (error[:, 0] <= self.cfg.settle_tol).tolist()
        if not all(settled) and not self.warned_unsettled:
            self.warned_unsettled = True
            log.warning(
                "t = %.2f s: the FourierEncoder has not settled on %d of %d plants (running error %.3g > %g): the "
                "family "
                "check of the encoded reference waits for it",
                t,
                settled.count(False),
                len(settled),
                float(error.max()),
                self.cfg.settle_tol,
            )
        if all(settled) and not self.said_settled:
            self.said_settled = True
            log.info(
                "t = %.2f s: the FourierEncoder has settled on every plant (running error %.3g <= %g)",
                t,
                float(error.max()),
                self.cfg.settle_tol,
            )
        for p in (i for i, ok in enumerate(settled) if ok):
            problems = self.problems(coeffs[p], float(omega[p, 0]))
            if not problems:
                continue
            text = (
                f"t = {t:.2f} s: plant {p}'s encoded reference (settled) lies outside the CGAN's family: "
                + "; ".join(problems)
            )
            if self.mode == "error":
                raise ReferenceOutsideFamily(
                    text + " (cgan.family=warn runs anyway)",
                    t,
                    {"coeffs": coeffs[p].tolist(), "omega": float(omega[p, 0])},
                )
            if not self.warned_outside:
                self.warned_outside = True
                log.warning("%s (cgan.family=warn: running anyway)", text)
            return


def make_encoded_family_guard(
    cfg: EncodedFamilyCheck, problems, dt: float, omega0: float, mode: str = "error"
) -> TensorModule:
    return TensorModule(
        EncodedFamilyGuard(cfg, problems, dt, omega0, mode),
        in_keys={
            "t": keys.TIME,
            "x_d": keys.REF_POS,
            "coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "error": ENC_ERROR,
        },
        out_keys={"error": ("next", *ENC_ERROR)},
    )


def guard_state(batch: int) -> dict:
    """The guard's carried state: the running error, 1 (unsettled) at reset."""
    return {ENC_ERROR: (Unbounded((batch, 1), dtype=torch.float64), 1.0)}
