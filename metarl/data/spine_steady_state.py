"""D1/D2 of the spine's CGAN: the virtual-DoF torques of the steady state under sampled uncertainty.

The paper trains the spine's CGAN "by recording data of the musculoskeletal system in the
presence of different uncertainties". Here each sample is a spine (every body mass, with its
inertia, uniform within +-p % of MyoTorso's, as :class:`~metarl.envs.spine_env.SpineEnv` draws
them; an external load of random size at the torso's centre of mass on a share of the samples)
and a periodic reference x_d = C_xd Phi_omega(t) on the 3 virtual DoF. The recorded signal is
the steady-state control of the torque loop, u_ss(t): the virtual-DoF torque the muscles must
produce along x_d, tau = A a + b of :mod:`metarl.envs.spine`. MuJoCo's inverse dynamics gives it
without a controller (eq3.8 for the spine):

    u_ss(t) = J^T (qfrc_inverse(q, q_dot, q_ddot) - J_com^T F_load),   q = J x_d(t)  (and its rates),

with J the virtual DoF's coupling Jacobian: qfrc_inverse is MuJoCo's net generalised force
(actuators + applied), the constraint forces vanish on the coupled motion and J^T removes
the joints' equality forces; the muscles' passive forces are actuator forces, so they are part
of u_ss (CMC accounts for them through b). Peak-force and passive-force uncertainty change the
activations, not u_ss. A RISE + CMC closed loop on the same plant settles on the same torque
(tested). D2 is the TFS encoding (C_xd, omega) -> C_uss (eq3.15).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from metarl.data.steady_state import TrajectoryRanges, check_sampling, dataset_hash, sample_references
from metarl.envs.reference import ReferenceConfig, TFSReference
from metarl.envs.spine import SPINE_DOFS, SpineModelConfig, build_spine_model, virtual_jacobian
from metarl.envs.spine_env import fe_reference
from metarl.fourier import tfs_eval, tfs_fit_period
from metarl.io import BrokenArtefact, atomic_save, cached, load_artefact, settings_hash
from metarl.planning.tfs_planning import analytic_symmetric_plan

log = logging.getLogger(__name__)


def spine_trajectories() -> TrajectoryRanges:
    """References around the paper's flexion task: flex_extension offset -0.6 ... -0.1 rad, amplitude
    0.45 rad; lateral bending and axial rotation within +-0.1 rad, amplitude 0.1 rad; periods 1.2 ... 2 s."""
    return TrajectoryRanges(
        n_harmonics=1,
        offset_low=[-0.6, -0.1, -0.1],
        offset_high=[-0.1, 0.1, 0.1],
        amplitude=[0.45, 0.1, 0.1],
        omega_low=2 * math.pi / 2.0,
        omega_high=2 * math.pi / 1.2,
        default_fraction=0.25,
    )


def _fe_default() -> ReferenceConfig:

    return fe_reference()


@dataclass
class PointToPointRanges:
    """Point-to-point references (the P2P recipes' plans): from upright to a random final posture q_f
    and back every period, the obstacle-free minimum-velocity TFS plan (a cosine series, the
    closed form of metarl.planning.analytic_symmetric_plan) with each cosine coefficient jittered
    (plans around obstacles differ from it); a share of the samples hold a constant posture (P2PREG
    after reaching q_f)."""

    final_low: list[float] = field(default_factory=lambda: [-1.2, -0.25, -0.2])
    """lowest final posture per virtual DoF (rad; flexion is negative)"""
    final_high: list[float] = field(default_factory=lambda: [-0.2, 0.25, 0.2])
    """highest final posture per virtual DoF (rad)"""
    period_low: float = 4.0
    """shortest period (s)"""
    period_high: float = 12.0
    """longest period (s; P2PREG's plan has twice the reach time)"""
    n_harmonics: int = 3
    """harmonics n_x of the plans"""
    jitter: float = 0.03
    """each cosine coefficient moves by up to +-jitter (rad)"""
    static_fraction: float = 0.2
    """share of the samples holding a constant posture within [final_low, final_high]"""

    def __post_init__(self):
        if (
            len(self.final_low) != 3
            or len(self.final_high) != 3
            or any(a > b for a, b in zip(self.final_low, self.final_high))
        ):
            raise ValueError(
                f"point_to_point needs final_low <= final_high, 3 values each, got {self.final_low}, {self.final_high}"
            )
        if not (0 < self.period_low <= self.period_high and math.isfinite(self.period_high)) or self.n_harmonics < 1:
            raise ValueError(f"point_to_point needs 0 < period_low <= period_high and n_harmonics >= 1, got {self}")
        if not (self.jitter >= 0 and 0 <= self.static_fraction <= 1):
            raise ValueError(
                f"point_to_point needs jitter >= 0 and static_fraction in [0, 1], got {self.jitter}, "
                f"{self.static_fraction}"
            )


def sample_point_to_point(r: PointToPointRanges, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(C_xd (n, 3, 2 n_x + 1), omega (n,)) of random point-to-point plans and holds."""

    rand = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    lo, hi = torch.tensor(r.final_low, dtype=torch.float64), torch.tensor(r.final_high, dtype=torch.float64)
    qf = lo + (hi - lo) * rand(n, 3)
    nx = r.n_harmonics
    C = torch.stack(
        [torch.from_numpy(analytic_symmetric_plan(np.zeros(3), q.numpy(), nx)) for q in qf]
    )  # (n, 3, 2 nx + 1)
    C[..., 1 : nx + 1] += r.jitter * (2 * rand(n, 3, nx) - 1)
    static = rand(n) < r.static_fraction
    C[static] = 0.0
    C[static, :, 0] = 2 * qf[static]  # the TFS of a constant posture: its offset
    omega = 2 * math.pi / (r.period_low + (r.period_high - r.period_low) * rand(n))
    return C, omega


@dataclass
class SpineSteadyStateDataConfig:
    """Spine samples (uncertain masses, a load, a reference) and their steady-state virtual-DoF torques."""

    model: SpineModelConfig = field(default_factory=SpineModelConfig)
    """the MyoTorso build"""
    n_samples: int = 4000
    """number of (spine, load, reference) samples"""
    samples_per_period: int = 64
    """samples of u_ss over one period (must resolve n_u harmonics)"""
    n_u: int = 5
    """harmonics n_u of C_uss"""
    uncertainty_pct: float = 30.0
    """every body mass (and inertia) uniform within +-p % of MyoTorso's"""
    load_fraction: float = 0.5
    """share of the samples with an external load"""
    load_max: float = 150.0
    """a loaded sample's load is uniform in [0, load_max] N along load_direction"""
    load_direction: list[float] = field(default_factory=lambda: [0.0, 0.0, -1.0])
    """direction of the load (world frame; normalised), at the torso's centre of mass as in SpineEnv"""
    trajectories: TrajectoryRanges = field(default_factory=spine_trajectories)
    """ranges of the random references (3 virtual DoF); every one must stay inside MyoTorso's range of motion"""
    point_to_point: PointToPointRanges | None = None
    """if set, the references are random point-to-point plans (the P2P recipes) instead of ``trajectories``"""
    reference: ReferenceConfig = field(default_factory=_fe_default)
    """the default trajectory (the paper's flexion to 50 deg and back, 1.5 s)"""
    seed: int = 0
    """seed of every draw"""

    def __post_init__(self):
        check_sampling(self.n_samples, self.n_u, self.samples_per_period, self.trajectories)
        if not 0 <= self.uncertainty_pct < 100:
            raise ValueError(f"uncertainty_pct must be in [0, 100), got {self.uncertainty_pct}")
        if not 0 <= self.load_fraction <= 1 or not (math.isfinite(self.load_max) and self.load_max >= 0):
            raise ValueError(
                f"load_fraction in [0, 1] and a finite load_max >= 0 needed, got {self.load_fraction}, {self.load_max}"
            )
        d = self.load_direction
        if len(d) != 3 or not all(math.isfinite(x) for x in d) or math.hypot(*d) == 0:
            raise ValueError(f"load_direction needs 3 finite values, not all 0, got {d}")
        r = self.trajectories
        if not (len(r.offset_low) == len(r.offset_high) == len(r.amplitude) == 3):
            raise ValueError("the spine's trajectory ranges need 3 entries per list (the virtual DoF)")
        TFSReference(self.reference, 3)  # reference.offset, cos and sin: one row per virtual DoF


class SpineInverseDynamics:
    """u_ss along references for spines with scaled body masses and a load (one MjModel, edited per sample)."""

    def __init__(self, model_cfg: SpineModelConfig):
        self.model = build_spine_model(model_cfg)
        self.data = mujoco.MjData(self.model)
        self.J = virtual_jacobian(self.model)
        self.mass0, self.inertia0 = self.model.body_mass.copy(), self.model.body_inertia.copy()
        self.torso = int(self.model.body("torso").id)
        self.range = np.array([self.model.joint(n).range for n in SPINE_DOFS])  # (3, 2) rad

    def __call__(
        self, mass_factors: np.ndarray, load: np.ndarray, x: np.ndarray, x_dot: np.ndarray, x_ddot: np.ndarray
    ) -> np.ndarray:
        """Torques (S, 3) at the S states x, x_dot, x_ddot (S, 3) of one spine; ``mass_factors`` (nbody,), ``load``
        (3,) N."""
        m, d, J = self.model, self.data, self.J
        m.body_mass[:] = self.mass0 * mass_factors
        m.body_inertia[:] = self.inertia0 * mass_factors[:, None]
        mujoco.mj_setConst(m, d)  # as SpineEnv does after editing the masses
        jac = np.zeros((3, m.nv))
        out = np.empty((x.shape[0], 3))
        for s in range(x.shape[0]):
            d.qpos[:] = J @ x[s]
            d.qvel[:] = J @ x_dot[s]
            d.qacc[:] = J @ x_ddot[s]
            mujoco.mj_inverse(m, d)
            mujoco.mj_jacBodyCom(m, d, jac, None, self.torso)
            out[s] = J.T @ (d.qfrc_inverse - jac.T @ load)
        m.body_mass[:], m.body_inertia[:] = self.mass0, self.inertia0
        mujoco.mj_setConst(m, d)
        return out


def make_spine_steady_state_data(cfg: SpineSteadyStateDataConfig, progress: bool = False) -> TensorDict:
    """D1 and D2 in one TensorDict of batch (N,): params (N, nbody + 1) = the mass factors and the
    load's size (N); load (N, 3); omega (N,); x_coeffs (N, 3, 2 n_x + 1) = C_xd; u (N, S, 3) =
    u_ss over one period at t_j = j T / S; u_coeffs (N, 3, 2 n_u + 1) = C_uss.
    Raises ValueError, before any dynamics, if a sampled reference leaves the range of motion."""
    g = torch.Generator().manual_seed(cfg.seed)
    inv = SpineInverseDynamics(cfg.model)
    N, S = cfg.n_samples, cfg.samples_per_period
    C_xd, omega = (
        sample_references(cfg, N, 3, g)
        if cfg.point_to_point is None
        else sample_point_to_point(cfg.point_to_point, N, g)
    )
    t = torch.arange(S, dtype=torch.float64) / S * (2 * math.pi / omega[:, None])  # (N, S)
    Cr, wr = C_xd[:, None].expand(N, S, 3, C_xd.shape[-1]), omega[:, None].expand(N, S)
    x, xd, xdd = (tfs_eval(Cr, t, wr, order) for order in range(3))
    fine = torch.linspace(0, 1, 257, dtype=torch.float64)[None] * (2 * math.pi / omega[:, None])
    path = tfs_eval(C_xd[:, None].expand(N, 257, 3, C_xd.shape[-1]), fine, omega[:, None].expand(N, 257))
    lo, hi = torch.from_numpy(inv.range[:, 0]), torch.from_numpy(inv.range[:, 1])
    outside = ((path < lo) | (path > hi)).any(-1).any(-1)
    if bool(outside.any()):
        i = int(outside.nonzero()[0])
        raise ValueError(
            f"{int(outside.sum())} sampled references leave MyoTorso's range of motion "
            f"{np.rad2deg(inv.range).round(1).tolist()} deg "
            f"(e.g. sample {i}: {np.rad2deg(path[i].amin(0).numpy()).round(1).tolist()} ... "
            f"{np.rad2deg(path[i].amax(0).numpy()).round(1).tolist()} deg); "
            "narrow data.trajectories"
        )
    p = cfg.uncertainty_pct / 100
    nbody = inv.model.nbody
    mass = 1.0 + p * (2 * torch.rand(N, nbody, generator=g, dtype=torch.float64) - 1)
    loaded = torch.rand(N, generator=g, dtype=torch.float64) < cfg.load_fraction
    size = torch.where(
        loaded, cfg.load_max * torch.rand(N, generator=g, dtype=torch.float64), torch.zeros(N, dtype=torch.float64)
    )
    direction = torch.tensor(cfg.load_direction, dtype=torch.float64)
    load = size[:, None] * direction / direction.norm()
    u = torch.empty(N, S, 3, dtype=torch.float64)
    xs, xds, xdds, ms, ls = x.numpy(), xd.numpy(), xdd.numpy(), mass.numpy(), load.numpy()
    for i in tqdm(range(N), desc="spine u_ss", disable=not progress, mininterval=1.0):
        u[i] = torch.from_numpy(inv(ms[i], ls[i], xs[i], xds[i], xdds[i]))
    u_coeffs = tfs_fit_period(u, cfg.n_u, t0=0.0, omega=omega[:, None, None])
    return TensorDict(
        {
            "params": torch.cat([mass, size[:, None]], -1),
            "load": load,
            "omega": omega,
            "x_coeffs": C_xd,
            "u": u,
            "u_coeffs": u_coeffs,
        },
        batch_size=[N],
    )


def cached_spine_data(cfg: SpineSteadyStateDataConfig, cache_dir: str | Path, progress: bool = True) -> TensorDict:
    """The data set of ``cfg``, generated once and cached in ``cache_dir`` (atomic write; the
    file name carries a hash of every setting)."""
    path = Path(cache_dir) / f"spine_data_{settings_hash(dataclasses.asdict(cfg))}.pt"

    def load(p: Path) -> TensorDict:
        stored = load_artefact(p, "spine data set", ("data", "n", "hash"))
        data = TensorDict(stored["data"], batch_size=[stored["n"]])
        if dataset_hash(data) != stored["hash"]:
            raise BrokenArtefact(f"{p} does not match its hash")
        return data

    def generate() -> TensorDict:
        data = make_spine_steady_state_data(cfg, progress=progress)
        atomic_save({"data": data.to_dict(), "n": cfg.n_samples, "hash": dataset_hash(data)}, path)
        return data

    return cached(path, load, generate, "spine data set")
