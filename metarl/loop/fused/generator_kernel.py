"""The generator and its Jacobian in z, compiled per plant (numba, float32 as the torch generator).

At B = 1 the torch forward-mode pass of :meth:`metarl.modules.cgan.CGAN.generate_with_jacobian`
is ~25 small tensor operations, most of their cost dispatch, not the 0.4 M multiply-adds; this
kernel does the same passes per plant in one call, from the generator's
:meth:`~metarl.modules.cgan.CGAN.kernel_constants`. Both compute in float32, in different orders:
they agree to float32 rounding (tested), not bit for bit (:class:`metarl.loop.fused.compiled.CompiledCGAN`
chooses one of them per batch size, so that a batch and its plants alone share the path).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from metarl.loop.fused.law_kernels import FAST


@njit(cache=True, fastmath=FAST)
def generator_with_tangents(h0, lz, weights, biases, slope, std, mean):
    """The MLP [Linear, LeakyReLU(slope)] * L + Linear on the inputs h0 (B, d_in) = [z, label], float32,
    carrying the l_z tangents d/dz (forward mode). Returns the de-standardised output (B, d_out) and its
    Jacobian (B, d_out, l_z), float64 (out * std + mean, tangents * std)."""
    B = h0.shape[0]
    n_layers = len(weights)
    d_out = weights[n_layers - 1].shape[0]
    out, jac = np.empty((B, d_out)), np.empty((B, d_out, lz))
    width = 0
    for i in range(n_layers):
        width = max(width, weights[i].shape[0])
    h, hn = np.empty(width, np.float32), np.empty(width, np.float32)
    T, Tn = np.empty((lz, width), np.float32), np.empty((lz, width), np.float32)
    s = np.float32(slope)
    one = np.float32(1.0)
    for p in range(B):
        d_in = h0.shape[1]
        for c in range(d_in):
            h[c] = h0[p, c]
        for i in range(n_layers):
            W, bias = weights[i], biases[i]
            n_o, n_i = W.shape
            for o in range(n_o):
                acc = bias[o]
                for c in range(n_i):
                    acc += W[o, c] * h[c]
                hn[o] = acc
                for j in range(lz):
                    if i == 0:  # d(W [z; label] + b)/dz_j = W[:, j]
                        Tn[j, o] = W[o, j]
                    else:
                        t = np.float32(0.0)
                        for c in range(n_i):
                            t += W[o, c] * T[j, c]
                        Tn[j, o] = t
            if i < n_layers - 1:  # LeakyReLU: h * slope(h), its tangents likewise
                for o in range(n_o):
                    g = one if hn[o] > 0 else s
                    hn[o] = hn[o] * g
                    for j in range(lz):
                        Tn[j, o] = Tn[j, o] * g
            h, hn = hn, h
            T, Tn = Tn, T
        for o in range(d_out):
            out[p, o] = np.float64(h[o] * std[o] + mean[o])
            for j in range(lz):
                jac[p, o, j] = np.float64(T[j, o] * std[o])
    return out, jac
