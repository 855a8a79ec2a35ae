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

    With ``reconstruction_weight`` > 0 (the CGAN needs an encoder E) the generator loss adds the
    cVAE-GAN term (Larsen et al. 2016; Zhu et al. 2017, BicycleGAN's cVAE-GAN):

    .. math::
        w_{rec} E|Gen(\mu + \sigma \epsilon | y) - C|^2 + w_{kl} KL(N(\mu, \sigma^2) || N(0, I)),
        \quad (\mu, \log\sigma^2) = E(C | y)

    in the standardised target space: every real sample must be reachable from some z near the
    prior, which makes the generator spread the family over all l_z latent directions (the
    adversarial term alone tends to use fewer). ``loss_generator`` then includes it, to be
    stepped with the generator's and the encoder's parameters.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the batch: C_xd, omega and the real C_uss."""

        x_coeffs: NestedKey = "x_coeffs"
        omega: NestedKey = "omega"
        u_coeffs: NestedKey = "u_coeffs"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        cgan: CGAN,
        generator: torch.Generator | None = None,
        r1_gamma: float = 0.0,
        reconstruction_weight: float = 0.0,
        kl_weight: float = 0.0,
    ):
        super().__init__()
        for name, v in (
            ("r1_gamma", r1_gamma),
            ("reconstruction_weight", reconstruction_weight),
            ("kl_weight", kl_weight),
        ):
            if not v >= 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        if reconstruction_weight > 0 and cgan.encoder is None:
            raise ValueError("reconstruction_weight > 0 needs a CGAN with an encoder (CGANConfig.encoder_layers >= 1)")
        self.cgan = cgan
        self.rng = generator
        self.r1_gamma = r1_gamma
        self.reconstruction_weight, self.kl_weight = reconstruction_weight, kl_weight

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
        loss_d = 0.5 * (
            F.binary_cross_entropy_with_logits(logit_real, torch.ones_like(logit_real))
            + F.binary_cross_entropy_with_logits(logit_fake_d, torch.zeros_like(logit_fake_d))
        )
        if self.r1_gamma > 0:
            (grad,) = torch.autograd.grad(logit_real.sum(), real_n, create_graph=True)
            loss_d = loss_d + 0.5 * self.r1_gamma * grad.pow(2).sum(-1).mean()
        logit_fake_g = self.cgan.logit_normalized(fake_n, x, w)
        loss_g = F.binary_cross_entropy_with_logits(logit_fake_g, torch.ones_like(logit_fake_g))
        out = {
            "loss_discriminator": loss_d,
            "loss_generator": loss_g,
            "d_real": torch.sigmoid(logit_real).mean().detach(),
            "d_fake": torch.sigmoid(logit_fake_d).mean().detach(),
        }
        if self.reconstruction_weight > 0:
            target = real_n.detach()
            mu, logvar = self.cgan.encode_normalized(target, x, w)
            eps = torch.randn(mu.shape, generator=self.rng)
            rec = self.cgan.generate_normalized(mu + (0.5 * logvar).exp() * eps, x, w)
            loss_rec = (rec - target).pow(2).sum(-1).mean()
            loss_kl = 0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).sum(-1).mean()
            out["loss_generator"] = loss_g + self.reconstruction_weight * loss_rec + self.kl_weight * loss_kl
            out["loss_adversarial"] = loss_g.detach()
            out["loss_reconstruction"], out["loss_kl"] = loss_rec.detach(), loss_kl.detach()
        return TensorDict(out, batch_size=[])
