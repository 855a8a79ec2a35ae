"""Truncated Fourier series (TFS): the kernel of eq_Kernel and signal <-> coefficients.

A signal with fundamental frequency ``omega`` is written (eq3.13)

    s(t) = C Phi_omega^n(t),   Phi_omega^n(t) = [0.5, cos(w t), ..., cos(n w t), sin(w t), ..., sin(n w t)]^T

so ``C`` has shape ``(..., channels, 2n + 1)``: column 0 is twice the mean, columns 1..n the
cosine amplitudes, columns n+1..2n the sine amplitudes. All functions are batched over leading
dimensions and differentiable.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "n_coefficients",
    "tfs_kernel",
    "tfs_eval",
    "tfs_fit",
    "tfs_fit_period",
    "windowed_tfs",
    "from_offset_cos_sin",
    "to_offset_cos_sin",
    "AdaptiveFrequencyOscillator",
]


def n_coefficients(n_harmonics: int) -> int:
    """Length 2n+1 of the kernel for ``n_harmonics`` harmonics."""
    if n_harmonics < 0:
        raise ValueError(f"n_harmonics must be >= 0, got {n_harmonics}")
    return 2 * n_harmonics + 1


def tfs_kernel(t: torch.Tensor, omega: torch.Tensor | float, n_harmonics: int, order: int = 0) -> torch.Tensor:
    """The TFS kernel Phi_omega^n(t) of eq_Kernel, or its ``order``-th time derivative.

    Args:
        t: times, any shape ``S``. omega: fundamental frequency (rad/s), broadcastable to ``S``. n_harmonics: number of
        harmonics n. order: derivative order (0 = the kernel itself).

    Returns:
        Tensor of shape ``S + (2n+1,)``.
    """
    n_coefficients(n_harmonics)
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order}")
    t = torch.as_tensor(t)
    omega = torch.as_tensor(omega, dtype=t.dtype)
    k = torch.arange(1, n_harmonics + 1, dtype=t.dtype)
    w = omega.unsqueeze(-1) * k  # (..., n) harmonic frequencies
    phase = t.unsqueeze(-1) * w + order * (math.pi / 2)  # d^r/dt^r cos(x) = cos(x + r pi/2)
    scale = w**order
    const = torch.full_like(t, 0.5 if order == 0 else 0.0).unsqueeze(-1)
    cos = scale * torch.cos(phase)
    sin = scale * torch.sin(phase)
    return torch.cat([const, cos.expand(*const.shape[:-1], -1), sin.expand(*const.shape[:-1], -1)], dim=-1)


def tfs_eval(coeffs: torch.Tensor, t: torch.Tensor, omega: torch.Tensor | float, order: int = 0) -> torch.Tensor:
    """Evaluate ``C Phi_omega^n(t)`` (eq3.13, eq16), or its ``order``-th time derivative.

    Args:
        coeffs: ``(..., channels, 2n+1)``. t: times broadcastable to the batch ``...`` (one time per batch element).
        omega: frequency broadcastable to the batch.

    Returns:
        ``(..., channels)``.
    """
    n = _harmonics_of(coeffs)
    phi = tfs_kernel(torch.as_tensor(t, dtype=coeffs.dtype), omega, n, order)
    return (coeffs * phi.unsqueeze(-2)).sum(-1)


def tfs_fit(t: torch.Tensor, signal: torch.Tensor, omega: float | torch.Tensor, n_harmonics: int) -> torch.Tensor:
    """Least-squares TFS coefficients of ``signal`` sampled at times ``t``.

    The coefficients are in the absolute time frame of ``t`` (so ``tfs_eval(C, t, omega)``
    reproduces the fit). For uniform samples covering exactly whole periods this equals the
    discrete Fourier transform (see :func:`tfs_fit_period`).

    Args:
        t: ``(N,)`` sample times. signal: ``(..., N, channels)`` samples. omega: fundamental frequency (rad/s), a float
        or a tensor broadcastable to the batch. n_harmonics: number of harmonics n.

    Returns:
        ``(..., channels, 2n+1)``.
    """
    if signal.shape[-2] != t.shape[-1]:
        raise ValueError(f"signal has {signal.shape[-2]} samples but t has {t.shape[-1]}")
    phi = tfs_kernel(t.to(signal.dtype), torch.as_tensor(omega, dtype=signal.dtype).unsqueeze(-1), n_harmonics)
    if signal.shape[-2] < phi.shape[-1]:
        raise ValueError(f"need at least {phi.shape[-1]} samples to fit {n_harmonics} harmonics")
    sol = torch.linalg.lstsq(phi.expand(*signal.shape[:-2], *phi.shape[-2:]), signal).solution
    return sol.transpose(-1, -2)


def tfs_fit_period(
    signal: torch.Tensor, n_harmonics: int, t0: float | torch.Tensor = 0.0, omega: float | torch.Tensor = 2 * math.pi
) -> torch.Tensor:
    """TFS coefficients by the FFT of exactly one period of uniformly spaced samples.

    Args:
        signal: ``(..., N, channels)`` samples at ``t0 + j T/N``, ``j = 0..N-1``, ``T = 2 pi / omega``. n_harmonics:
        number of harmonics n (must be < N/2). t0: time of the first sample; the coefficients are returned in the
        absolute time frame. omega: fundamental frequency.

    Returns:
        ``(..., channels, 2n+1)``.
    """
    n_samples = signal.shape[-2]
    if 2 * n_harmonics >= n_samples:
        raise ValueError(f"{n_samples} samples per period cannot resolve {n_harmonics} harmonics")
    spec = torch.fft.rfft(signal.transpose(-1, -2), dim=-1)[..., : n_harmonics + 1] * (2.0 / n_samples)
    # samples start at t0: X_k = (N/2) (a_k - i b_k) e^{i k w t0} in the absolute frame
    k = torch.arange(n_harmonics + 1, dtype=signal.dtype)
    rot = torch.polar(
        torch.ones_like(k), -k * torch.as_tensor(omega, dtype=signal.dtype) * torch.as_tensor(t0, dtype=signal.dtype)
    )
    spec = spec * rot
    a = spec.real
    b = -spec.imag
    return torch.cat([a[..., :1], a[..., 1:], b[..., 1:]], dim=-1)


def windowed_tfs(
    signal: torch.Tensor, dt: float, omega: float, n_harmonics: int, hop: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """TFS coefficients over a moving window of one period (the offline FS transform).

    Args:
        signal: ``(..., N, channels)`` samples at times ``j dt``. dt: sample spacing. omega: fundamental frequency; the
        window holds ``round(2 pi / (omega dt))`` samples. n_harmonics: number of harmonics. hop: stride between
        consecutive windows.

    Returns:
        ``(t_end, coeffs)``: the time of the last sample of each window ``(W,)`` and the
        coefficients ``(..., W, channels, 2n+1)`` of each window, in the absolute time frame.
    """
    window = int(round(2 * math.pi / (omega * dt)))
    if abs(window * dt * omega - 2 * math.pi) > 1e-6 * 2 * math.pi:
        raise ValueError(
            f"the period 2 pi / omega = {2 * math.pi / omega} is not a whole number of samples of dt = {dt}"
        )
    n = signal.shape[-2]
    if n < window:
        raise ValueError(f"signal of {n} samples is shorter than one period ({window} samples)")
    starts = torch.arange(0, n - window + 1, hop)
    frames = signal.unfold(-2, window, hop)  # (..., W, channels, window)
    # each window's coefficients in its own frame (t0 = 0), then rotated into the absolute frame
    coeffs = tfs_fit_period(frames.transpose(-1, -2), n_harmonics, t0=0.0, omega=omega)
    k = torch.arange(1, n_harmonics + 1, dtype=signal.dtype)
    ang = omega * (starts.to(signal.dtype) * dt).unsqueeze(-1) * k  # (W, n)
    c, s = torch.cos(ang), torch.sin(ang)
    a = coeffs[..., 1 : n_harmonics + 1]
    b = coeffs[..., n_harmonics + 1 :]
    c = c.unsqueeze(-2)
    s = s.unsqueeze(-2)
    # a cos(k w (t - t0)) + b sin(k w (t - t0)) = (a c - b s) cos(k w t) + (a s + b c) sin(k w t)
    a_abs = a * c - b * s
    b_abs = a * s + b * c
    t_end = (starts + window - 1).to(signal.dtype) * dt
    return t_end, torch.cat([coeffs[..., :1], a_abs, b_abs], dim=-1)


def to_offset_cos_sin(C: torch.Tensor) -> tuple[list[float], list[list[float]], list[list[float]]]:
    """(offset, cos, sin) of coefficients ``C`` (channels, 2n+1): the inverse of :func:`from_offset_cos_sin`."""
    n = (C.shape[-1] - 1) // 2
    return (C[:, 0] / 2).tolist(), C[:, 1 : n + 1].tolist(), C[:, n + 1 :].tolist()


def from_offset_cos_sin(offset: list[float], cos: list[list[float]], sin: list[list[float]]) -> torch.Tensor:
    """Coefficients ``C`` (channels, 2n+1) from readable offsets and cosine/sine amplitudes.

    ``s_i(t) = offset_i + sum_k cos[i][k] cos((k+1) w t) + sin[i][k] sin((k+1) w t)``.
    """
    n_ch = len(offset)
    if any(not isinstance(r, (list, tuple)) and not hasattr(r, "__len__") for r in list(cos) + list(sin)):
        raise ValueError(f"cos and sin must be lists of per-joint lists of amplitudes, got {cos}, {sin}")
    if len(cos) != n_ch or len(sin) != n_ch:
        raise ValueError(f"offset has {n_ch} channels but cos has {len(cos)} and sin has {len(sin)}")
    n = max([len(r) for r in cos] + [len(r) for r in sin] + [0])
    C = torch.zeros(n_ch, 2 * n + 1, dtype=torch.float64)
    for i in range(n_ch):
        C[i, 0] = 2.0 * float(offset[i])
        C[i, 1 : 1 + len(cos[i])] = torch.tensor([float(v) for v in cos[i]], dtype=torch.float64)
        C[i, 1 + n : 1 + n + len(sin[i])] = torch.tensor([float(v) for v in sin[i]], dtype=torch.float64)
    if not torch.isfinite(C).all():
        raise ValueError("TFS coefficients must be finite")
    return C


def _harmonics_of(coeffs: torch.Tensor) -> int:
    m = coeffs.shape[-1]
    if m % 2 != 1:
        raise ValueError(f"TFS coefficients must have 2n+1 columns, got {m}")
    return (m - 1) // 2


class AdaptiveFrequencyOscillator:
    """The online TFS encoder of Gams et al. 2009: an adaptive-frequency phase oscillator with
    a Fourier-series output learned online (after Righetti, Buchli & Ijspeert 2006).

    .. math::
        e = y - \\hat y,\\quad \\hat y = \\tfrac12\\alpha_0 + \\sum_k \\alpha_k \\cos k\\phi + \\beta_k \\sin k\\phi

        \\dot\\phi = \\Omega - K e \\sin\\phi,\\quad \\dot\\Omega = -K e \\sin\\phi,\\quad
        \\dot\\alpha_k = \\eta e \\cos k\\phi,\\quad \\dot\\beta_k = \\eta e \\sin k\\phi

    One oscillator per channel, batched: ``y`` has shape (..., channels). Integrated by forward
    Euler. ``coefficients(t)`` returns the learned coefficients in the absolute time frame of
    eq_Kernel (rotated by the phase offset phi - Omega t), so they can be compared with
    :func:`tfs_fit`; ``omega`` is the learned frequency. The defaults K = 2, eta = 2 lock onto
    a unit-amplitude signal at ~3 rad/s from a 20 % frequency error within ~10 s at dt = 1 ms
    (K = 20, as in Gams et al., kept the frequency wandering for that signal); K = 0 is the
    fixed-frequency Fourier linear combiner.
    """

    def __init__(
        self, shape: tuple[int, ...], n_harmonics: int, omega0: float, coupling: float = 2.0, learning_rate: float = 2.0
    ):
        if not (omega0 > 0 and coupling >= 0 and learning_rate > 0):
            raise ValueError(
                f"omega0 and learning_rate must be > 0 and coupling >= 0, got {omega0}, {coupling}, {learning_rate}"
            )
        self.n, self.K, self.eta = n_harmonics, coupling, learning_rate
        self.phi = torch.zeros(shape, dtype=torch.float64)
        self.omega = torch.full(shape, float(omega0), dtype=torch.float64)
        self.alpha = torch.zeros(*shape, n_harmonics + 1, dtype=torch.float64)
        self.beta = torch.zeros(*shape, n_harmonics, dtype=torch.float64)

    def step(self, y: torch.Tensor, dt: float) -> torch.Tensor:
        """Advance by dt with the sample y; returns the current estimate y-hat (before the update)."""
        y_hat, self.phi, self.omega, self.alpha, self.beta = afo_step(
            self.phi, self.omega, self.alpha, self.beta, y, dt, self.K, self.eta
        )
        return y_hat

    def coefficients(self, t) -> torch.Tensor:
        """(..., channels, 2n+1) in the absolute frame: y-hat(t') ~ C Phi_Omega(t') near t' = t."""
        return afo_coefficients(self.phi, self.omega, self.alpha, self.beta, t)


