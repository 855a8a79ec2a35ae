"""The concurrent-learning replay of the critic (eq4.10, eq4.11; Chowdhary & Johnson 2010).

The p most recent recorded points (prioritised by time: a new point replaces the oldest) of
every plant in a ``torchrl.data.ReplayBuffer`` over a ``LazyTensorStorage``. One entry holds one
recording instant for the whole batch: features a (B, l_c), their derivative a_dot, the reward
(B, 1), the time (B, 1) and a validity mask (B, 1) (a plant reset since then has its points
invalidated), so the buffer is per plant column-wise. After each write the sums that eq4.10
needs are formed once, per plant:

    b = sum_i a_i r_i,   M = sum_i a_i (a_dot_i - gamma a_i)^T,   Pi = sum_i a_i a_i^T

and lambda_min(Pi), the rank condition eq4.11 (Pi is positive definite iff the recorded
features span R^{l_c}).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer


class ConcurrentLearningBuffer:
    """FIFO replay of recorded critic points for a batch of B plants."""

    def __init__(self, size: int, gamma: float):
        if size < 0:
            raise ValueError(f"replay size p must be >= 0, got {size}")
        self.size, self.gamma = size, gamma
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(size)) if size > 0 else None
        self.history: list[TensorDict] = []  # every write, for analysis (what the buffer kept when)

    def empty(self) -> None:
        if self.buffer is not None:
            self.buffer.empty()
        self.history.clear()

    def invalidate(self, plants: torch.Tensor) -> None:
        """Drop the points of the plants in the (B,) bool mask (they were reset)."""
        if self.buffer is not None and len(self.buffer):
            valid = self.buffer.storage._storage["valid"]
            valid[: len(self.buffer)] &= ~plants.view(1, -1, 1)

    def record(self, a: torch.Tensor, a_dot: torch.Tensor, reward: torch.Tensor, t: torch.Tensor, valid: torch.Tensor) -> None:
        if self.buffer is None:
            return
        entry = TensorDict({"a": a, "a_dot": a_dot, "reward": reward, "t": t, "valid": valid}, batch_size=[])
        self.buffer.add(entry)
        self.history.append(entry.clone())

    def points(self) -> TensorDict:
        """The held points, (n, B, ...) with n <= p (oldest first is not guaranteed)."""
        return self.buffer.storage._storage[: len(self.buffer)]

    def sums(self, batch: int, features: int, dtype=torch.float64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(b (B, l_c), M (B, l_c, l_c), lambda_min(Pi) (B, 1), count (B, 1)) over the valid points."""
        if self.buffer is None or len(self.buffer) == 0:
            z = torch.zeros(batch, 1, dtype=dtype)
            return torch.zeros(batch, features, dtype=dtype), torch.zeros(batch, features, features, dtype=dtype), z, z.clone()
        pts = self.points()
        m = pts["valid"].to(dtype)  # (n, B, 1)
        a, a_dot, r = pts["a"] * m, pts["a_dot"], pts["reward"]
        b = (a * r).sum(0)
        M = torch.einsum("nbi,nbj->bij", a, a_dot - self.gamma * pts["a"])
        Pi = torch.einsum("nbi,nbj->bij", a, a)
        lam = torch.linalg.eigvalsh(Pi)[:, :1]
        return b, M, lam, m.sum(0)
