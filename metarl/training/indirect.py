"""Training the indirect approach's adaptor psi_w on D3, cached beside its CGAN.

D3 (eq3.25) pairs the plant parameters of every D1 sample with its label and target:
{(theta^i, C_xd^i, omega^i) -> C_uss^i}. The seed estimates theta^i with the EKF; we use each
sample's true parameters (what a converged EKF returns), optionally with a relative noise
(``theta_noise``) standing for the EKF's residual error. The adaptor is trained by Adam on the
P-weighted TFS loss of eq3.27 through the fixed generator (eq3.28).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from metarl.data.steady_state import make_steady_state_data
from metarl.io import BrokenArtefact, atomic_save, cached, file_hash, load_artefact, settings_hash
from metarl.losses.tfs import TFSLoss
from metarl.modules.cgan import CGAN
from metarl.modules.indirect import IndirectAdaptorConfig, LatentAdaptor


def train_latent_adaptor(
    cgan: CGAN,
    data: TensorDict,
    nominal: torch.Tensor,
    uncertain_idx: list[int],
    cfg: IndirectAdaptorConfig,
    progress: bool = True,
) -> tuple[LatentAdaptor, list[float]]:
    """Adam on the P-weighted TFS loss (eq3.27) of Gen(psi_w(theta) | C_xd, omega) against C_uss, generator fixed
    (eq3.28)."""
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


def ensure_latent_adaptor(
    cgan_path: str | Path, cgan: CGAN, data_cfg, plant, cfg: IndirectAdaptorConfig, progress: bool = True
) -> LatentAdaptor:
    """The indirect adaptor for this CGAN and data, trained and cached beside the CGAN checkpoint
    (atomically; the file name carries a hash of the CGAN file, the data settings and ``cfg``)."""
    cgan_path = Path(cgan_path)
    key = settings_hash([file_hash(cgan_path), dataclasses.asdict(data_cfg), dataclasses.asdict(cfg)])
    path = cgan_path.with_name(f"{cgan_path.stem}_indirect_{key}.pt")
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
        atomic_save(
            {"net": adaptor.net.state_dict(), "history": torch.tensor(history), "config": dataclasses.asdict(cfg)}, path
        )
        return adaptor

    return cached(path, load, train, "indirect adaptor")
