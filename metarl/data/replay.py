"""The concurrent-learning replay of the critic (eq4.10, eq4.11; Chowdhary & Johnson 2010).

The p most recent recorded points (prioritised by time: a new point replaces the oldest) of
every plant in a ``torchrl.data.ReplayBuffer`` over a ``LazyTensorStorage``. One entry holds one
recording instant for the whole batch: features a (B, l_c), their derivative a_dot, the reward
(B, 1), the time (B, 1) and a validity mask (B, 1) (a plant reset since then has its points
invalidated), so the buffer is per plant column-wise. After each write the sums that eq4.10
needs are formed once, per plant:

    b = sum_i g_i r_i,   M = sum_i g_i (a_dot_i - gamma a_i)^T,   Pi = sum_i a_i a_i^T

and lambda_min(Pi), the rank condition eq4.11 (Pi is positive definite iff the recorded
features span R^{l_c}), with g_i the features the TD error is credited to: a(t_i - dt) (see
:class:`metarl.losses.td.ContinuousTDLoss`; g_i -> a_i as dt -> 0). That is eq4.10
(``gradient="semi"``). Its replay term is a constant linear system between writes whose
symmetric part has the sign of a_dot_i's projection and is stable only when the features move
slowly against gamma (the gain condition eq4.30). ``gradient="residual"`` replays instead the
normalised gradient of delta_i^2 / 2, -phi_i delta_i / (1 + phi_i^T phi_i), phi_i = a_dot_i -
gamma a_i (the concurrent-learning critic of Kamalapurkar, Walters & Dixon 2016), which is
negative semi-definite in v whatever a_dot_i is.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

REPLAY_GRADIENTS = ("semi", "residual")


def min_eigenvalue(Pi: torch.Tensor) -> torch.Tensor:
    """(B, 1): the smallest eigenvalue of each symmetric (B, l, l) matrix; NaN for a plant whose matrix is not finite or
    past 1e100 (its state left the box: the monitor of a held plant), whose eigenvalues LAPACK may fail to converge
    on."""
    ok = (torch.isfinite(Pi) & (Pi.abs() < 1e100)).flatten(1).all(-1)
    if bool(ok.all()):
        return torch.linalg.eigvalsh(Pi)[:, :1]
    lam = torch.linalg.eigvalsh(torch.where(ok[:, None, None], Pi, torch.zeros((), dtype=Pi.dtype)))[:, :1]
    return torch.where(ok[:, None], lam, torch.full((), math.nan, dtype=Pi.dtype))


class ReplayHistory:
    """What a replay was offered and what it held, for analysis (``notebooks/replay_buffer_analysis.ipynb``).

    Every recorded point (time, features a, a_dot, reward, validity) in order, and at every
    evaluation of lambda_min(Pi) the times of the points held then (NaN where a slot is empty or
    its point invalid), lambda_min and the count. ``as_dict`` gives plain tensors for ``torch.save``."""

    def __init__(self):
        self.offered: list[TensorDict] = []
        self.monitor_t: list[torch.Tensor] = []
        self.held_t: list[torch.Tensor] = []
        self.lambda_min: list[torch.Tensor] = []
        self.count: list[torch.Tensor] = []

    def add(self, entry: TensorDict) -> None:
        self.offered.append(entry.clone())

    def snapshot(self, points: TensorDict, size: int, lam: torch.Tensor, count: torch.Tensor) -> None:
        t = torch.where(points["valid"], points["t"], torch.nan)[..., 0]  # (n, B)
        held = torch.full((size, t.shape[1]), torch.nan, dtype=t.dtype)
        held[: t.shape[0]] = t
        self.monitor_t.append(self.offered[-1]["t"][..., 0].clone())
        self.held_t.append(held)
        self.lambda_min.append(lam[:, 0].clone())
        self.count.append(count[:, 0].clone())

    def as_dict(self, plants: slice = slice(None)) -> dict:
        """The history of the plants ``plants`` (all by default) as plain tensors, the plant axis kept (copies: a view
        would save the whole batch's storage)."""
        out = {}
        if self.offered:
            offered = torch.stack(self.offered, 0)  # (N, B, ...) entries
            out.update({f"offered/{k}": offered[k][:, plants] for k in ("a", "a_dot")})  # (N, B, l_c)
            out.update({f"offered/{k}": offered[k][:, plants, 0] for k in ("t", "reward", "valid")})  # (N, B)
        if self.monitor_t:
            out.update(
                {
                    "monitor/t": torch.stack(self.monitor_t)[:, plants],
                    "monitor/held_t": torch.stack(self.held_t)[..., plants],  # (N, p, B)
                    "monitor/lambda_min": torch.stack(self.lambda_min)[:, plants],
                    "monitor/count": torch.stack(self.count)[:, plants],
                }
            )
        return {key: value.clone() for key, value in out.items()}


class ConcurrentLearningBuffer:
    """FIFO replay of recorded critic points for a batch of B plants; ``history`` (a
    :class:`ReplayHistory`, off by default) keeps what it was offered and held."""

    def __init__(self, size: int, gamma: float, gradient: str = "semi"):
        if size < 0:
            raise ValueError(f"replay size p must be >= 0, got {size}")
        if gradient not in REPLAY_GRADIENTS:
            raise ValueError(f"replay gradient must be one of {REPLAY_GRADIENTS}, got {gradient!r}")
        self.size, self.gamma, self.gradient = size, gamma, gradient
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(size)) if size > 0 else None
        self.history: ReplayHistory | None = None

    def empty(self) -> None:
        if self.buffer is not None:
            self.buffer.empty()

    def invalidate(self, plants: torch.Tensor) -> None:
        """Drop the points of the plants in the (B,) bool mask (they were reset)."""
        if self.buffer is not None and len(self.buffer):
            valid = self.buffer.storage._storage["valid"]
            valid[: len(self.buffer)] &= ~plants.view(1, -1, 1)

    def record(
        self,
        a: torch.Tensor,
        a_dot: torch.Tensor,
        reward: torch.Tensor,
        t: torch.Tensor,
        valid: torch.Tensor,
        a_grad: torch.Tensor | None = None,
    ) -> None:
        """Record one instant for the batch; ``a_grad`` (default ``a``) is what the TD error is credited to."""
        if self.buffer is None:
            return
        a_grad = a if a_grad is None else a_grad
        entry = TensorDict(
            {"a": a, "a_grad": a_grad, "a_dot": a_dot, "reward": reward, "t": t, "valid": valid}, batch_size=[]
        )
        self.buffer.add(entry)
        if self.history is not None:
            self.history.add(entry)

    def points(self) -> TensorDict:
        """The held points, (n, B, ...) with n <= p (oldest first is not guaranteed)."""
        return self.buffer.storage._storage[: len(self.buffer)]

    def sums(
        self, batch: int, features: int, dtype=torch.float64, lam: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(b (B, l_c), M (B, l_c, l_c), lambda_min(Pi) (B, 1), count (B, 1)) over the valid points.

        A given ``lam`` is returned as it is instead of lambda_min(Pi): the eigenvalues of B
        l_c x l_c matrices cost far more than the sums, so the monitor of eq4.11 may be sampled
        less often than the points are written."""
        if self.buffer is None or len(self.buffer) == 0:
            z = torch.zeros(batch, 1, dtype=dtype)
            return (
                torch.zeros(batch, features, dtype=dtype),
                torch.zeros(batch, features, features, dtype=dtype),
                z,
                z.clone(),
            )
        pts = self.points()
        m = pts["valid"].to(dtype)  # (n, B, 1)
        a, g, a_dot, r = pts["a"] * m, pts["a_grad"] * m, pts["a_dot"], pts["reward"]
        phi = a_dot - self.gamma * pts["a"]  # d delta_i / d v
        if self.gradient == "residual":  # -phi_i delta_i / (1 + phi_i^T phi_i)
            w = m / (1 + (phi * phi).sum(-1, keepdim=True))
            b = -(w * phi * r).sum(0)
            M = -torch.einsum("nbi,nbj->bij", w * phi, phi)
        else:  # eq4.10: g_i delta_i
            b = (g * r).sum(0)
            M = torch.einsum("nbi,nbj->bij", g, phi)
        count = m.sum(0)
        if lam is None:
            lam = min_eigenvalue(torch.einsum("nbi,nbj->bij", a, a))  # Pi = sum a_i a_i^T (eq4.11)
            if self.history is not None:
                self.history.snapshot(pts, self.size, lam, count)
        return b, M, lam, count