def afo_step(phi, omega, alpha, beta, y, dt: float, coupling: float, learning_rate: float):
    """One forward-Euler step of the oscillator above: (y_hat, phi, omega, alpha, beta) after it.

    ``phi`` and ``omega`` have the channels of ``y`` or a single one shared by all channels
    (a multi-joint reference has one fundamental frequency)."""
    k = torch.arange(1, beta.shape[-1] + 1, dtype=phi.dtype)
    kphi = phi.unsqueeze(-1) * k
    c, s = torch.cos(kphi), torch.sin(kphi)
    y_hat = 0.5 * alpha[..., 0] + (alpha[..., 1:] * c).sum(-1) + (beta * s).sum(-1)
    e = y - y_hat
    pull = coupling * e * torch.sin(phi)
    if pull.shape[-1] != phi.shape[-1]:  # one phase shared by all channels: their pulls add up
        pull = pull.sum(-1, keepdim=True)
    ee = e.unsqueeze(-1)
    alpha = alpha + dt * learning_rate * torch.cat([2 * ee, ee * c], -1)  # d(alpha_0 / 2) = eta e
    beta = beta + dt * learning_rate * ee * s
    return y_hat, phi + dt * (omega - pull), omega - dt * pull, alpha, beta


def afo_coefficients(phi, omega, alpha, beta, t) -> torch.Tensor:
    """The oscillator's series in the absolute frame of eq_Kernel at time t (broadcastable to phi)."""
    k = torch.arange(1, beta.shape[-1] + 1, dtype=phi.dtype)
    offset = (phi - omega * t).unsqueeze(-1) * k  # k (phi - Omega t)
    c, s = torch.cos(offset), torch.sin(offset)
    a, b = alpha[..., 1:], beta
    # a cos(k(Omega t + d)) + b sin(k(Omega t + d)) = (a c + b s) cos(k Omega t) + (b c - a s) sin(k Omega t)
    return torch.cat([alpha[..., :1], a * c + b * s, b * c - a * s], -1)


def pad_harmonics(C: torch.Tensor, n: int) -> torch.Tensor:
    """Coefficients (..., 2m+1) -> (..., 2n+1) with zeros for the missing harmonics (n >= m)."""
    m = (C.shape[-1] - 1) // 2
    if n < m:
        raise ValueError(f"cannot pad {m} harmonics down to {n}")
    out = torch.zeros(*C.shape[:-1], 2 * n + 1, dtype=C.dtype)
    out[..., 0] = C[..., 0]
    out[..., 1 : m + 1] = C[..., 1 : m + 1]
    out[..., n + 1 : n + 1 + m] = C[..., m + 1 :]
    return out
