"""Euler-Lagrange plants: the base class a new plant fills in.

A plant obeys  M(q) q_ddot + h(q, q_dot) + tau_f(q_dot) + d = u  (eq2.1 with g = M^-1),
with the mass matrix M, the bias forces h (Coriolis, centrifugal, gravity) and the joint
friction tau_f of :mod:`metarl.envs.friction`. A subclass declares its parameters and writes
``mass_matrix`` and ``bias_forces`` (batched torch, float64); ``mjcf`` is optional and enables
the MuJoCo backend. Parameters travel as a ``(B, P)`` tensor whose columns follow
``param_names``; ``prepare`` turns it into the dict ``p`` the model functions take (one
``(B,)`` tensor per parameter, plus whatever derived constants a plant adds by overriding
``prepare``, computed once per parameter change instead of once per step).

For the compiled closed loops (metarl.loop.fused) a plant may also provide ``compiled_accel``, a
numba function q_ddot = M(q)^-1 (tau - h(q, q_dot)) of one plant, beside the torch model, reading
its constants from one row of ``kernel_params`` (docs/adding_a_plant.md).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import types

from metarl.envs.friction import FrictionConfig, coulomb_term

ACCEL_SIGNATURE = types.void(*[types.float64[::1]] * 5)
"""The signature of a plant's ``compiled_accel``: ``(q, qd, tau, pp, qdd)``, five contiguous float64 vectors."""
ACCEL_JACOBIAN_SIGNATURE = types.void(*[types.float64[::1]] * 6)
"""The signature of a plant's ``compiled_accel_jacobian``: ``(q, qd, tau, pp, qdd, jac)``, six contiguous float64
vectors."""
KERNEL_PARAMS_JACOBIAN_SIGNATURE = types.void(*[types.float64[::1]] * 2)
"""The signature of a plant's ``compiled_kernel_params_jacobian``: ``(params, dpp)``, two contiguous float64 vectors."""
KERNEL_PARAMS_SIGNATURE = KERNEL_PARAMS_JACOBIAN_SIGNATURE
"""The signature of a plant's ``compiled_kernel_params``: ``(params, pp)``, two contiguous float64 vectors."""
REGRESSOR_SIGNATURE = ACCEL_JACOBIAN_SIGNATURE
"""The signature of a plant's ``compiled_regressor``: ``(q, qd, v, a, friction, Y)``, six contiguous float64 vectors."""
MOMENTUM_REGRESSOR_SIGNATURE = types.void(*[types.float64[::1]] * 3)
"""The signature of a plant's ``compiled_momentum_regressor``: ``(q, qd, Y)``."""
REMAINDER_REGRESSOR_SIGNATURE = types.void(*[types.float64[::1]] * 4)
"""The signature of a plant's ``compiled_remainder_regressor``: ``(q, qd, friction, Y)``."""


