"""The generator and its Jacobian in z, compiled per plant (numba, float32 as the torch generator).

At a few plants the torch forward-mode pass of :meth:`metarl.modules.cgan.CGAN.generate_with_jacobian`
is ~25 small tensor operations, most of their cost dispatch, not the 0.4 M multiply-adds; this
kernel does the same passes per plant, from the generator's layers packed into one record
(:func:`pack_generator`, one numba type whatever the widths). Both compute in float32, in different
orders: they agree to float32 rounding (tested), not bit for bit
(:class:`metarl.loop.fused.generator.CompiledCGAN` chooses one of them per batch size, so that a batch
and its plants alone share the path). The fused loop calls :func:`generator_plant` at each refresh.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from metarl.loop.fused.law_kernels import FAST
from metarl.modules.cgan import GeneratorConstants


class PackedGenerator(NamedTuple):
    """The generator [Linear, LeakyReLU] * L + Linear and its de-standardisation, flat (float32 copies)."""

    weights: np.ndarray
    """every layer's weight transposed, (in, out) row-major, one after another (the kernel's inner loops run over a
    layer's outputs: they vectorise without reassociating any sum, so the sums keep one order, compiled or cached)"""
    biases: np.ndarray
    """every layer's bias, one after another"""
    dims: np.ndarray
    """(L + 2,) int64: the input width, then each layer's output width"""
    slope: float
    """the LeakyReLU's negative slope"""
    std: np.ndarray
    """(d_out,) the target's standard deviation"""
    mean: np.ndarray
    """(d_out,) the target's mean"""


def pack_generator(constants: GeneratorConstants) -> PackedGenerator:
    """The layers of ``CGAN.kernel_constants()`` in one record."""
    dims = [constants.weights[0].shape[1]] + [W.shape[0] for W in constants.weights]
    return PackedGenerator(
        np.concatenate([np.asarray(W).T.ravel() for W in constants.weights]).astype(np.float32),
        np.concatenate(constants.biases).astype(np.float32),
        np.array(dims, dtype=np.int64),
        float(constants.slope),
        np.ascontiguousarray(constants.target_std, dtype=np.float32),
        np.ascontiguousarray(constants.target_mean, dtype=np.float32),
    )


@njit(cache=True)
def generator_scratch(gen, lz):
    """The scratch arrays of :func:`generator_plant`: two activations and two tangent blocks of the widest layer."""
    width = 0
    for i in range(gen.dims.shape[0]):
        width = max(width, gen.dims[i])
    return (
        np.empty(width, np.float32),
        np.empty(width, np.float32),
        np.empty((lz, width), np.float32),
        np.empty((lz, width), np.float32),
    )


@njit(cache=True, fastmath=FAST)
def generator_plant(h0, lz, gen, out, jac, scratch):
    """The MLP on one input h0 (d_in,) = [z, label], float32, carrying the l_z tangents d/dz (forward
    mode): the de-standardised output into ``out`` (d_out,) and its Jacobian into ``jac`` (d_out, l_z),
    float64 (out * std + mean, tangents * std)."""
    h, hn, T, Tn = scratch
    s, one = np.float32(gen.slope), np.float32(1.0)
    n_layers = gen.dims.shape[0] - 1
    for c in range(gen.dims[0]):
        h[c] = h0[c]
    w0, b0 = 0, 0
    for i in range(n_layers):
        n_i, n_o = gen.dims[i], gen.dims[i + 1]
        Wt, bias = (
            gen.weights[w0 : w0 + n_o * n_i].reshape((n_i, n_o)),
            gen.biases[b0 : b0 + n_o],
        )  # this layer's views, W^T
        for o in range(n_o):  # hn = W h + b, each output's sum over c in order, vectorised over the outputs
            hn[o] = bias[o]
        for c in range(n_i):
            hc = h[c]
            for o in range(n_o):
                hn[o] += Wt[c, o] * hc
        for j in range(lz):
            if i == 0:  # d(W [z; label] + b)/dz_j = W[:, j]
                for o in range(n_o):
                    Tn[j, o] = Wt[j, o]
            else:
                for o in range(n_o):
                    Tn[j, o] = np.float32(0.0)
                for c in range(n_i):
                    tc = T[j, c]
                    for o in range(n_o):
                        Tn[j, o] += Wt[c, o] * tc
        if i < n_layers - 1:  # LeakyReLU: h * slope(h), its tangents likewise
            for o in range(n_o):
                g = one if hn[o] > 0 else s
                hn[o] = hn[o] * g
                for j in range(lz):
                    Tn[j, o] = Tn[j, o] * g
        h, hn = hn, h
        T, Tn = Tn, T
        w0, b0 = w0 + n_o * n_i, b0 + n_o
    for o in range(gen.dims[n_layers]):
        out[o] = np.float64(h[o] * gen.std[o] + gen.mean[o])
        for j in range(lz):
            jac[o, j] = np.float64(T[j, o] * gen.std[o])


@njit(cache=True)
def generator_with_tangents(h0, lz, gen):
    """:func:`generator_plant` for each row of h0 (B, d_in): the output (B, d_out) and its Jacobian (B, d_out, l_z)."""
    B, d_out = h0.shape[0], gen.dims[gen.dims.shape[0] - 1]
    out, jac = np.empty((B, d_out)), np.empty((B, d_out, lz))
    scratch = generator_scratch(gen, lz)
    for p in range(B):
        generator_plant(h0[p], lz, gen, out[p], jac[p], scratch)
    return out, jac
