"""The indirect approach's adaptor: psi_w(theta-hat, C_xd, omega) -> z (eq3.244), trained on D3.

D3 (eq3.25) pairs the plant parameters of every D1 sample with its label and target:
{(theta^i, C_xd^i, omega^i) -> C_uss^i}. The seed estimates theta^i with the EKF; we use each
sample's true parameters (what a converged EKF returns), optionally with a relative noise
(``theta_noise``) standing for the EKF's residual error. The adaptor (an MLP on the
standardised theta / theta_nominal and the CGAN's standardised label) is trained by Adam on the
P-weighted TFS loss of eq3.27 through the fixed generator (eq3.28).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from metarl import keys
from metarl.data.steady_state import pad_harmonics
from metarl.losses.tfs import TFSLoss
from metarl.modules.cgan import CGAN, _mlp
from metarl.modules.td import TensorModule
from metarl.io import BrokenArtefact, atomic_save, cached, file_hash, load_artefact, settings_hash

log = logging.getLogger(__name__)


@dataclass
class IndirectAdaptorConfig:
    """The indirect adaptor network and its training on D3."""

    hidden: int = 128
    """width of the hidden layers"""
    layers: int = 2
    """hidden layers"""
    steps: int = 3000
    """Adam steps"""
    batch_size: int = 512
    """samples per step"""
    lr: float = 1e-3
    """Adam learning rate"""
    theta_noise: float = 0.0
    """relative std of the noise added to theta in D3 (0 = the true parameters)"""
    seed: int = 0
    """seed of the initialisation and the batches"""

    def __post_init__(self):
        if self.hidden < 1 or self.layers < 1 or self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"indirect adaptor sizes must be >= 1, got {self}")
        if not (math.isfinite(self.lr) and self.lr > 0) or not self.theta_noise >= 0:
            raise ValueError(f"indirect adaptor needs lr > 0 and theta_noise >= 0, got {self}")


class LatentAdaptor(nn.Module):
    """z = psi_w(theta / theta_nominal, label) (eq3.244)."""

    def __init__(self, cgan: CGAN, nominal: torch.Tensor, uncertain_idx: list[int], cfg: IndirectAdaptorConfig):
        super().__init__()
        self.cgan = cgan
        for p in self.cgan.parameters():
            p.requires_grad_(False)
        self.cfg = cfg
        self.register_buffer("nominal", nominal.to(torch.float64).reshape(-1))
        self.register_buffer("idx", torch.tensor(uncertain_idx))
        self.net = _mlp(len(uncertain_idx) + cgan.label_dim, cgan.cfg.latent_dim, cfg.hidden, cfg.layers)

    def forward_latent(self, theta: torch.Tensor, x_coeffs: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        ratio = (theta[..., self.idx] / self.nominal[self.idx] - 1.0) / 0.3  # about unit scale for +-50 %
        return self.net(torch.cat([ratio.float(), self.cgan._label_n(x_coeffs, omega)], -1)).double()

    def forward(self, theta, x_coeffs, omega):
        if x_coeffs.shape[-1] != 2 * self.cgan.n_x + 1:
            x_coeffs = pad_harmonics(x_coeffs, self.cgan.n_x)
        with torch.no_grad():
            return self.forward_latent(theta, x_coeffs, omega.squeeze(-1))


def train_latent_adaptor(cgan: CGAN, data: TensorDict, nominal: torch.Tensor, uncertain_idx: list[int], cfg: IndirectAdaptorConfig,
                         progress: bool = True) -> tuple[LatentAdaptor, list[float]]:
    """Adam on the P-weighted TFS loss (eq3.27) of Gen(psi_w(theta) | C_xd, omega) against C_uss, generator fixed (eq3.28)."""
    torch.manual_seed(cfg.seed)
    adaptor = LatentAdaptor(cgan, nominal, uncertain_idx, cfg)
    g = torch.Generator().manual_seed(cfg.seed)
    theta = data["params"]
    if cfg.theta_noise > 0:
        theta = theta * (1 + cfg.theta_noise * torch.randn(theta.shape, generator=g, dtype=theta.dtype))
    loss_fn = TFSLoss(cgan.n_u)
    opt = torch.optim.Adam(adaptor.net.parameters(), lr=cfg.lr)
    n, history = theta.shape[0], []
    for _ in tqdm(range(cfg.steps), desc="indirect adaptor", disable=not progress, mininterval=1.0):
        i = torch.randint(n, (cfg.batch_size,), generator=g)
        z = adaptor.forward_latent(theta[i], data["x_coeffs"][i], data["omega"][i])
        C_hat = cgan.generate(z, data["x_coeffs"][i], data["omega"][i])
        loss = loss_fn(C_hat, data["u_coeffs"][i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    adaptor.eval()
    return adaptor, history


def ensure_latent_adaptor(cgan_path: str | Path, cgan: CGAN, data_cfg, plant, cfg: IndirectAdaptorConfig, progress: bool = True) -> LatentAdaptor:
    """The indirect adaptor for this CGAN and data, trained and cached beside the CGAN checkpoint
    (atomically; the file name carries a hash of the CGAN file, the data settings and ``cfg``)."""
    from metarl.data.steady_state import make_steady_state_data

    cgan_path = Path(cgan_path)
    path = cgan_path.with_name(f"{cgan_path.stem}_indirect_{settings_hash([file_hash(cgan_path), dataclasses.asdict(data_cfg), dataclasses.asdict(cfg)])}.pt")
    nominal = plant.nominal_params(1, **data_cfg.params)[0]
    idx = [plant.param_names.index(name) for name in plant.uncertain]

    def load(p: Path) -> LatentAdaptor:
        adaptor = LatentAdaptor(cgan, nominal, idx, cfg)
        try:
            adaptor.net.load_state_dict(load_artefact(p, "indirect adaptor", ("net",))["net"])
        except RuntimeError as err:  # another network's weights
            raise BrokenArtefact(f"{p} does not hold this indirect adaptor's weights ({err})") from err
        return adaptor.eval()

    def train() -> LatentAdaptor:
        adaptor, history = train_latent_adaptor(cgan, make_steady_state_data(data_cfg), nominal, idx, cfg, progress)
        atomic_save({"net": adaptor.net.state_dict(), "history": torch.tensor(history), "config": dataclasses.asdict(cfg)}, path)
        return adaptor

    return cached(path, load, train, "indirect adaptor")


def make_indirect_latent(adaptor: LatentAdaptor) -> TensorModule:
    """z = psi_w(theta-hat, C_xd, omega) each step, from the EKF's estimate."""
    return TensorModule(adaptor, in_keys=[keys.EKF_THETA, keys.REF_COEFFS, keys.REF_OMEGA], out_keys=[keys.LATENT_Z])
