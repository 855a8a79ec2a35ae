"""The FourierEncoder (eq3.13) on the paper's reference known only as samples: F_encoder.png and the settle times.

    python tools/encoder_quality.py --out encoder_quality   # 100 Hz samples: clean, 1 mrad noise, 5 % drift

Each run samples the paper's reference as a recording would (metarl.envs.sampled_reference.recorded_like), encodes it
every 1 ms from omega0 = 0.9 x 2 pi, and compares C_xd(t) (phase-free: offsets and harmonic magnitudes) and omega(t)
with the reference's own. Prints, per run, when the error falls below 2 % for good.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from metarl.analysis.encoder_quality import amplitude_error, encode_samples, true_omega
from metarl.analysis.plotting import plot_encoder_quality
from metarl.envs.reference import ReferenceConfig
from metarl.envs.sampled_reference import recorded_like
from metarl.fourier import from_offset_cos_sin
from metarl.modules.fourier_encoder import FourierEncoderConfig

RUNS = {"clean": (0.0, 0.0), "noise 1 mrad": (1e-3, 0.0), "noise 1 mrad, drift 5 %": (1e-3, 0.05)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("encoder_quality"), help="folder of F_encoder.png")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of samples")
    parser.add_argument("--rate", type=float, default=100.0, help="sampling rate (Hz)")
    args = parser.parse_args()
    if not (args.duration > 2 and args.rate > 0):
        parser.error("--duration must be > 2 s and --rate > 0")
    ref = ReferenceConfig()
    designed = from_offset_cos_sin(ref.offset, ref.cos, ref.sin)
    cfg = FourierEncoderConfig(omega0=0.9 * 2 * math.pi)
    runs = {}
    for label, (noise, drift) in RUNS.items():
        out = encode_samples(recorded_like(ref, args.duration, args.rate, noise, drift), cfg, 1e-3)
        err = amplitude_error(out["coeffs"], designed)
        above = torch.nonzero(err > 0.02)
        settle = (
            float(out["t"][above[-1, 0] + 1])
            if len(above) and above[-1, 0] + 1 < len(err)
            else (0.0 if not len(above) else math.inf)
        )
        runs[label] = {
            "t": out["t"].numpy(),
            "error": err.numpy(),
            "omega": out["omega"].numpy(),
            "omega_true": true_omega(out["t"], ref.omega, drift, args.duration).numpy(),
        }
        print(
            f"{label}: error < 2 % from {settle:.2f} s; at the end {float(err[-1]):.4f}; omega "
            f"{float(out['omega'][-1]):.4f} rad/s "
            f"against {float(runs[label]['omega_true'][-1]):.4f}"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    plot_encoder_quality(runs, args.out / "F_encoder.png")
    print(f"wrote {args.out / 'F_encoder.png'}")


if __name__ == "__main__":
    main()
