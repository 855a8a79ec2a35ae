"""The CGAN losses (Goodfellow et al. 2014; Mirza & Osindero 2014) as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from metarl.modules.cgan import CGAN


class CGANLoss(LossModule):
    """Discriminator and (non-saturating) generator losses of a conditional GAN.

    .. math::
        L_D = -\\tfrac12 [\\log D(C | y) + \\log(1 - D(Gen(z | y) | y))],\\qquad
        L_G = -\\log D(Gen(z | y) | y),\\qquad z \\sim N(0, I)

    with y = (C_xd, omega). At the optimum of the game D = 1/2 everywhere, so both losses
    approach log 2 (the paper's Fig. F_CGAN (b)). With ``r1_gamma`` > 0 the discriminator loss
    adds the R1 penalty (gamma / 2) E |d logit / d C|^2 on real samples (Mescheder et al. 2018),
    which steadies the game near its equilibrium. ``loss_discriminator`` carries no gradient to
    the generator (fake samples are detached) and ``loss_generator`` is to be stepped with the
    generator's optimiser only. ``forward`` returns both plus detached diagnostics: the mean D
    on real and on generated samples.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the batch: C_xd, omega and the real C_uss."""

        x_coeffs: NestedKey = "x_coeffs"
        omega: NestedKey = "omega"
        u_coeffs: NestedKey = "u_coeffs"

    default_keys = _AcceptedKeys

    def __init__(self, cgan: CGAN, generator: torch.Generator | None = None, r1_gamma: float = 0.0):
        super().__init__()
        if not r1_gamma >= 0:
            raise ValueError(f"r1_gamma must be >= 0, got {r1_gamma}")
        self.cgan = cgan
        self.rng = generator
        self.r1_gamma = r1_gamma

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        x, w, real = tensordict.get(k.x_coeffs), tensordict.get(k.omega), tensordict.get(k.u_coeffs)
        n = real.shape[0]
        z = torch.randn(n, self.cgan.cfg.latent_dim, generator=self.rng)
        fake_n = self.cgan.generate_normalized(z, x, w)
        real_n = self.cgan.normalize_target(real)
        if self.r1_gamma > 0:
            real_n = real_n.detach().requires_grad_(True)
        logit_real = self.cgan.logit_normalized(real_n, x, w)
        logit_fake_d = self.cgan.logit_normalized(fake_n.detach(), x, w)
        loss_d = 0.5 * (F.binary_cross_entropy_with_logits(logit_real, torch.ones_like(logit_real))
                        + F.binary_cross_entropy_with_logits(logit_fake_d, torch.zeros_like(logit_fake_d)))
        if self.r1_gamma > 0:
            (grad,) = torch.autograd.grad(logit_real.sum(), real_n, create_graph=True)
            loss_d = loss_d + 0.5 * self.r1_gamma * grad.pow(2).sum(-1).mean()
        logit_fake_g = self.cgan.logit_normalized(fake_n, x, w)
        loss_g = F.binary_cross_entropy_with_logits(logit_fake_g, torch.ones_like(logit_fake_g))
        return TensorDict(
            {
                "loss_discriminator": loss_d,
                "loss_generator": loss_g,
                "d_real": torch.sigmoid(logit_real).mean().detach(),
                "d_fake": torch.sigmoid(logit_fake_d).mean().detach(),
            },
            batch_size=[],
        )
