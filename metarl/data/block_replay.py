"""The concurrent-learning replay of the windowed latent adaptation: the last p blocks of every plant.

A block is ``block_steps`` control periods. For each block and plant it holds the projections of
the closed loop's signals onto the TFS kernel Phi(t) (eq3.13) of the reference's frequency,

    P_x = int x Phi^T dt,   P_u = int u Phi^T dt,   P_ff = int u_ss-hat Phi^T dt     (B, n, K)
    G   = int Phi Phi^T dt                                                          (B, K, K)

(K = 2 n_u + 1), and for the dithered law the block's latent perturbation and its cost. The
integrals are additive, so the window of the held blocks is their sum, and the least-squares TFS
coefficients of a signal over the window are P G^-1 (exact for any window length and phase, not
only for whole periods). The buffer is a ``torchrl.data.ReplayBuffer`` over a
``LazyTensorStorage`` of p entries, written FIFO (a new block replaces the oldest); one entry
holds one block for the whole batch with a validity mask, so that a plant that was reset has its
blocks dropped while the others keep theirs.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer


class BlockReplay:
    """FIFO replay of the last ``size`` blocks of a batch of plants."""

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"the block replay needs size >= 1, got {size}")
        self.size = size
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(size))

    def __len__(self) -> int:
        return len(self.buffer)

    def empty(self) -> None:
        self.buffer.empty()

    def invalidate(self, plants: torch.Tensor) -> None:
        """Drop the blocks of the plants in the (B,) bool mask (they were reset)."""
        if len(self.buffer):
            valid = self.buffer.storage._storage["valid"]
            valid[: len(self.buffer)] &= ~plants.view(1, -1, 1)

    def record(self, block: dict) -> None:
        """Add one block: a dict of (B, ...) tensors that includes ``valid`` (B, 1) bool."""
        self.buffer.add(TensorDict(block, batch_size=[]))

    def window(self) -> TensorDict:
        """The sums over the held valid blocks of every entry but ``valid`` and ``t``, (B, ...), with
        ``count`` (B, 1) the valid blocks summed."""
        pts = self.entries()
        m = pts["valid"]  # (p, B, 1)
        out = {}
        for key, value in pts.items():
            if key in ("valid", "t"):
                continue
            mask = m.to(value.dtype).view(*m.shape, *([1] * (value.ndim - m.ndim)))
            out[key] = (value * mask).sum(0)
        out["count"] = m.to(torch.float64).sum(0)
        return TensorDict(out, batch_size=[])

    def entries(self) -> TensorDict:
        """The held entries, (n, B, ...) with n <= size (FIFO slots: not in time order after a wrap)."""
        return self.buffer.storage._storage[: len(self.buffer)]
