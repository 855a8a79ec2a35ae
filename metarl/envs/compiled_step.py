"""The analytic plant's semi-implicit Euler step compiled (numba), per plant: the step of the fused
closed loops (:mod:`metarl.loop.fused`) and of the ``compiled`` backend (:class:`metarl.envs.backends.CompiledBackend`).

The same step as :class:`~metarl.envs.backends.TorchBackend` (the torch model, the reference): tau =
u - tau_f(q_dot) - d, q_ddot from the plant's ``compiled_accel`` (M(q)^-1 (tau - h)), then v' = v + h
q_ddot, q' = q + h v'; the arithmetic is ordered differently, so the two agree to rounding (tested).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from metarl.envs.friction import FRICTION_LAWS, FrictionConfig

FRICTION_CODES = {law: i for i, law in enumerate(FRICTION_LAWS)}  # the law's code in friction_constants
assert FRICTION_CODES == {"coulomb_viscous": 0, "tanh": 1, "stribeck": 2}  # what _coulomb branches on


def friction_constants(cfg: FrictionConfig) -> np.ndarray:
    """(law code, eps, Stribeck ratio, Stribeck velocity): the friction law as the kernels read it."""
    return np.array([FRICTION_CODES[cfg.law], cfg.eps, cfg.stribeck_ratio, cfg.stribeck_velocity], dtype=np.float64)


class PlantState(NamedTuple):
    """The plants' carried state: (B, n) each in a batch, or one plant's (n,) views."""

    q: np.ndarray
    """the joint positions"""
    qd: np.ndarray
    """the joint velocities"""


class StepModel(NamedTuple):
    """What :func:`plant_step` takes from the plant and the integrator: its dynamics, the step and the friction law
    (decoded from :func:`friction_constants`' row)."""

    accel: object
    """the plant's compiled_accel (a cfunc: q_ddot = M(q)^-1 (tau - h))"""
    h: float
    """the integration step"""
    law: int
    """the friction law's code (FRICTION_CODES)"""
    eps: float
    """the tanh law's velocity scale"""
    ratio: float
    """the Stribeck ratio"""
    vs: float
    """the Stribeck velocity"""


@njit(cache=True)
def step_model(accel, h, friction):
    """The :class:`StepModel` of ``accel``, the step ``h`` and the friction law ``friction``
    (:func:`friction_constants`)."""
    return StepModel(accel, h, int(friction[0]), friction[1], friction[2], friction[3])


@njit(cache=True)
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else x)  # torch.sign: 0 at 0, NaN at NaN


@njit(cache=True)
def _coulomb(qd, fs, law, eps, ratio, vs):
    """The dry part of tau_f of metarl.envs.friction."""
    if law == 0:
        return fs * _sign(qd)
    if law == 1:
        return fs * math.tanh(qd / eps)
    bump = 1.0 + (ratio - 1.0) * math.exp(-((qd / vs) ** 2))
    return fs * bump * _sign(qd)


@njit(cache=True)
def plant_step(q, qd, u, d, pp, model, tau, qdd):
    """One semi-implicit Euler step of M(q) q_ddot + h + tau_f + d = u (TorchBackend.step), in place on one plant's
    (q, q_dot) (n,): tau = u - tau_f(q_dot) - d with fs, fv the first 2 n entries of ``pp`` (the plant's kernel_params
    row), then ``model.accel`` (its compiled_accel) for q_ddot, the step ``model.h`` (``model``: a :class:`StepModel`).
    ``tau``, ``qdd`` are (n,) scratch."""
    n = q.shape[0]
    law, eps, ratio, vs, h = model.law, model.eps, model.ratio, model.vs, model.h
    for j in range(n):
        tau[j] = u[j] - (_coulomb(qd[j], pp[j], law, eps, ratio, vs) + pp[n + j] * qd[j]) - d[j]
    model.accel(q, qd, tau, pp, qdd)
    for j in range(n):
        qd[j] = qd[j] + h * qdd[j]
        q[j] = q[j] + h * qd[j]


@njit(cache=True)
def batch_step(x, u, d, pp, model):
    """:func:`plant_step` of every plant of a batch, in place on ``x`` (a :class:`PlantState`, (B, n) each): u, d (B, n)
    (d zeros: none), ``pp`` (B, P) their kernel_params, ``model`` a :class:`StepModel`."""
    B, n = x.q.shape
    tau, qdd = np.empty(n), np.empty(n)
    for p in range(B):
        plant_step(x.q[p], x.qd[p], u[p], d[p], pp[p], model, tau, qdd)
