"""Measuring the discriminator's fault detector over many runs: rates, delays, ROC curves."""

from __future__ import annotations

import dataclasses
import math

import torch

from metarl.envs.faults import FaultConfig
from metarl.modules.fault_detector import FaultDetectorConfig, alarm_times

FAULT_CASES = ("payload40", "payload60", "payload80", "payload100", "friction3", "actuator30", "sensor_bias")


def fault_cases(cases, time: float, sensor_bias: list[float]) -> dict[str, FaultConfig]:
    """The named fault cases as FaultConfigs, all at ``time``."""
    out = {}
    for case in cases:
        if case.startswith("payload"):
            out[case] = FaultConfig(kind="payload", time=time, payload_frac=int(case[len("payload") :]) / 100)
        elif case == "friction3":
            out[case] = FaultConfig(kind="friction", time=time, friction_factor=3.0)
        elif case == "actuator30":
            out[case] = FaultConfig(kind="actuator", time=time, actuator_loss=0.3)
        elif case == "sensor_bias":
            out[case] = FaultConfig(kind="sensor_bias", time=time, sensor_bias=list(sensor_bias))
        else:
            raise ValueError(f"unknown fault case {case!r}; choose from {FAULT_CASES}")
    return out


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a rate k / n."""
    if n <= 0:
        raise ValueError(f"need n > 0 runs, got {n}")
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def _alarms(traces: dict, det: FaultDetectorConfig, dt: float, omega: float) -> dict[str, torch.Tensor]:
    return {name: alarm_times(filtered, t, det, dt, omega) for name, (filtered, t) in traces.items()}


def detection_summary(
    traces: dict, det: FaultDetectorConfig, dt: float, omega: float, t_fault: float, in_range: dict
) -> dict:
    """``traces[name] = (filtered (B, T), t (T,))`` logged verdicts of each run set, ``dt`` the control period,
    ``omega`` the reference's frequency. Per run set (``"healthy"`` and the fault cases): runs, early alarms (healthy:
    any alarm; faulty: an alarm before the fault), detections (an alarm at or after the fault), the delay's median and
    quartiles over the detected runs, and detections split by whether the faulty plant is still inside the training box
    (``in_range[name]``, (B,) bool, for the run sets it holds); and the filtered verdict at the arming time (5 %,
    median, 95 % over the plants) with the median |change| of the filtered verdict from then to the end of the run."""
    rows = {}
    arm = det.arm_time
    for name, alarm in _alarms(traces, det, dt, omega).items():
        filtered, t = traces[name]
        at_arm = filtered[:, int((t - arm).abs().argmin())]
        verdict = torch.quantile(at_arm, torch.tensor([0.05, 0.5, 0.95], dtype=at_arm.dtype)).tolist()
        shift = float((filtered[:, -1] - at_arm).abs().median())
        healthy = name == "healthy"
        early = torch.isfinite(alarm) if healthy else alarm < t_fault - 1e-9
        detected = torch.zeros_like(early) if healthy else torch.isfinite(alarm) & ~early
        delay = (alarm[detected] - t_fault).to(torch.float64)
        q = (
            torch.quantile(delay, torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64)).tolist()
            if len(delay)
            else [math.nan] * 3
        )
        rows[name] = {
            "runs": len(alarm),
            "early": int(early.sum()),
            "detected": int(detected.sum()),
            "delay_q25": q[0],
            "delay_median": q[1],
            "delay_q75": q[2],
            "verdict_q05": verdict[0],
            "verdict_median": verdict[1],
            "verdict_q95": verdict[2],
            "shift_median": shift,
        }
        if name in in_range:
            inside = in_range[name]
            rows[name].update(
                in_range=int(inside.sum()),
                detected_in=int((detected & inside).sum()),
                detected_out=int((detected & ~inside).sum()),
            )
    return rows


def roc_curves(traces: dict, det: FaultDetectorConfig, dt: float, omega: float, t_fault: float, half_widths) -> dict:
    """False-alarm rate on the healthy runs and detection rate of each fault case for bands
    of the given half-widths around the detector's centre (the band's middle, or the learned one)."""
    if "healthy" not in traces:
        raise ValueError("the ROC needs the healthy runs")
    mid = 0.5 * (det.band[0] + det.band[1])
    out = {"half_width": [], "false_alarm": {}, "detection": {}}
    for h in half_widths:
        if not 0 < h <= min(mid, 1 - mid) + 1e-12:
            raise ValueError(f"half-width {h} does not fit around {mid} in [0, 1]")
        rows = detection_summary(
            traces, dataclasses.replace(det, band=[max(0.0, mid - h), min(1.0, mid + h)]), dt, omega, t_fault, {}
        )
        out["half_width"].append(float(h))
        for name, r in rows.items():
            if name == "healthy":
                out["false_alarm"].setdefault(name, []).append(r["early"] / r["runs"])
            else:
                out["detection"].setdefault(name, []).append(r["detected"] / r["runs"])
    return out
