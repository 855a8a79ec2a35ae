"""Performance measures of eq5.1 (IAE, CE, IAR, J_p), recovery time, and result tables.

    IAE = int_0^tf Q |x_tilde|_1 dt,  CE = int_0^tf R1 |u|_1 dt,  IAR = int_0^tf R2 |u_dot|_1 dt,
    J_p = IAE + CE + IAR                                                              (eq5.1)

with diagonal Q, R1, R2. The integrals are sums over the control periods of the log (u is
held over each period, so int |u_dot| dt is the total variation sum_k |u_k+1 - u_k|).

Default weights. The paper does not give Q, R1, R2. We calibrated them once (scalar multiples
of the identity) so that the baseline's first simulation (Table 2 plant, +25 % payload at
22 s, no disturbance) gives the paper's Table 4 values IAE = 16.43, CE = 30.55, IAR = 49.25;
every other cell is then comparable with the paper's. ``python recipes/calibrate_metrics.py``
reproduces the numbers below.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from metarl import keys

# calibrated by recipes/calibrate_metrics.py (see the module docstring)
CALIBRATED_Q = 2.80249
CALIBRATED_R1 = 0.00579337
CALIBRATED_R2 = 0.00147277

PAPER_TABLE_4 = {
    "sim1": {
        "baseline": {"IAE": 16.43, "CE": 30.55, "IAR": 49.25, "J_p": 96.23},
        "indirect": {"IAE": 11.50, "CE": 29.20, "IAR": 30.5, "J_p": 71.2},
        "direct": {"IAE": 11.25, "CE": 28.55, "IAR": 29.64, "J_p": 69.44},
    },
    "sim2": {
        "baseline": {"IAE": 22.77, "CE": 36.15, "IAR": 63.74, "J_p": 122.66},
        "indirect": {"IAE": 19.46, "CE": 32.70, "IAR": 44.06, "J_p": 96.22},
        "direct": {"IAE": 15.33, "CE": 31.08, "IAR": 40.79, "J_p": 87.20},
    },
}


@dataclass
class MetricsConfig:
    """Weights of eq5.1 and the recovery criterion."""

    q: list[float] = field(default_factory=lambda: [CALIBRATED_Q])
    """diagonal of Q, weight of the tracking error in IAE (one entry per joint, or one for all)"""
    r1: list[float] = field(default_factory=lambda: [CALIBRATED_R1])
    """diagonal of R1, weight of the control in CE (one entry per joint, or one for all)"""
    r2: list[float] = field(default_factory=lambda: [CALIBRATED_R2])
    """diagonal of R2, weight of the control rate in IAR (one entry per joint, or one for all)"""
    recovery_tol: float = 0.05
    """|x_tilde|_inf (rad) below which the plant counts as recovered after an event"""
    recovery_hold: float = 1.0
    """the error must stay below recovery_tol for at least this long (s) before the log ends"""
    rms_windows: list[list[float]] = field(default_factory=lambda: [[12.0, 22.0], [32.0, 40.0]])
    """[t0, t1] windows (s) of the steady-state RMS of x-tilde (rms_<t0>_<t1>; windows past the run's end are
    skipped)"""

    def __post_init__(self):
        for name in ("q", "r1", "r2"):
            w = getattr(self, name)
            if not all(math.isfinite(v) and v >= 0 for v in w):
                raise ValueError(f"metric weights {name} must be finite and >= 0, got {w}")
        if not (math.isfinite(self.recovery_tol) and self.recovery_tol > 0):
            raise ValueError(f"recovery_tol must be > 0, got {self.recovery_tol}")
        if not (math.isfinite(self.recovery_hold) and self.recovery_hold >= 0):
            raise ValueError(f"recovery_hold must be >= 0, got {self.recovery_hold}")
        for w in self.rms_windows:
            if len(w) != 2 or not all(math.isfinite(v) for v in w) or not 0 <= w[0] < w[1]:
                raise ValueError(f"rms_windows need [t0, t1] with 0 <= t0 < t1, got {w}")


class PerformanceAccumulator:
    """The eq5.1 integrals, and the recovery time after ``t_event``, accumulated over consecutive
    (B, T_chunk) chunks of a closed-loop log at the control rate, so that a long run of many
    plants needs no full-rate log in memory. ``update`` each chunk in order, then ``result``."""

    def __init__(self, cfg: MetricsConfig, dt: float, t_event: float | None = None):
        self.cfg, self.dt, self.t_event = cfg, dt, t_event
        self.weights = None
        self.totals = None  # (IAE, CE, IAR), each (B,)
        self.u_last = None
        self.last_bad = None  # time of the last out-of-band sample after t_event, -inf if none
        self.t_end = None
        self.rms = {tuple(w): None for w in cfg.rms_windows}  # window -> (sum |x_tilde|^2, samples), each (B,)

    def update(self, chunk: TensorDict) -> None:
        x = (
            chunk.get(keys.PLANT_POS) if keys.PLANT_POS in chunk.keys(True) else chunk.get(keys.POS)
        )  # the true x where a sensor model measures another
        x_tilde = x - chunk.get(keys.REF_POS)
        u = chunk.get(keys.ACTION)
        if self.weights is None:
            self.weights = metric_weights(self.cfg, u.shape[-1])
            self._n = u.shape[-1]
            self.totals = [torch.zeros(u.shape[0], dtype=torch.float64) for _ in range(3)]
        q, r1, r2 = self.weights
        du = u[:, 1:] - u[:, :-1]
        if self.u_last is not None:
            du = torch.cat([(u[:, 0] - self.u_last).unsqueeze(1), du], 1)
        self.u_last = u[:, -1]
        self.totals[0] += (x_tilde.abs() * q).sum((-1, -2)) * self.dt  # IAE
        self.totals[1] += (u.abs() * r1).sum((-1, -2)) * self.dt  # CE
        self.totals[2] += (du.abs() * r2).sum((-1, -2))  # IAR: total variation of u
        t = chunk.get(keys.TIME)[:, :, 0]  # (B, T)
        for (t0, t1), acc in self.rms.items():
            inside = ((t >= t0 - 1e-9) & (t < t1 - 1e-9)).to(torch.float64)
            sq = ((x_tilde**2).sum(-1) * inside).sum(-1)
            self.rms[(t0, t1)] = (sq, inside.sum(-1)) if acc is None else (acc[0] + sq, acc[1] + inside.sum(-1))
        if self.t_event is not None:
            err = x_tilde.abs().amax(-1)
            bad = (err > self.cfg.recovery_tol) & (t >= self.t_event - 1e-12)
            last = torch.where(bad, t, torch.full_like(t, -math.inf)).amax(-1)
            self.last_bad = last if self.last_bad is None else torch.maximum(self.last_bad, last)
            self.t_end = t[:, -1]

    def result(self) -> dict[str, torch.Tensor]:
        """IAE, CE, IAR, J_p (B,) and, with an event, recovery_s: seconds after t_event from
        which |x_tilde|_inf stays below recovery_tol, held at least recovery_hold before the
        end of the log (inf if not), 0 if the error never left the band."""
        if self.totals is None:
            raise ValueError("no samples were accumulated")
        iae, ce, iar = self.totals
        out = {"IAE": iae, "CE": ce, "IAR": iar, "J_p": iae + ce + iar}
        for (t0, t1), (sq, count) in self.rms.items():
            if bool((count > 0).all()):  # the RMS over both joints of x_tilde (rad)
                out[f"rms_{t0:g}_{t1:g}"] = (sq / (count * self._n)).sqrt()
        if self.t_event is not None:
            if bool((self.t_end < self.t_event - 1e-12).any()):
                raise ValueError(f"event time {self.t_event} is after the end of the log ({float(self.t_end.min())} s)")
            settle = self.last_bad + self.dt  # the first sample back in the band
            never = (self.last_bad >= self.t_end - 1e-12) | (settle > self.t_end - self.cfg.recovery_hold + 1e-12)
            rec = torch.where(torch.isinf(self.last_bad), torch.zeros_like(settle), settle - self.t_event)
            out["recovery_s"] = torch.where(never & ~torch.isinf(self.last_bad), torch.full_like(rec, math.inf), rec)
        return out


def metric_weights(cfg: MetricsConfig, n: int) -> list[torch.Tensor]:
    """Q, R1, R2 of eq5.1 as tensors for ``n`` joints (one entry per joint, or one for all)."""
    ws = [torch.tensor(getattr(cfg, w), dtype=torch.float64) for w in ("q", "r1", "r2")]
    if any(w.shape not in ((n,), (1,)) for w in ws):
        raise ValueError(
            f"metric weights need one entry per joint ({n}) or one for all, got q={cfg.q}, r1={cfg.r1}, r2={cfg.r2}"
        )
    return ws


def performance(log: TensorDict, dt: float, cfg: MetricsConfig) -> dict[str, torch.Tensor]:
    """IAE, CE, IAR and J_p (eq5.1) of each plant of a (B, T) closed-loop log -> (B,) each."""
    acc = PerformanceAccumulator(cfg, dt)
    acc.update(log)
    return acc.result()


def recovery_time(log: TensorDict, t_event: float, tol: float, hold: float = 0.0) -> torch.Tensor:
    """Time after ``t_event`` from which |x_tilde|_inf stays below ``tol`` to the end of the log.

    Returns (B,) seconds; ``inf`` where the plant does not settle at least ``hold`` seconds
    before the end of the log, 0 where it never leaves the band. The log's samples must be
    uniformly spaced (its sample spacing plays the role of dt).
    """
    t = log.get(keys.TIME)[0, :, 0]
    spacing = float(t[1] - t[0]) if t.shape[0] > 1 else 0.0
    acc = PerformanceAccumulator(MetricsConfig(recovery_tol=tol, recovery_hold=hold), spacing, t_event)
    acc.update(log.select(keys.TIME, keys.POS, keys.REF_POS).set(keys.ACTION, torch.zeros_like(log.get(keys.POS))))
    return acc.result()["recovery_s"]


def summarize(values: torch.Tensor) -> dict[str, float]:
    """Mean and 95 % confidence half-width (Student t) over plants."""
    v = values.to(torch.float64)
    n = v.numel()
    mean = float(v.mean())
    if n < 2:
        return {"mean": mean, "ci95": float("nan"), "n": n}
    from scipy import stats

    half = float(stats.t.ppf(0.975, n - 1) * v.std(unbiased=True) / math.sqrt(n))
    return {"mean": mean, "ci95": half, "n": n}


def adaptation_efficiency(iae: torch.Tensor, iae_z0: torch.Tensor, iae_oracle: torch.Tensor) -> torch.Tensor:
    """eta = (IAE_cgan_z0 - IAE) / (IAE_cgan_z0 - IAE_oracle) per plant (DESIGN.md, "How adaptation is
    judged"): 0 is no better than the non-adaptive CGAN, 1 as good as the true plant's inverse dynamics
    (the oracle that does not cancel d). NaN where the oracle is not better than cgan_z0."""
    gap = iae_z0 - iae_oracle
    return torch.where(gap > 0, (iae_z0 - iae) / gap, torch.nan)


def summarize_median(values: torch.Tensor) -> dict[str, float]:
    """Median and its distribution-free 95 % confidence interval over plants (the order statistics
    whose ranks bound the median with >= 95 % binomial coverage; NaNs dropped): {"median", "lo", "hi", "n"}."""
    v = values.to(torch.float64)
    v = torch.sort(v[~torch.isnan(v)]).values
    n = v.numel()
    if n == 0:
        return {"median": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    med = float(v.median()) if n % 2 else float(0.5 * (v[n // 2 - 1] + v[n // 2]))
    from scipy import stats

    j = int(stats.binom.ppf(0.025, n, 0.5))  # ranks j+1 .. n-j (1-based) cover the median with >= 95 %
    while j > 0 and stats.binom.cdf(j - 1, n, 0.5) * 2 > 0.05:
        j -= 1
    if j == 0:  # too few plants for a 95 % interval
        return {"median": med, "lo": float(v[0]), "hi": float(v[-1]), "n": n}
    lo, hi = float(v[j - 1]), float(v[n - j])
    return {"median": med, "lo": lo, "hi": hi, "n": n}


def median_table(results: dict[str, dict[str, dict[str, float]]], metrics: list[str], digits: int = 2) -> str:
    """results[column][metric] = summarize_median(...) -> a markdown table "median [lo, hi]", metrics as rows."""
    return _table(results, metrics, lambda s: f"{s['median']:.{digits}f} [{s['lo']:.{digits}f}, {s['hi']:.{digits}f}]")


def markdown_table(results: dict[str, dict[str, dict[str, float]]], metrics: list[str], digits: int = 2) -> str:
    """results[column][metric] = {"mean": ..., "ci95": ...} -> a markdown table, metrics as rows."""

    def cell(s):
        if s.get("n", 1) > 1 and math.isfinite(s.get("ci95", float("nan"))):
            return f"{s['mean']:.{digits}f} ± {s['ci95']:.{digits}f}"
        return f"{s['mean']:.{digits}f}"

    return _table(results, metrics, cell)


def _table(results: dict, metrics: list[str], cell) -> str:
    cols = list(results)
    lines = ["| metric | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for m in metrics:
        lines.append(
            f"| {m} | " + " | ".join("–" if results[c].get(m) is None else cell(results[c][m]) for c in cols) + " |"
        )
    return "\n".join(lines) + "\n"


def write_json(obj, path) -> None:
    """JSON written to a temporary file and renamed."""
    import os
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=float))
    os.replace(tmp, path)
