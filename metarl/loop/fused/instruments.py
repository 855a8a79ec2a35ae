"""The sensor and the actuator of :mod:`metarl.envs.sensing` in the fused loops' terms (numba), per plant.

The same equations, in the same order, as :class:`~metarl.envs.sensing.Sensor` and
:class:`~metarl.envs.sensing.Actuator`: the controller sees the measured (q_m, v), the plant receives the
delayed, saturated command. The sensor's noise is drawn by the driver from the env's own generator, one
(B, n) draw per control period as the env draws it (:func:`noise_draws`), so a fused run sees the module
chain's noise to the bit.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from metarl.envs.compiled_step import PlantState


class Instruments(NamedTuple):
    """The sensor's and the actuator's constants, the noise of the periods a kernel call runs, and their carried
    state."""

    sensing: bool
    """a sensor model is on: the controller sees q_m, v (else the true state)"""
    noise_std: float
    """the positions' noise std sigma"""
    noise: np.ndarray
    """(L, B, n) standard normal draws of the measurements after periods k0 .. k0 + L - 1 ((0, B, n): no noise)"""
    quantum: float
    """the encoder's resolution (0: none)"""
    filtered: bool
    """the velocity is the filtered difference (else the true velocity)"""
    a: float
    """the velocity filter's pole exp(-omega_c dt)"""
    dt: float
    """the control period"""
    limit: np.ndarray
    """(n,) the torque limit per joint (inf: none)"""
    delay: int
    """the input delay in control periods"""
    qm: np.ndarray
    """(B, n) the measured positions the controller sees"""
    vm: np.ndarray
    """(B, n) the velocity it sees"""
    q_prev: np.ndarray
    """(B, n) the last measured positions (the difference's)"""
    queue: np.ndarray
    """(B, max(delay, 1), n) the commands in flight, slot k mod delay"""


def instruments(env) -> Instruments:
    """The record of ``env``'s sensor and actuator after its reset (its first measurement made)."""
    B, n = env.batch_size[0], env.plant.n_dof
    sensor, actuator = env.sensor, env.actuator
    if sensor is not None:
        qm, vm = (x.numpy().copy() for x in env.measured)
        q_prev, c = sensor.q_prev.numpy().copy(), sensor.cfg
        sensing = (True, float(c.noise_std), float(c.quantum), c.velocity == "filtered_difference", float(sensor.a))
    else:
        qm, vm, q_prev = np.zeros((B, n)), np.zeros((B, n)), np.zeros((B, n))
        sensing = (False, 0.0, 0.0, False, 0.0)
    on, std, quantum, filtered, a = sensing
    limit = np.full(n, np.inf) if actuator is None or actuator.limit is None else actuator.limit.numpy().copy()
    delay = 0 if actuator is None else int(actuator.cfg.delay_steps)
    return Instruments(
        on,
        std,
        np.zeros((0, B, n)),
        quantum,
        filtered,
        a,
        float(env.dt),
        limit,
        delay,
        qm,
        vm,
        q_prev,
        np.zeros((B, max(delay, 1), n)),
    )


def noise_draws(env, io: Instruments, periods: int) -> Instruments:
    """``io`` with the noise of the measurements after the next ``periods`` control periods, drawn from the env's
    sensor generator in the env's order (one (B, n) draw per period)."""
    if not io.sensing or io.noise_std <= 0:
        return io
    B, n = io.qm.shape
    rng = env.sensor.rng
    draws = np.stack([torch.randn((B, n), generator=rng, dtype=torch.float64).numpy() for _ in range(periods)])
    return io._replace(noise=draws)


@njit(cache=True, inline="always")
def seen_state(io, p, x):
    """The (q, q_dot) plant p's controller sees, a PlantState: the measurement, or its true state ``x`` without a
    sensor."""
    if io.sensing:
        return PlantState(io.qm[p], io.vm[p])
    return x


@njit(cache=True, inline="always")
def actuate(io, p, k, act, applied):
    """Actuator.applied: the command of ``io.delay`` periods before (0 before the start), clipped to +-limit, into
    ``applied``."""
    n = act.shape[0]
    for j in range(n):
        u = act[j]
        if io.delay > 0:
            slot = k % io.delay
            u, io.queue[p, slot, j] = io.queue[p, slot, j], act[j]
        lim = io.limit[j]
        if u > lim:
            u = lim
        elif u < -lim:
            u = -lim
        applied[j] = u


@njit(cache=True, inline="always")
def sense(io, p, i, x):
    """Sensor.measure of plant p's state ``x`` (a PlantState) after a period (its noise draw ``i`` of the call):
    q_m = Delta round((q + sigma n) / Delta), v = a v + (1 - a) (q_m - q_m,prev) / dt (or the true velocity)."""
    q, qd = x.q, x.qd  # before the branch: a record's copy living past it costs a reference count per array and step
    if not io.sensing:
        return
    n = q.shape[0]
    for j in range(n):
        x = q[j]
        if io.noise.shape[0] > 0:
            x = x + io.noise_std * io.noise[i, p, j]
        if io.quantum > 0:
            x = io.quantum * np.rint(x / io.quantum)
        if io.filtered:
            io.vm[p, j] = io.a * io.vm[p, j] + (1 - io.a) * (x - io.q_prev[p, j]) / io.dt
        else:
            io.vm[p, j] = qd[j]
        io.q_prev[p, j] = x
        io.qm[p, j] = x
