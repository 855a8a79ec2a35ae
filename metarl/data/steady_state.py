"""Data sets D1 (x_d(t) -> u_ss(t)) and D2 (C_xd, omega -> C_uss) of the CGAN (eq3.13, eq3.15).

Source (a) of the paper, physics-based inverse dynamics: for sampled plants (every uncertain
parameter within +-p % of nominal, and a friction law drawn per sample) and sampled periodic
references x_d = C_xd Phi_omega(t) (random TFS coefficients within ranges, omega within a
range; a share of the samples on the paper's default trajectory), u_ss(t) = inverse dynamics
along x_d (eq3.8) over one period. D2 encodes both signals as TFS coefficients.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from metarl.envs import FrictionConfig, ReferenceConfig, make_plant
from metarl.envs.friction import FRICTION_LAWS
from metarl.envs.reference import TFSReference
from metarl.fourier import from_offset_cos_sin, pad_harmonics, tfs_eval, tfs_fit_period  # noqa: F401 (pad_harmonics: imported from here too)


@dataclass
class TrajectoryRanges:
    """Ranges of the random references: x_d,i = offset_i + sum_k a_ik cos(k w t) + b_ik sin(k w t)."""

    n_harmonics: int = 1
    """harmonics n_x of the random references"""
    offset_low: list[float] = field(default_factory=lambda: [0.4, -0.4])
    """lowest offset per joint (rad)"""
    offset_high: list[float] = field(default_factory=lambda: [1.2, 0.4])
    """highest offset per joint (rad)"""
    amplitude: list[float] = field(default_factory=lambda: [0.4, 1.2])
    """largest |a_i1|, |b_i1| per joint (rad); harmonic k is drawn within amplitude / k"""
    omega_low: float = 0.8 * 2 * math.pi
    """lowest fundamental frequency (rad/s)"""
    omega_high: float = 1.2 * 2 * math.pi
    """highest fundamental frequency (rad/s)"""
    default_fraction: float = 0.25
    """share of the samples on the default trajectory (the paper's task)"""
    perturbed_fraction: float = 0.0
    """share of the samples around the default trajectory (the labels a closed loop realizes near it): its offsets and
    first harmonics each moved uniformly within +-perturbation x the random references' range (amplitude / k), on its
    omega"""
    perturbation: float = 0.5
    """half-width of those moves, as a fraction of the random references' range of each coefficient"""
    higher_harmonics: float = 1.0
    """harmonics k >= 2 of the random and the perturbed references drawn within higher_harmonics x amplitude / k"""

    def __post_init__(self):
        if self.n_harmonics < 1:
            raise ValueError(f"n_harmonics must be >= 1, got {self.n_harmonics}")
        lists = {"offset_low": self.offset_low, "offset_high": self.offset_high, "amplitude": self.amplitude}
        if len({len(v) for v in lists.values()}) != 1 or not self.amplitude:
            raise ValueError(
                "trajectories.offset_low, offset_high and amplitude need one entry per joint each, got "
                + ", ".join(f"{k} {len(v)}" for k, v in lists.items())
            )
        for name, values in lists.items():
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{name} must be finite, got {values}")
        if any(lo > hi for lo, hi in zip(self.offset_low, self.offset_high)) or any(a < 0 for a in self.amplitude):
            raise ValueError(
                f"trajectories need offset_low <= offset_high and amplitude >= 0, got {self.offset_low}, "
                f"{self.offset_high}, {self.amplitude}"
            )
        if not (0 < self.omega_low <= self.omega_high and math.isfinite(self.omega_high)):
            raise ValueError(
                f"trajectories need 0 < omega_low <= omega_high (finite), got {self.omega_low}, {self.omega_high}"
            )
        if not (
            0 <= self.default_fraction
            and 0 <= self.perturbed_fraction
            and self.default_fraction + self.perturbed_fraction <= 1
        ):
            raise ValueError(
                f"default_fraction and perturbed_fraction must be >= 0 with a sum <= 1, got {self.default_fraction}, "
                f"{self.perturbed_fraction}"
            )
        for name in ("perturbation", "higher_harmonics"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")


@dataclass
class SteadyStateDataConfig:
    """D1 from inverse dynamics, and its TFS encoding D2."""

    plant: str = "manipulator2dof"
    """registered plant name or module:Class"""
    n_samples: int = 20000
    """number of (plant, trajectory) samples"""
    samples_per_period: int = 64
    """samples of u_ss over one period (must resolve n_u harmonics)"""
    n_u: int = 5
    """harmonics n_u of C_uss"""
    uncertainty_pct: float = 50.0
    """every uncertain parameter uniform within +-p % of nominal"""
    params: dict[str, float] = field(default_factory=dict)
    """overrides of the nominal parameters"""
    friction_laws: list[str] = field(default_factory=lambda: ["coulomb_viscous", "tanh"])
    """friction laws, one drawn uniformly per sample (a non-parametric uncertainty)"""
    tanh_eps: float = 0.05
    """velocity scale of the tanh law (rad/s)"""
    trajectories: TrajectoryRanges = field(default_factory=TrajectoryRanges)
    """ranges of the random references"""
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    """the default trajectory (the paper's x_d)"""
    seed: int = 0
    """seed of every draw"""

    def __post_init__(self):
        check_sampling(self.n_samples, self.n_u, self.samples_per_period, self.trajectories)
        bad = [law for law in self.friction_laws if law not in FRICTION_LAWS]
        if bad or not self.friction_laws:
            raise ValueError(f"unknown friction laws {bad}; choose from {FRICTION_LAWS}")
        if len(set(self.friction_laws)) != len(self.friction_laws):
            raise ValueError(f"friction_laws must not repeat, got {self.friction_laws}")


def check_sampling(n_samples: int, n_u: int, samples_per_period: int, trajectories: TrajectoryRanges) -> None:
    """The checks every steady-state data config shares: the sample count, the resolution of n_u
    harmonics, the references' frequency range and default share."""
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if n_u < 0:
        raise ValueError(f"n_u must be >= 0, got {n_u}")
    if 2 * n_u >= samples_per_period:
        raise ValueError(f"samples_per_period = {samples_per_period} cannot resolve n_u = {n_u} harmonics")
    trajectories.__post_init__()  # a config changed after it was made


def default_coefficients(cfg: SteadyStateDataConfig, n_dof: int) -> tuple[torch.Tensor, float]:
    """C_xd (n, 2 n_x + 1) and omega of the default trajectory, padded to n_x harmonics."""
    C = from_offset_cos_sin(cfg.reference.offset, cfg.reference.cos, cfg.reference.sin)
    if C.shape[0] != n_dof:
        raise ValueError(f"the default reference has {C.shape[0]} joints, the plant has {n_dof}")
    return pad_harmonics(C, cfg.trajectories.n_harmonics), float(cfg.reference.omega)


def sample_references(
    cfg: SteadyStateDataConfig, n: int, n_dof: int, g: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """(C_xd (n, n_dof, 2 n_x + 1), omega (n,)): random references, a share on the default one."""
    r = cfg.trajectories
    nx = r.n_harmonics
    if not (len(r.offset_low) == len(r.offset_high) == len(r.amplitude) == n_dof):
        raise ValueError(f"trajectory ranges need {n_dof} entries per joint")
    lo = torch.tensor(r.offset_low, dtype=torch.float64)
    hi = torch.tensor(r.offset_high, dtype=torch.float64)
    amp = torch.tensor(r.amplitude, dtype=torch.float64)
    rand = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    C = torch.zeros(n, n_dof, 2 * nx + 1, dtype=torch.float64)
    C[..., 0] = 2 * (lo + (hi - lo) * rand(n, n_dof))
    k = torch.arange(1, nx + 1, dtype=torch.float64)
    kk = torch.cat([k, k])
    scale = torch.where(
        kk > 1, r.higher_harmonics, 1.0
    )  # the random references' harmonics k >= 2 within higher_harmonics x amplitude / k
    C[..., 1:] = (2 * rand(n, n_dof, 2 * nx) - 1) * (amp[:, None] / kk) * scale
    omega = r.omega_low + (r.omega_high - r.omega_low) * rand(n)
    n_default = int(round(r.default_fraction * n))
    n_perturbed = int(round(r.perturbed_fraction * n))
    if n_default or n_perturbed:
        C_def, w_def = default_coefficients(cfg, n_dof)
        C[:n_default] = C_def
        omega[: n_default + n_perturbed] = w_def
    if n_perturbed:  # around the default: offsets and coefficients moved within +-perturbation x their random range
        half = (
            torch.cat([2 * amp[:, None], (amp[:, None] / kk) * scale], -1) * r.perturbation
        )  # (n_dof, 2 n_x + 1); the offset's C_0 = 2 offset
        C[n_default : n_default + n_perturbed] = C_def + (2 * rand(n_perturbed, n_dof, 2 * nx + 1) - 1) * half
    return C, omega


def steady_state_control(
    plant, params: torch.Tensor, C_xd: torch.Tensor, omega: torch.Tensor, n_points: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """u_ss of eq3.8 along x_d over one period: times (N, S) and controls (N, S, n_dof)."""
    t = torch.arange(n_points, dtype=torch.float64) / n_points * (2 * math.pi / omega[:, None])  # (N, S)
    N, S = t.shape
    Cr = C_xd[:, None].expand(N, S, *C_xd.shape[1:])
    wr = omega[:, None].expand(N, S)
    x, xd, xdd = (tfs_eval(Cr, t, wr, order) for order in range(3))
    p = plant.prepare(params[:, None].expand(N, S, -1))
    return t, plant.inverse_dynamics(x, xd, xdd, p)


def check_data_plant(cfg: SteadyStateDataConfig) -> None:
    """The data's plant against the rest of ``cfg``, before any data are made: a known plant, known parameter
    names of valid values, and one reference range and default-reference row per joint."""

    plant = make_plant(cfg.plant)
    plant.validate_params(plant.nominal_params(1, **cfg.params))
    n, r = plant.n_dof, cfg.trajectories
    if len(r.offset_low) != n:
        raise ValueError(
            f"trajectories.offset_low, offset_high and amplitude need {n} entries (the plant's joints), got "
            f"{len(r.offset_low)}"
        )
    TFSReference(cfg.reference, n)  # the default reference's rows and values


def make_steady_state_data(cfg: SteadyStateDataConfig) -> TensorDict:
    """D1 and D2 in one TensorDict of batch (N,):

    params (N, P); friction_law (N,) index into cfg.friction_laws; omega (N,);
    x_coeffs (N, n, 2 n_x + 1) = C_xd; u (N, S, n) = u_ss over one period at t_j = j T / S;
    u_coeffs (N, n, 2 n_u + 1) = C_uss (eq3.15, by the FFT of the period).
    """
    g = torch.Generator().manual_seed(cfg.seed)
    base = make_plant(cfg.plant)
    nominal = base.nominal_params(1, **cfg.params)[0]
    params = base.sample_params(cfg.n_samples, nominal, base.uncertain, cfg.uncertainty_pct, g)
    C_xd, omega = sample_references(cfg, cfg.n_samples, base.n_dof, g)
    law = torch.randint(len(cfg.friction_laws), (cfg.n_samples,), generator=g)
    u = torch.empty(cfg.n_samples, cfg.samples_per_period, base.n_dof, dtype=torch.float64)
    for i, name in enumerate(cfg.friction_laws):
        idx = (law == i).nonzero().flatten()
        if idx.numel():
            plant = make_plant(cfg.plant, FrictionConfig(law=name, eps=cfg.tanh_eps))
            u[idx] = steady_state_control(plant, params[idx], C_xd[idx], omega[idx], cfg.samples_per_period)[1]
    u_coeffs = tfs_fit_period(u, cfg.n_u, t0=0.0, omega=omega[:, None, None])
    return TensorDict(
        {"params": params, "friction_law": law, "omega": omega, "x_coeffs": C_xd, "u": u, "u_coeffs": u_coeffs},
        batch_size=[cfg.n_samples],
    )


def dataset_hash(data: TensorDict) -> str:
    """SHA-256 of the tensors of a data set (keys sorted), to tie a checkpoint to its data."""
    h = hashlib.sha256()
    for key in sorted(data.keys(True, True), key=str):
        h.update(str(key).encode())
        h.update(data.get(key).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]
