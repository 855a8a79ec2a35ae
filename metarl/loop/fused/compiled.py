"""The compiled form of each accelerated law, as a drop-in for its torch module (``engine="compiled"``).

The torch modules of :mod:`metarl.modules` are the reference and have one form each. Here each law
the compiled engines accelerate gets its numba form, built from the torch module's
``kernel_constants()`` record and keeping the module for what stays in torch (the replay's
bookkeeping, the generator's refreshes):

========================================  ===========================================================
torch module (metarl.modules)             compiled form (here)
========================================  ===========================================================
``CGAN.generate_with_jacobian``           :class:`CompiledCGAN` (law: :mod:`.generator_kernel`)
``meta_rl.LatentFromAdaptor``             :class:`CompiledLatent` (:func:`.law_kernels.latent_step`)
``meta_rl.CriticUpdate``                  :class:`CompiledCritic` (:func:`.law_kernels.critic_step`)
``meta_rl.AdaptorUpdate``                 :class:`CompiledAdaptor` (:func:`.law_kernels.adaptor_step`)
``cgan_policy.AdaptiveCGANPolicy``        :class:`CompiledAdaptiveCGANPolicy` (:func:`.law_kernels.held_generator_output`)
``ekf.EKFIdentifier``                     :class:`CompiledEKF` (:func:`.ekf_kernel.ekf_steps`; a plant with a ``compiled_accel``)
========================================  ===========================================================

A compiled law loops over the plants: for a few plants it saves the dispatch of each of a law's tens
of small tensor operations, for many torch's vectorised kernels win (BENCHMARKS.md).
:func:`compile_laws` swaps them into a built chain; ``engine="auto"`` does so below
:data:`COMPILED_BELOW` plants where the whole loop is not fused (:func:`metarl.loop.fused.resolve_engine`).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from metarl.envs.compiled_step import friction_constants
from metarl.loop.fused.ekf_kernel import ekf_steps, ekf_steps_analytic, ekf_steps_analytic_threads
from metarl.loop.fused.generator_kernel import generator_with_tangents, pack_generator
from metarl.loop.fused.law_kernels import adaptor_step, critic_step, held_generator_output, latent_step
from metarl.modules.cgan import CGAN
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.ekf import EKFIdentifier
from metarl.modules.meta_rl import AdaptorUpdate, CriticUpdate, LatentFromAdaptor
from metarl.modules.td import as_numpy
from metarl.loop.rollout import SMALL_BATCH

COMPILED_BELOW = 128  # engine="auto": the module chain's laws compiled below this many plants (measured crossover, BENCHMARKS.md)
GENERATOR_BELOW = 32  # CompiledCGAN: the compiled generator below this many plants, torch's GEMMs from it on
COMPILED_Z_LAWS = ("eq4.14", "gradient")  # the latent laws law_kernels.latent_plant implements (a new law runs its torch module)


def ekf_chunks(batch: int) -> int:
    """Threads of the analytic EKF kernel: torch's share of the cores (the rollout runs fewer than SMALL_BATCH
    plants on one thread; a worker of a study gets its share) for a batch of at least SMALL_BATCH plants."""
    return max(1, min(torch.get_num_threads(), numba.get_num_threads())) if batch >= SMALL_BATCH else 1


def has_analytic_jacobian(plant) -> bool:
    """Whether ``plant`` gives the compiled EKF its Jacobian analytically (docs/adding_a_plant.md)."""
    return plant.compiled_accel_jacobian is not None and plant.compiled_kernel_params_jacobian is not None


class CompiledEKF(nn.Module):
    """:class:`~metarl.modules.ekf.EKFIdentifier` compiled: its start (the prior at a plant's first step) and
    the plant constants (the plant's torch ``kernel_params``, one batched call) in torch, the prediction,
    propagation and correction per plant in :func:`.ekf_kernel.ekf_steps_analytic` where the plant has an
    analytic Jacobian (and ``analytic``), else by forward differences as the torch module in :func:`.ekf_kernel.ekf_steps`."""

    def __init__(self, ekf: EKFIdentifier, analytic: bool = True):
        super().__init__()
        if ekf.plant.compiled_accel is None:
            raise ValueError(f"plant {ekf.plant.name!r} has no compiled_accel: its EKF runs the torch module")
        self.ekf = ekf
        self.friction = friction_constants(ekf.plant.friction_cfg)
        self.Q = np.ascontiguousarray(ekf.Q.numpy())
        self.analytic = analytic and has_analytic_jacobian(ekf.plant)
        self.nominal = np.ascontiguousarray(ekf.nominal.numpy())
        self.idx = np.ascontiguousarray(ekf.idx.numpy().astype(np.int64))

    def forward(self, y, is_init, mean, cov, u_prev):
        ekf, n, P, plant = self.ekf, self.ekf.n, self.ekf.P, self.ekf.plant
        mean, cov, u_prev, predict = ekf.start(y, is_init, mean, cov, u_prev)
        B, S = mean.shape
        go = torch.ones(B, dtype=torch.bool) if predict is None else predict.reshape(B)
        new_mean, new_cov = np.empty((B, S)), np.empty((B, S, S))
        c = ekf.cfg
        arrays = [np.ascontiguousarray(as_numpy(x)) for x in (y, go, mean, cov, u_prev)]
        limits = (float(c.meas_std**2), float(c.fading), float(c.theta_min), float(c.theta_max), self.friction, plant.compiled_accel)
        osc = c.disturbance == "oscillator"
        if self.analytic:  # F from the plant's analytic Jacobian: one model evaluation per plant
            theta = ekf.params(mean[:, 2 * n : 2 * n + P], ekf.nominal)
            args = (*arrays, plant.kernel_params(theta), np.ascontiguousarray(theta.numpy()), self.nominal, self.idx, n, P, osc, float(ekf.dt), self.Q, *limits,
                    plant.compiled_accel_jacobian, plant.compiled_kernel_params_jacobian)
            chunks = ekf_chunks(B)
            if chunks > 1:
                ekf_steps_analytic_threads(*args, chunks, new_mean, new_cov)
            else:
                ekf_steps_analytic(*args, new_mean, new_cov)
        else:  # forward differences, as the torch module
            h = 1e-6 * (1.0 + mean.abs())  # the torch module's forward-difference steps
            ratios = mean[:, 2 * n : 2 * n + P].unsqueeze(1).repeat(1, 1 + P, 1)
            ratios[:, 1:] += torch.diag_embed(h[:, 2 * n : 2 * n + P])
            pp = plant.kernel_params(ekf.params(ratios.reshape(-1, P), ekf.nominal.repeat_interleave(1 + P, 0))).reshape(B, 1 + P, -1)
            ekf_steps(*arrays, np.ascontiguousarray(h.numpy()), pp, n, P, osc, float(ekf.dt), self.Q, *limits, new_mean, new_cov)
        new_mean, new_cov = torch.from_numpy(new_mean), torch.from_numpy(new_cov)
        return ekf.params(new_mean[:, 2 * n : 2 * n + P], ekf.nominal), new_mean, new_cov


def _tensors(*arrays):
    return tuple(torch.from_numpy(a) for a in arrays)


class CompiledCGAN(CGAN):
    """The CGAN whose :meth:`generate_with_jacobian` runs the compiled forward-mode pass for a batch
    of fewer than :data:`GENERATOR_BELOW` plants without autograd (equal to the torch pass to float32
    rounding, tested); otherwise, and for everything else, it is the CGAN."""

    @classmethod
    def of(cls, cgan: CGAN) -> "CompiledCGAN":
        """A copy of ``cgan`` (same sizes, weights and standardisation) in eval mode."""
        compiled = cls(cgan.cfg, cgan.n_dof, cgan.n_x, cgan.n_u)
        compiled.load_state_dict(cgan.state_dict())
        object.__setattr__(compiled, "_packed", (None, None))
        return compiled.eval()

    @property
    def packed(self):
        """The generator packed for its kernel (a copy, made again when a weight or the standardisation changed in place)."""
        tensors = [*self.generator.parameters(), self.target_std, self.target_mean]
        version = tuple(t._version for t in tensors)
        if self._packed[0] != version:
            object.__setattr__(self, "_packed", (version, pack_generator(self.kernel_constants())))
        return self._packed[1]

    def generate_with_jacobian(self, z, x_coeffs, omega):
        h = self.generator_input(z, x_coeffs, omega)
        if h.ndim != 2 or h.shape[0] >= GENERATOR_BELOW or torch.is_grad_enabled():
            return super().generate_with_jacobian(z, x_coeffs, omega)
        lz, shape = self.cfg.latent_dim, (self.n_dof, 2 * self.n_u + 1)
        out, jac = generator_with_tangents(h.numpy(), lz, self.packed)
        return torch.from_numpy(out).view(-1, *shape), torch.from_numpy(jac).view(-1, *shape, lz)


class CompiledLatent(nn.Module):
    """:class:`~metarl.modules.meta_rl.LatentFromAdaptor` compiled (z_init per plant, a law of COMPILED_Z_LAWS;
    otherwise its torch module)."""

    def __init__(self, law: LatentFromAdaptor):
        super().__init__()
        self.law, self.k = law, law.kernel_constants()
        self.kernel_has_law = law.law in COMPILED_Z_LAWS

    def forward(self, e, is_init, w, integral, e0):
        if self.k.z_init.shape[0] != e.shape[0] or not self.kernel_has_law:  # the torch law: it broadcasts one z_init
            return self.law(e, is_init, w, integral, e0)
        return _tensors(*latent_step(self.k.z_init, *(as_numpy(x) for x in (e, is_init, w, integral, e0)), self.k.eq414, self.k.bound))


class CompiledCritic(nn.Module):
    """:class:`~metarl.modules.meta_rl.CriticUpdate` with its step (features, reward, TD, eq4.10) compiled;
    the replay's bookkeeping is the module's."""

    def __init__(self, law: CriticUpdate):
        super().__init__()
        self.law, self.k = law, law.kernel_constants()

    def forward(self, t, x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M, lam, count):
        k = self.k
        outs = critic_step(*(as_numpy(x_) for x_ in (x, x_dot, x_d, x_d_dot, u, is_init, v, a_prev, b, M)), k.gamma_T, k.q, k.r, k.gamma, k.eta_v,
                           float(self.law.dt))
        value, reward, delta, a, next_v = _tensors(*outs)
        b, M, lam, count = self.law.record(t, a, reward, is_init, a_prev, b, M, lam, count)
        return value, reward, delta, a, next_v, a, b, M, lam, count


class CompiledAdaptor(nn.Module):
    """:class:`~metarl.modules.meta_rl.AdaptorUpdate` compiled."""

    def __init__(self, law: AdaptorUpdate):
        super().__init__()
        self.law, self.k = law, law.kernel_constants()

    def forward(self, a, v, du_dz, e, w, integral):
        return _tensors(*adaptor_step(*(as_numpy(x) for x in (a, v, du_dz, e, w, integral)), self.k.columns, self.k.eta_w, float(self.law.dt)))


class CompiledAdaptiveCGANPolicy(nn.Module):
    """:class:`~metarl.modules.cgan_policy.AdaptiveCGANPolicy` with its held output compiled; the
    refreshes are the module's (with its CGAN, compiled by :func:`compile_laws`)."""

    def __init__(self, law: AdaptiveCGANPolicy):
        super().__init__()
        self.law = law

    def forward(self, t, x_coeffs, omega, z, is_init, c_hold, j_hold, z_hold):
        c_hold, j_hold, z_hold = self.law.refresh(t, x_coeffs, omega, z, is_init, c_hold, j_hold, z_hold)
        C, u, du_dz = _tensors(*held_generator_output(*(as_numpy(x) for x in (t, omega, c_hold, j_hold, z, z_hold)), self.law.cgan.n_u))
        return C, u, du_dz, c_hold, j_hold, z_hold


def _compiled_ekf(ekf: EKFIdentifier) -> nn.Module:
    return CompiledEKF(ekf) if ekf.plant.compiled_accel is not None else ekf  # a plant without a compiled step: its torch EKF


def _ekf_below(ekf: EKFIdentifier) -> float:
    # the analytic Jacobian's kernel beats the batched torch module at every size measured (B = 1 ... 1024, BENCHMARKS.md)
    return float("inf") if has_analytic_jacobian(ekf.plant) else COMPILED_BELOW


COMPILED_FORMS = {LatentFromAdaptor: CompiledLatent, CriticUpdate: CompiledCritic, AdaptorUpdate: CompiledAdaptor,
                  AdaptiveCGANPolicy: CompiledAdaptiveCGANPolicy, EKFIdentifier: _compiled_ekf}
"""torch module -> its compiled form."""
COMPILED_BELOW_FOR = {EKFIdentifier: _ekf_below}
"""engine="auto": the batch size from which a law runs its torch module, where it is not COMPILED_BELOW."""


def compiled_below(module: nn.Module) -> float:
    """engine="auto" swaps ``module`` for its compiled form for batches smaller than this (the one place of the rule)."""
    rule = COMPILED_BELOW_FOR.get(type(module))
    return COMPILED_BELOW if rule is None else rule(module)


def _chain_modules(policy: TensorDictSequential) -> list[TensorDictModule]:
    return [m for m in policy.modules() if isinstance(m, TensorDictModule) and not isinstance(m, TensorDictSequential)]


def compile_generator(policy: TensorDictSequential) -> TensorDictSequential:
    """``policy`` with every CGAN a module holds (attribute ``cgan``) replaced by its :class:`CompiledCGAN`,
    in place (one copy per CGAN). Returns ``policy``."""
    compiled: dict[int, CompiledCGAN] = {}
    for td_module in _chain_modules(policy):
        for law in td_module.module.modules():
            cgan = getattr(law, "cgan", None)
            if isinstance(cgan, CGAN) and not isinstance(cgan, CompiledCGAN):
                law.cgan = compiled.setdefault(id(cgan), CompiledCGAN.of(cgan))
    return policy


def compile_laws(policy: TensorDictSequential, batch: int | None = None) -> TensorDictSequential:
    """``policy`` with its generator compiled (:func:`compile_generator`) and each law that has a compiled
    form (COMPILED_FORMS) swapped for it, in place; the same keys and state. With ``batch`` (engine="auto"),
    only the laws whose compiled form wins at that many plants (:func:`compiled_below`). Returns ``policy``."""
    if batch is None or batch < GENERATOR_BELOW:
        compile_generator(policy)
    for td_module in _chain_modules(policy):
        form = COMPILED_FORMS.get(type(td_module.module))
        if form is not None and (batch is None or batch < compiled_below(td_module.module)):
            td_module.module = form(td_module.module)
    return policy
