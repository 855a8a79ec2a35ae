"""direct_paper's replay history from the fused loop: what the concurrent-learning replay was offered and held
(:class:`metarl.data.replay.ReplayHistory`, as the module chain's ConcurrentLearningBuffer keeps it), read after each
kernel call from the kernel's FIFO slots (metarl.loop.fused.feedforward_kernel.feedforward_control records point n of a
plant in slot n mod p, as LazyTensorStorage writes its cursor).

A kernel call that records at most p points leaves every one of them in its slot; the loop's calls are cut to at most
p x record_every steps while a history is kept (:func:`history_chunk`)."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from metarl.data.replay import ReplayHistory
from metarl.loop.fused.feedforward_kernel import FeedforwardState
from metarl.loop.fused.step_kernel import ControlGains

NEVER = np.iinfo(np.int64).max


def history_chunk(chunk: int, gains: ControlGains) -> int:
    """The loop's chunk while a history is kept: at most p x record_every steps, so a call records at most p points."""
    return max(1, min(chunk, gains.p_size * gains.rec_every))


def add_recorded_points(
    history: ReplayHistory,
    state: FeedforwardState,
    gains: ControlGains,
    k: int,
    k1: int,
    dt: float,
    status: np.ndarray,
    lam_after: np.ndarray,
) -> None:
    """The points the kernel call over steps k .. k1 - 1 recorded, offered to ``history`` in order (a, a_grad, a_dot,
    reward, t, valid per plant), and at each monitor point (eq4.11: every monitor_every-th) the held points' times (slot
    order, the module's), lambda_min and the count. ``lam_after`` (B, m) is lambda_min as the log holds it at steps
    k + 1 .. k1 (the kernel logs a step's value before its record; the last column the state's after the call). A plant
    stopped at step s (``status``, the kernel's) recorded nothing after s: its later points are offered as invalid."""
    p, every, monitor = (
        gains.p_size,
        gains.rec_every,
        gains.mon_every,
    )  # p >= 1: the loop keeps no history without a replay
    B = status.shape[0]
    stopped_at = np.where(status[:, 1] != 0, status[:, 0], NEVER)
    for n in range(-(-k // every), -(-k1 // every)):  # the records at steps n * every in [k, k1)
        step, slot = n * every, n % p
        valid = torch.from_numpy(step <= stopped_at).view(B, 1)
        history.add(
            TensorDict(
                {
                    "a": torch.from_numpy(state.ra[:, slot]),
                    "a_grad": torch.from_numpy(state.rg[:, slot]),
                    "a_dot": torch.from_numpy(state.rad[:, slot]),
                    "reward": torch.from_numpy(state.rr[:, slot, None]),
                    "t": torch.full((B, 1), step * dt, dtype=torch.float64),
                    "valid": valid,
                },
                batch_size=[],
            )
        )
        if n % monitor:
            continue
        held = np.array(
            [n - ((n - s) % p) for s in range(min(n + 1, p))]
        )  # slot s holds the latest record r <= n, r = s mod p
        held_valid = torch.from_numpy(held[:, None] * every <= stopped_at[None, :]).unsqueeze(-1)  # (held, B, 1)
        points = {
            "t": torch.from_numpy(np.broadcast_to(held[:, None, None] * every * dt, (len(held), B, 1)).copy()),
            "valid": held_valid,
        }
        lam = torch.from_numpy(lam_after[:, step - k].copy()).view(B, 1)
        history.snapshot(points, p, lam, held_valid.to(torch.float64).sum(0))