class EulerLagrangePlant:
    """Batched, differentiable analytic model of an n-DoF Euler-Lagrange plant."""

    name: str = ""
    n_dof: int = 0
    param_names: tuple[str, ...] = ()
    nominal: dict[str, float] = {}
    uncertain: tuple[str, ...] = ()  # parameters sampled within +-p % by default
    positive: tuple[str, ...] = ()  # parameters that must stay > 0 (masses, lengths, ...)
    compiled_accel = None
    """optional: a numba ``@cfunc(ACCEL_SIGNATURE, cache=True)`` function ``(q, qd, tau, pp, qdd)`` writing
    q_ddot = M(q)^-1 (tau - h(q, q_dot)) of one plant into ``qdd`` (n,), with tau = u - tau_f - d (the
    engine's) and ``pp`` its row of :meth:`kernel_params`. It lets the fused engine step this plant (a
    cfunc: one compiled engine serves every plant, and stays in numba's cache)."""
    compiled_accel_jacobian = None
    """optional, with ``compiled_kernel_params_jacobian``: a ``@cfunc(ACCEL_JACOBIAN_SIGNATURE, cache=True)`` function
    ``(q, qd, tau, pp, qdd, jac)`` writing ``compiled_accel``'s q_ddot into ``qdd`` and its analytic Jacobian
    d q_ddot / d [q, q_dot, tau, pp] into ``jac`` (n x (3 n + K), row-major; K = the length of a kernel_params
    row; the friction entries of ``pp``, which q_ddot does not read, have zero columns). With both, the compiled
    EKF (metarl.loop.fused.ekf_kernel) takes its Jacobian analytically instead of by forward differences."""
    compiled_kernel_params = None
    """optional: a ``@cfunc(KERNEL_PARAMS_SIGNATURE, cache=True)`` function ``(params, pp)`` writing one
    :meth:`kernel_params` row (K,) from one plant's full parameter row (``param_names`` order): with the Jacobian
    cfuncs, the fused indirect loop (metarl.loop.fused.indirect_loop) makes the EKF's plant constants itself."""
    compiled_regressor = None
    """optional, with ``compiled_momentum_regressor`` and ``compiled_remainder_regressor``: a
    ``@cfunc(REGRESSOR_SIGNATURE, cache=True)`` function ``(q, qd, v, a, friction, Y)`` writing :meth:`regressor` of one
    plant into ``Y`` (n x K, row-major; ``friction`` the law as metarl.envs.compiled_step.friction_constants gives it).
    They let the fused engine run slotine_li and slotine_li_composite (metarl.loop.fused.slotine_li_loop)."""
    compiled_momentum_regressor = None
    """optional: ``@cfunc(MOMENTUM_REGRESSOR_SIGNATURE, cache=True)`` ``(q, qd, Y)``: :meth:`momentum_regressor` into
    ``Y``."""
    compiled_remainder_regressor = None
    """optional: ``@cfunc(REMAINDER_REGRESSOR_SIGNATURE, cache=True)`` ``(q, qd, friction, Y)``:
    :meth:`remainder_regressor`."""
    compiled_kernel_params_jacobian = None
    """optional: a ``@cfunc(KERNEL_PARAMS_JACOBIAN_SIGNATURE, cache=True)`` function ``(params, dpp)`` writing the
    derivative of one :meth:`kernel_params` row by one plant's full parameter row (``param_names`` order) into
    ``dpp`` (K x len(param_names), row-major)."""

    def __init__(self, friction: FrictionConfig | None = None):
        self.friction_cfg = friction or FrictionConfig()
        missing = [
            f"{kind}{i + 1}"
            for kind in ("fs", "fv")
            for i in range(self.n_dof)
            if f"{kind}{i + 1}" not in self.param_names
        ]
        if missing:
            raise TypeError(f"plant {self.name!r} must declare friction parameters {missing}")

    # --- to be written by a plant --------------------------------------------------------
    def mass_matrix(self, q: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """M(q), shape (B, n, n)."""
        raise NotImplementedError

    def bias_forces(self, q: torch.Tensor, qd: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """h(q, q_dot): Coriolis, centrifugal and gravity torques, shape (B, n)."""
        raise NotImplementedError

    def mjcf(self, p: dict[str, float]) -> str:
        """MJCF of one plant with parameters ``p`` (optional: enables the MuJoCo backend)."""
        raise NotImplementedError(f"plant {self.name!r} has no MJCF; use backend='torch'")

    # --- shared machinery ------------------------------------------------------------------
    @property
    def has_mjcf(self) -> bool:
        return type(self).mjcf is not EulerLagrangePlant.mjcf

    def unpack(self, params: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, P) parameter tensor -> dict name -> (B,) tensor."""
        if params.shape[-1] != len(self.param_names):
            raise ValueError(
                f"plant {self.name!r} has {len(self.param_names)} parameters, got a tensor of shape "
                f"{tuple(params.shape)}"
            )
        return {name: params[..., i] for i, name in enumerate(self.param_names)}

    def prepare(self, params: torch.Tensor) -> dict[str, torch.Tensor]:
        """The dict ``p`` of the model functions: the parameters and the friction coefficients
        stacked per joint ("fs", "fv", shape (B, n)). Plants may add derived constants."""
        p = self.unpack(params)
        p["fs"] = torch.stack([p[f"fs{i + 1}"] for i in range(self.n_dof)], dim=-1)
        p["fv"] = torch.stack([p[f"fv{i + 1}"] for i in range(self.n_dof)], dim=-1)
        return p

    def kernel_params(self, params: torch.Tensor) -> np.ndarray:
        """(B, 2 n + k) float64, C-contiguous: [fs_1..n, fv_1..n, *kernel_constants]: the row of constants
        ``compiled_accel`` and the engine's friction read per plant."""
        p = self.prepare(params)
        return np.ascontiguousarray(
            torch.cat([p["fs"], p["fv"], self.kernel_constants(p)], -1).to(torch.float64).numpy()
        )

    def kernel_constants(self, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, k): the constants after the friction's in a row of :meth:`kernel_params`; by default every
        parameter in ``param_names`` order (a plant with derived constants in ``prepare`` may pack those)."""
        return torch.stack([p[name] for name in self.param_names], -1)

    def nominal_params(self, batch: int = 1, **overrides: float) -> torch.Tensor:
        """(B, P) tensor of nominal parameters, with named overrides."""
        unknown = set(overrides) - set(self.param_names)
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)} for plant {self.name!r}; known: {self.param_names}")
        values = {**self.nominal, **overrides}
        row = torch.tensor([float(values[n]) for n in self.param_names], dtype=torch.float64)
        self.validate_params(row[None])
        return row.expand(batch, -1).clone()

    def sample_params(
        self, n: int, nominal: torch.Tensor, uncertain, pct: float, generator: torch.Generator
    ) -> torch.Tensor:
        """(n, P): each parameter in ``uncertain`` uniform within +-pct % of ``nominal`` (P,)."""
        params = nominal.expand(n, -1).clone()
        for name in uncertain:
            i = self.param_names.index(name)
            u = torch.rand(n, generator=generator, dtype=torch.float64) * 2 - 1
            params[:, i] = params[:, i] * (1 + pct / 100.0 * u)
        self.validate_params(params)
        return params

    def validate_params(self, params: torch.Tensor) -> None:
        if not torch.isfinite(params).all():
            raise ValueError(f"plant parameters must be finite, got {params}")
        p = self.unpack(params)
        for name in self.positive:
            if not (p[name] > 0).all():
                raise ValueError(f"parameter {name} of plant {self.name!r} must be > 0, got {p[name].tolist()}")
        for i in range(self.n_dof):
            for kind in ("fs", "fv"):
                if not (p[f"{kind}{i + 1}"] >= 0).all():
                    raise ValueError(f"friction parameter {kind}{i + 1} must be >= 0")

    def coulomb_friction(self, qd: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """The dry part of tau_f (the viscous part is Fv q_dot)."""
        return coulomb_term(qd, p["fs"], self.friction_cfg)

    def friction(self, qd: torch.Tensor, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """tau_f(q_dot) = Coulomb part + Fv q_dot."""
        return self.coulomb_friction(qd, p) + p["fv"] * qd

    # --- optional: the linear parameterisation (metarl.modules.slotine_li) -------------------
    @property
    def has_regressor(self) -> bool:
        return type(self).regressor is not EulerLagrangePlant.regressor

    def base_params(self, params: torch.Tensor) -> torch.Tensor:
        """(B, K) the base parameters pi in which the dynamics are linear: by default a :meth:`kernel_params` row
        [fs_1..n, fv_1..n, *kernel_constants] (a plant whose ``kernel_constants`` are not linear coefficients overrides
        it)."""
        p = self.prepare(params)
        return torch.cat([p["fs"], p["fv"], self.kernel_constants(p)], -1).to(torch.float64)

    def regressor(self, q: torch.Tensor, qd: torch.Tensor, v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Y(q, q_dot, v, a), (B, n, K): Y pi = M(q) a + C(q, q_dot) v + G(q) + tau_f(v), with C the Christoffel
        matrix (M_dot - 2 C skew), so that v = q_dot, a = q_ddot give the inverse dynamics (Slotine & Li 1987)."""
        raise NotImplementedError(
            f"plant {self.name!r} provides no regressor (slotine_li needs regressor, momentum_regressor, "
            "remainder_regressor; docs/adding_a_plant.md)"
        )

    def momentum_regressor(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """(B, n, K): Y_p pi = M(q) q_dot, the momentum, whose derivative the filtered (composite) law never forms."""
        raise NotImplementedError(f"plant {self.name!r} provides no momentum_regressor")

    def remainder_regressor(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """(B, n, K): Y_r pi = -C(q, q_dot)^T q_dot + G(q) + tau_f(q_dot), so that u = d/dt (Y_p pi) + Y_r pi
        (M_dot = C + C^T; Slotine & Li 1989)."""
        raise NotImplementedError(f"plant {self.name!r} provides no remainder_regressor")

    def inverse_dynamics(self, q, qd, qdd, p, disturbance=None) -> torch.Tensor:
        """u = M(q) q_ddot + h(q, q_dot) + tau_f(q_dot) [+ d]; on the desired trajectory this is u_ss (eq3.8)."""
        u = (self.mass_matrix(q, p) @ qdd.unsqueeze(-1)).squeeze(-1) + self.bias_forces(q, qd, p) + self.friction(qd, p)
        return u if disturbance is None else u + disturbance

    def forward_dynamics(self, q, qd, u, p, disturbance=None) -> torch.Tensor:
        """q_ddot = M(q)^-1 (u - d - h(q, q_dot) - tau_f(q_dot))."""
        rhs = u - self.bias_forces(q, qd, p) - self.friction(qd, p)
        if disturbance is not None:
            rhs = rhs - disturbance
        return torch.linalg.solve(self.mass_matrix(q, p), rhs)
