"""The conditional discriminator as a data-driven fault detector (application 4 of the CGAN).

Per step, for each plant of the batch:

1. the TFS coefficients C_u (n, 2 n_u + 1) of the applied control over the last period, a
   moving window of N = T / dt samples (a sliding DFT: the window's sums are updated by the new
   sample and the one leaving, both kept in a per-plant ring buffer), in the absolute time
   frame of eq3.13 — the same coefficients :func:`metarl.fourier.windowed_tfs` computes offline;
2. every ``score_every`` periods, once the window is full, the discriminator's verdict
   D(C_u | C_xd, omega) under the current label (the paper: ~1/2 on the training distribution,
   Goodfellow et al. 2014), held in between;
3. a first-order low-pass of D with time constant ``filter_tau``, started at the first verdict;
4. after ``arm_time`` (the initial transient), a fault is flagged when the filtered verdict
   has stayed outside the band for ``hold`` seconds; the alarm latches and its time is kept.

``center="band"`` uses the band as given (the paper: [0.45, 0.55] around 1/2);
``center="learned"`` moves the band so that its middle is the plant's own filtered verdict at
``arm_time`` — a per-plant change detector, for discriminators whose verdict on healthy plants
spreads wider than the band (beyond the paper; see recipes/fault_detection.py).
The discriminator only sees the steady state: it flags that the loop no longer behaves like
the training data, not which fault it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import nn
from torchrl.data import Categorical, Unbounded

from metarl import keys
from metarl.data.steady_state import pad_harmonics
from metarl.fourier import tfs_kernel
from metarl.modules.cgan import CGAN
from metarl.modules.tensor_module import TensorModule

CENTERS = ("band", "learned")

WINDOW = ("fault", "window")  # ring buffer of the applied u over the last period, (B, N, n)
SUMS = ("fault", "sums")  # sum over the window of u times [1, cos k w t, sin k w t], (B, n, 2 n_u + 1)
CENTER = ("fault", "center")  # middle of the band, per plant (learned at arm_time with center="learned")
RUN = ("fault", "run")  # consecutive control periods the filtered verdict has been outside the band


@dataclass
class FaultDetectorConfig:
    """The discriminator-based fault detector."""

    band: list[float] = field(default_factory=lambda: [0.45, 0.55])
    """ideal band of the filtered verdict (the paper: [0.45, 0.55])"""
    center: str = "band"
    """band: the band as given (the paper); learned: the band's middle moved to the plant's filtered verdict at
    arm_time"""
    filter_tau: float = 1.0
    """time constant (s) of the first-order low-pass on the verdict"""
    hold: float = 0.5
    """time (s) the filtered verdict must stay outside the band before the alarm"""
    arm_time: float = 8.0
    """end (s) of the initial transient: no alarm before (at least one period: the window must be full)"""
    score_every: int = 10
    """control periods between discriminator evaluations (held in between)"""

    def __post_init__(self):
        if (
            len(self.band) != 2
            or not all(math.isfinite(b) for b in self.band)
            or not (0 <= self.band[0] < self.band[1] <= 1)
        ):
            raise ValueError(f"fault band must be [low, high] with 0 <= low < high <= 1, got {self.band}")
        if self.center not in CENTERS:
            raise ValueError(f"fault center must be one of {CENTERS}, got {self.center!r}")
        if not (math.isfinite(self.filter_tau) and self.filter_tau > 0):
            raise ValueError(f"fault filter_tau must be finite and > 0, got {self.filter_tau}")
        for name in ("hold", "arm_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"fault {name} must be finite and >= 0, got {v}")
        if self.score_every < 1:
            raise ValueError(f"fault score_every must be >= 1, got {self.score_every}")


def period_samples(omega: float, dt: float) -> int:
    """N = T / dt samples in one period; the period must be a whole number of control periods
    (to rounding: the window's basis is tabulated over one period)."""
    n = round(2 * math.pi / (omega * dt))
    if n < 1 or abs(n * dt * omega - 2 * math.pi) > 1e-9 * 2 * math.pi:
        raise ValueError(
            f"the period 2 pi / omega = {2 * math.pi / omega} s is not a whole number of control periods dt = {dt}"
        )
    return n


class DetectorSchedule:
    """When the detector acts, in control periods k: the verdict at every k that is a multiple
    of ``score_every`` once the window is full; the alarm test at those of them from arm_time on."""

    def __init__(self, cfg: FaultDetectorConfig, dt: float, n_window: int):
        self.every = cfg.score_every
        self.first = math.ceil((n_window - 1) / self.every) * self.every  # first verdict: the window is full
        self.arm = max(self.first, math.ceil(round(cfg.arm_time / dt, 9) / self.every) * self.every)
        self.step = self.every * dt  # time between verdicts
        self.hold = max(1, math.ceil(round(cfg.hold / self.step, 9)))  # verdicts outside the band before the alarm
        self.alpha = 1.0 - math.exp(-self.step / cfg.filter_tau)  # exact first-order low-pass of the held verdict


class FaultDetectorOutput(NamedTuple):
    """What :class:`FaultDetector` returns each step: the logged verdicts and the carried state."""

    score: torch.Tensor
    """(B, 1) the discriminator's verdict D(C_u | C_xd, omega), held between evaluations"""
    filtered: torch.Tensor
    """(B, 1) its low-pass"""
    alarm: torch.Tensor
    """(B, 1) the latched fault flag (bool)"""
    alarm_time: torch.Tensor
    """(B, 1) the time of the alarm (inf while none)"""
    coeffs: torch.Tensor
    """(B, n, 2 n_u + 1) C_u of the applied u over the last period, at the last evaluation"""
    next_window: torch.Tensor
    """(B, N, n) the ring buffer of u over the last period, carried"""
    next_sums: torch.Tensor
    """(B, n, 2 n_u + 1) the sliding DFT's sums, carried"""
    next_coeffs: torch.Tensor
    """coeffs, carried"""
    next_score: torch.Tensor
    """score, carried"""
    next_filtered: torch.Tensor
    """filtered, carried"""
    next_center: torch.Tensor
    """(B, 1) the band's middle, carried"""
    next_run: torch.Tensor
    """(B, 1) consecutive verdicts outside the band, carried"""
    next_alarm: torch.Tensor
    """alarm, carried"""
    next_alarm_time: torch.Tensor
    """alarm_time, carried"""


class FaultDetector(nn.Module):
    """Moving-window TFS of u -> discriminator -> low-pass -> band test (see the module doc)."""

    def __init__(self, cgan: CGAN, cfg: FaultDetectorConfig, dt: float, omega: float):
        super().__init__()
        self.cgan, self.cfg, self.dt = cgan.eval(), cfg, dt
        self.n_window = period_samples(omega, dt)
        self.when = DetectorSchedule(cfg, dt, self.n_window)
        if cfg.arm_time < (self.n_window - 1) * dt - 1e-12:
            raise ValueError(
                f"fault arm_time = {cfg.arm_time} s is shorter than one period ({self.n_window * dt} s): the window is "
                "not full yet"
            )
        phi = tfs_kernel(
            torch.arange(self.n_window, dtype=torch.float64) * dt, omega, cgan.n_u
        )  # [1/2, cos, sin] at j dt
        self.basis = torch.cat(
            [2 * phi[:, :1], phi[:, 1:]], -1
        )  # (N, 2 n_u + 1): [1, cos k w t, sin k w t], periodic in j
        self.mid = 0.5 * (cfg.band[0] + cfg.band[1])
        self.below, self.above = self.mid - cfg.band[0], cfg.band[1] - self.mid

    def forward(
        self, t, u, x_coeffs, omega, is_init, window, sums, coeffs, score, filtered, center, run, alarm, alarm_time
    ) -> FaultDetectorOutput:
        B, n = u.shape
        when = self.when
        k = torch.round(t / self.dt).long()  # (B, 1)
        if bool(is_init.any()):  # a fresh window
            window.masked_fill_(is_init.view(B, 1, 1), 0.0)
            sums = torch.where(is_init.unsqueeze(-1), 0.0, sums)
        # 1. sliding DFT over the last N samples: the sample leaving the ring buffer (in place)
        # has the same basis value as the one entering (one period apart)
        slot = k % self.n_window
        idx = slot.view(B, 1, 1).expand(B, 1, n)
        leaving = window.gather(1, idx).squeeze(1)  # u(t - T), zero while the window fills
        window.scatter_(1, idx, u.unsqueeze(1))
        sums = sums + (u - leaving).unsqueeze(-1) * self.basis[slot.squeeze(-1)].unsqueeze(-2)
        evaluate = (k >= when.first) & (k % when.every == 0)  # (B, 1)
        if not bool(evaluate.any()):
            return FaultDetectorOutput(
                score,
                filtered,
                alarm,
                alarm_time,
                coeffs,
                window,
                sums,
                coeffs,
                score,
                filtered,
                center,
                run,
                alarm,
                alarm_time,
            )
        # 2. the discriminator's verdict on C_u of eq3.13 over [t - T + dt, t]
        new_coeffs = sums * (2.0 / self.n_window)
        if x_coeffs.shape[-1] != 2 * self.cgan.n_x + 1:
            x_coeffs = pad_harmonics(x_coeffs, self.cgan.n_x)
        with torch.no_grad():
            d = self.cgan.score(new_coeffs, x_coeffs, omega.squeeze(-1)).double().unsqueeze(-1)
        coeffs = torch.where(evaluate.unsqueeze(-1), new_coeffs, coeffs)
        score = torch.where(evaluate, d, score)
        # 3. low-pass, started at the first verdict
        filtered = torch.where(
            evaluate, torch.where(k == when.first, d, filtered + when.alpha * (d - filtered)), filtered
        )
        # 4. band test from arm_time on, hold, latch
        if self.cfg.center == "learned":
            center = torch.where(evaluate & (k == when.arm), filtered, center)
        test = evaluate & (k >= when.arm)
        outside = test & ((filtered < center - self.below) | (filtered > center + self.above))
        run = torch.where(test, torch.where(outside, run + 1, torch.zeros_like(run)), run)
        fire = ~alarm & (run >= when.hold)
        alarm_time = torch.where(fire, t, alarm_time)
        alarm = alarm | fire
        return FaultDetectorOutput(
            score,
            filtered,
            alarm,
            alarm_time,
            coeffs,
            window,
            sums,
            coeffs,
            score,
            filtered,
            center,
            run,
            alarm,
            alarm_time,
        )


def make_fault_detector(cgan: CGAN, cfg: FaultDetectorConfig, dt: float, omega: float) -> TensorModule:
    carried = {
        "window": WINDOW,
        "sums": SUMS,
        "coeffs": keys.FAULT_COEFFS,
        "score": keys.FAULT_SCORE,
        "filtered": keys.FAULT_FILTERED,
        "center": CENTER,
        "run": RUN,
        "alarm": keys.FAULT_ALARM,
        "alarm_time": keys.FAULT_TIME,
    }
    return TensorModule(
        FaultDetector(cgan, cfg, dt, omega),
        in_keys={
            "t": keys.TIME,
            "u": keys.ACTION,
            "x_coeffs": keys.REF_COEFFS,
            "omega": keys.REF_OMEGA,
            "is_init": keys.IS_INIT,
            **carried,
        },
        out_keys={
            "score": keys.FAULT_SCORE,
            "filtered": keys.FAULT_FILTERED,
            "alarm": keys.FAULT_ALARM,
            "alarm_time": keys.FAULT_TIME,
            "coeffs": keys.FAULT_COEFFS,
            **{f"next_{name}": ("next", *key) for name, key in carried.items()},
        },
    )


def fault_detector_state(cgan: CGAN, cfg: FaultDetectorConfig, dt: float, omega: float, batch: int) -> dict:
    """Carried state, key -> (spec, initial value): an empty window, verdicts at the band's middle, no alarm."""
    f64, n, N = torch.float64, cgan.n_dof, period_samples(omega, dt)
    mid = 0.5 * (cfg.band[0] + cfg.band[1])
    vec = lambda *s: Unbounded((batch, *s), dtype=f64)  # noqa: E731
    return {
        WINDOW: (vec(N, n), 0.0),
        SUMS: (vec(n, 2 * cgan.n_u + 1), 0.0),
        keys.FAULT_COEFFS: (vec(n, 2 * cgan.n_u + 1), 0.0),
        keys.FAULT_SCORE: (vec(1), mid),
        keys.FAULT_FILTERED: (vec(1), mid),
        CENTER: (vec(1), mid),
        RUN: (vec(1), 0.0),
        keys.FAULT_ALARM: (Categorical(2, (batch, 1), dtype=torch.bool), False),
        keys.FAULT_TIME: (vec(1), math.inf),
    }


def alarm_times(
    filtered: torch.Tensor, t: torch.Tensor, cfg: FaultDetectorConfig, dt: float, omega: float
) -> torch.Tensor:
    """The detector's rule 4 applied offline to a log of filtered verdicts (B, T) at times t (T,)
    (every control period or every few, as long as every verdict instant is in the log): the
    alarm time of each plant (B,), inf if none. For sweeping the band, the hold or the arming
    time over one set of runs (the ROC) without simulating again; ``dt`` is the control period."""
    if filtered.ndim != 2 or t.shape != filtered.shape[-1:]:
        raise ValueError(f"need filtered (B, T) and t (T,), got {tuple(filtered.shape)} and {tuple(t.shape)}")
    when = DetectorSchedule(cfg, dt, period_samples(omega, dt))
    k = torch.round(t / dt).long()
    at = (k >= when.first) & (k % when.every == 0)
    expected = torch.arange(when.first, int(k[-1]) + 1, when.every)
    if not torch.equal(k[at], expected):
        raise ValueError(
            f"the log must hold every verdict instant (every {when.every} control periods from step {when.first})"
        )
    f, k = filtered[:, at], k[at]
    if cfg.center == "learned":
        hit = (k == when.arm).nonzero().flatten()
        if len(hit) == 0:
            raise ValueError(f"the log does not reach arm_time = {cfg.arm_time} s")
        center = f[:, int(hit[0]) : int(hit[0]) + 1]
    else:
        center = torch.full_like(f[:, :1], 0.5 * (cfg.band[0] + cfg.band[1]))
    mid = 0.5 * (cfg.band[0] + cfg.band[1])
    outside = (k >= when.arm) & ((f < center - (mid - cfg.band[0])) | (f > center + (cfg.band[1] - mid)))
    count = outside.long().cumsum(-1)
    run = count - torch.cummax(torch.where(outside, 0, count), -1).values  # consecutive verdicts outside the band
    fired = run >= when.hold
    first = torch.where(fired.any(-1), fired.long().argmax(-1), -1)
    times = t[at]
    return torch.where(first >= 0, times[first.clamp(min=0)], torch.full_like(first, math.inf, dtype=t.dtype))
