"""The CGAN of the fused loops' refreshes: the compiled generator pass for a few plants, torch's for many.

:class:`CompiledCGAN` is a :class:`~metarl.modules.cgan.CGAN` whose :meth:`generate_with_jacobian` runs
:func:`metarl.loop.fused.generator_kernel.generator_with_tangents` for fewer than :data:`GENERATOR_BELOW`
plants (the torch pass's ~25 small operations are mostly dispatch there) and torch's GEMMs from there on
(and always for the affine-in-z generator, which has no compiled form).
"""

from __future__ import annotations

import torch

from metarl.loop.fused.generator_kernel import generator_with_tangents, pack_generator
from metarl.modules.cgan import CGAN

GENERATOR_BELOW = 32  # CompiledCGAN: the compiled generator below this many plants, torch's GEMMs from it on


class CompiledCGAN(CGAN):
    """The CGAN whose :meth:`generate_with_jacobian` runs the compiled forward-mode pass for a batch
    of fewer than :data:`GENERATOR_BELOW` plants without autograd (equal to the torch pass to float32
    rounding, tested); otherwise, and for everything else, it is the CGAN."""

    @classmethod
    def of(cls, cgan: CGAN) -> "CompiledCGAN":
        """A copy of ``cgan`` (same sizes, weights and standardisation) in eval mode."""
        compiled = cls(cgan.cfg, cgan.n_dof, cgan.n_x, cgan.n_u)
        compiled.load_state_dict(cgan.state_dict())
        object.__setattr__(compiled, "_packed", None)
        return compiled.eval()

    @property
    def packed(self):
        """The generator packed for its kernel: a copy of the weights and the standardisation, made at first use (a
        CompiledCGAN is a frozen copy; make another with :meth:`of` after training the CGAN further)."""
        if self._packed is None:
            object.__setattr__(self, "_packed", pack_generator(self.kernel_constants()))
        return self._packed

    def generate_with_jacobian(self, z, x_coeffs, omega):
        h = self.generator_input(z, x_coeffs, omega)
        if h.ndim != 2 or h.shape[0] >= GENERATOR_BELOW or torch.is_grad_enabled() or not self.compiles:
            return super().generate_with_jacobian(z, x_coeffs, omega)
        lz, shape = self.cfg.latent_dim, (self.n_dof, 2 * self.n_u + 1)
        out, jac = generator_with_tangents(h.numpy(), lz, self.packed)
        return torch.from_numpy(out).view(-1, *shape), torch.from_numpy(jac).view(-1, *shape, lz)
