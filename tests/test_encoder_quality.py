"""The FourierEncoder on a reference known only as samples (metarl.analysis.encoder_quality), against the designed
one."""

from __future__ import annotations

import math

import torch

from metarl.analysis.encoder_quality import (
    amplitude_error,
    coefficient_error,
    encode_samples,
    true_omega,
)
from metarl.envs.reference import ReferenceConfig, TFSReference
from metarl.envs.sampled_reference import recorded_like
from metarl.fourier import from_offset_cos_sin
from metarl.modules.fourier_encoder import FourierEncoderConfig

REF = ReferenceConfig()
DESIGNED = from_offset_cos_sin(REF.offset, REF.cos, REF.sin)


def test_recorded_like_without_noise_or_drift_is_the_designed_reference_at_its_samples():
    s = recorded_like(REF, 3.0, rate=100.0)
    assert s.t.shape == (301,) and float(s.t[-1]) == 3.0
    torch.testing.assert_close(s.q_d, TFSReference(REF, 2)(s.t), rtol=0, atol=1e-12)  # the env's own evaluation
    noisy = recorded_like(REF, 3.0, rate=100.0, noise=1e-3, seed=4)
    assert 0.7e-3 < float((noisy.q_d - s.q_d).std()) < 1.3e-3


def test_the_encoder_finds_the_designed_description_from_100_hz_samples():
    out = encode_samples(recorded_like(REF, 20.0, rate=100.0), FourierEncoderConfig(omega0=0.9 * 2 * math.pi), 1e-3)
    assert abs(float(out["omega"][-1]) - 2 * math.pi) < 5e-3
    assert (
        float(coefficient_error(out["coeffs"], DESIGNED)[-1]) < 0.02
        and float(amplitude_error(out["coeffs"], DESIGNED)[-1]) < 0.02
    )
    assert float(amplitude_error(out["coeffs"], DESIGNED)[100]) > 0.2  # it starts far (the check can fail)


def test_a_drifting_frequency_is_followed_and_the_phase_free_error_ignores_the_phase():
    out = encode_samples(
        recorded_like(REF, 20.0, rate=100.0, drift=0.05), FourierEncoderConfig(omega0=0.9 * 2 * math.pi), 1e-3
    )
    w = float(true_omega(out["t"][-1:], REF.omega, 0.05, 20.0))
    assert abs(float(out["omega"][-1]) - w) / w < 0.01
    shifted = DESIGNED.clone()  # the designed reference a quarter period later: the same offsets and magnitudes
    a, b = shifted[:, 1].clone(), shifted[:, 2].clone()
    shifted[:, 1], shifted[:, 2] = b, -a
    assert (
        float(amplitude_error(shifted[None], DESIGNED)[0]) < 1e-12
        and float(coefficient_error(shifted[None], DESIGNED)[0]) > 0.5
    )
