"""The settings of the generator trained for adaptation (metarl.training.meta_generator), beside the latent law's."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

GENERATORS = (
    "cgan",
    "meta",
)  # the direct controller's generator: the CGAN's, or the CGAN's fine-tuned through the tracking law's closed loop


@dataclass
class MetaGeneratorConfig:
    """Fine-tuning the generator through the tracking law's closed loop (metarl.training.meta_generator)."""

    steps: int = 100
    """Adam steps, one batch of closed-loop rollouts each"""
    lr: float = 1e-4
    """Adam's learning rate on the generator's weights"""
    plants: int = 16
    """plants (each with its reference) per step"""
    horizon: float = 2.0
    """seconds of closed loop per rollout; the payload steps at half of it"""
    control_dt: float = 2e-3
    """the rollouts' control period (s): twice the runs' 1 ms, so that a step's back-propagation through its 1000
    periods fits the budget"""
    refresh_every: int = 5
    """control periods between the generator's refreshes in the rollouts (10 ms, as generator_refresh = 10 at 1 ms)"""
    load_frac_max: float = 0.5
    """the payload: m1 or m2 (drawn) times 1 + U(0, load_frac_max)"""
    rise_k: list[float] = field(default_factory=lambda: [20.0, 70.0])
    """RISE's k of the rollouts, cycled (Table 3's 20 and the well-posed scenarios' 70); the rest of RISE as Table 3"""
    cgan_weight: float = 1.0
    """weight of the CGAN's generator loss (adversarial + reconstruction, as its training weighted them), relative to
    its value at the start, against the tracking cost relative to the unchanged generator's"""
    cgan_batch: int = 256
    """D1 samples per step of the CGAN's losses"""
    validate_every: int = 10
    """steps between validations (and the first, before any step)"""
    validation_plants: int = 16
    """plants of the fixed validation draw"""
    seed: int = 1000
    """seed of the training and validation draws (not a benchmark population's)"""

    def __post_init__(self):
        for name in ("steps", "plants", "cgan_batch", "validate_every", "validation_plants", "refresh_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "horizon", "control_dt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("load_frac_max", "cgan_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not self.rise_k or not all(math.isfinite(k) and k > 0 for k in self.rise_k):
            raise ValueError(f"rise_k must hold RISE gains k > 0, got {list(self.rise_k)}")
