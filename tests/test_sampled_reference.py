"""A reference known only as samples (metarl.envs.sampled_reference) and the FourierEncoder at the head of the chain:
the spline against the analytic reference, the offline fit against a known TFS, the env's observation and refusals, the
encoder's estimate in the closed loop against the designed description, the fused loop against the module chain on
the same samples, and the family check of the encoded reference against its settle time computed by hand."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from metarl import keys
from metarl.analysis.metrics import MetricsConfig
from metarl.data.family import reference_problems
from metarl.data.steady_state import SteadyStateDataConfig
from metarl.envs import RecordingConfig, TrackedReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.envs.reference import ReferenceConfig
from metarl.envs.reference_samples import ReferenceSamples
from metarl.envs.sampled_reference import SampledReference, fit_tfs, recorded_like
from metarl.fourier import from_offset_cos_sin, tfs_eval
from metarl.loop.controllers import GainsConfig, policy_chain
from metarl.loop.experiment import run_controller
from metarl.loop.fused.loop import resolve_engine
from metarl.modules.fourier_encoder import EncodedFamilyCheck, EncodedFamilyGuard, ReferenceOutsideFamily

PAPER = ReferenceConfig()
DESIGNED = from_offset_cos_sin(PAPER.offset, PAPER.cos, PAPER.sin)


def _recorded(rate=100.0, noise=0.0, drift=0.0, **kw) -> TrackedReferenceConfig:
    return TrackedReferenceConfig(recording=RecordingConfig(rate_hz=rate, noise=noise, drift=drift), **kw)


def test_the_spline_through_a_clean_recording_is_the_designed_reference_and_its_derivatives():
    """Against tfs_eval's analytic x_d, x_d_dot, x_d_ddot at 1 kHz between the 100 Hz samples."""
    t = torch.arange(0, 10.0, 1e-3, dtype=torch.float64)
    for knots, tol in ((0.1, (2e-6, 3e-5, 5e-4)), (0.0, (1e-9, 1e-8, 1e-6))):
        ref = SampledReference(recorded_like(PAPER, 10.0, 100.0), knots, DESIGNED, PAPER.omega, "test")
        for order in range(3):
            truth = tfs_eval(DESIGNED, t, PAPER.omega, order)
            rel = float((ref(t, order) - truth).norm() / truth.norm())
            assert rel < tol[order], (knots, order, rel)


def test_the_least_squares_spline_smooths_the_recorders_noise():
    """1 mrad of noise at 100 Hz: the spline with knots every 0.1 s keeps x_d within a fraction of the noise and
    x_d_ddot within 2 % of the analytic one (the spline through every sample: x_d_ddot off by more than 100 %)."""
    t = torch.arange(0, 20.0, 1e-3, dtype=torch.float64)
    samples = recorded_like(PAPER, 20.0, 100.0, noise=1e-3, seed=3)
    acc = tfs_eval(DESIGNED, t, PAPER.omega, 2)
    smooth = SampledReference(samples, 0.1, DESIGNED, PAPER.omega, "test")
    through = SampledReference(samples, 0.0, DESIGNED, PAPER.omega, "test")
    assert float((smooth(t) - tfs_eval(DESIGNED, t, PAPER.omega)).pow(2).mean().sqrt()) < 0.6e-3
    assert float((smooth(t, 2) - acc).norm() / acc.norm()) < 0.02
    assert float((through(t, 2) - acc).norm() / acc.norm()) > 1.0


def test_the_offline_fit_finds_a_references_frequency_and_coefficients():
    """A designed TFS at 1.3 x 2 pi with two harmonics, sampled at 50 Hz over 7 s: fit_tfs recovers both."""
    C = torch.tensor([[0.4, 0.3, -0.05, 0.1, 0.02], [-0.2, 0.0, 0.1, 0.6, 0.0]], dtype=torch.float64)
    omega = 1.3 * 2 * math.pi
    t = torch.arange(0, 7.0, 0.02, dtype=torch.float64)
    fit, w = fit_tfs(ReferenceSamples(t, tfs_eval(C, t, omega)), 2, 0.5)
    assert abs(w - omega) < 1e-6 and torch.allclose(fit, C, atol=1e-6)


def test_an_encoded_reference_publishes_no_description_and_a_designed_one_does():
    encoded = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, t_final=2.0, reference=_recorded(noise=1e-3, drift=0.05))
    )
    check_env_specs(encoded)
    obs = encoded.reset()
    assert encoded.encoded and keys.REF_COEFFS not in obs.keys(True) and keys.REF_OMEGA not in obs.keys(True)
    designed = TrackingEnv(
        TrackingEnvConfig(backend="torch", batch_size=2, t_final=2.0, reference=_recorded(source="designed"))
    )
    check_env_specs(designed)
    obs = designed.reset()
    torch.testing.assert_close(obs[keys.REF_COEFFS], DESIGNED.expand(2, -1, -1))  # the design the recording resamples
    # the designed reference, encoded: x_d as designed, the description withheld
    plain = TrackingEnv(
        TrackingEnvConfig(
            backend="torch", batch_size=1, t_final=2.0, reference=TrackedReferenceConfig(source="encoder")
        )
    )
    assert plain.encoded and keys.REF_COEFFS not in plain.reset().keys(True)


def test_a_file_of_samples_is_tracked_and_a_bad_one_refused_before_work(tmp_path):
    t = np.arange(0, 3.0 + 1e-9, 0.01)
    q = tfs_eval(DESIGNED, torch.from_numpy(t), PAPER.omega).numpy()
    path = tmp_path / "ref.csv"
    path.write_text("t,q1,q2\n" + "\n".join(f"{a},{b},{c}" for a, (b, c) in zip(t, q)))
    env = TrackingEnv(
        TrackingEnvConfig(
            backend="torch", batch_size=1, t_final=3.0, reference=TrackedReferenceConfig(samples=str(path))
        )
    )
    assert env.encoded
    obs = env.reset()
    torch.testing.assert_close(obs[keys.REF_POS][0], DESIGNED[:, 0] / 2 + DESIGNED[:, 1], atol=1e-6, rtol=0)  # x_d(0)
    torch.testing.assert_close(env.reference.coeffs, DESIGNED, atol=1e-5, rtol=0)  # the file's offline fit
    with pytest.raises(ValueError, match=r"ref.csv: the samples span 3 s, the episode runs to t_final = 5 s"):
        TrackingEnv(
            TrackingEnvConfig(backend="torch", t_final=5.0, reference=TrackedReferenceConfig(samples=str(path)))
        )
    with pytest.raises(ValueError, match="knot_spacing = 0.01 s is below twice the samples' largest gap"):
        TrackingEnv(
            TrackingEnvConfig(
                backend="torch", t_final=3.0, reference=TrackedReferenceConfig(samples=str(path), knot_spacing=0.01)
            )
        )
    with pytest.raises(ValueError, match="every plant's: give it or plant_references"):
        TrackingEnv(
            TrackingEnvConfig(
                backend="torch",
                batch_size=1,
                t_final=3.0,
                reference=TrackedReferenceConfig(samples=str(path)),
                plant_references=[PAPER],
            )
        )
    with pytest.raises(FileNotFoundError, match="no reference samples at"):
        TrackingEnv(
            TrackingEnvConfig(
                backend="torch", t_final=3.0, reference=TrackedReferenceConfig(samples=str(tmp_path / "nope.csv"))
            )
        )
    with pytest.raises(ValueError, match="unknown reference.source 'planner'"):
        TrackedReferenceConfig(source="planner")
    with pytest.raises(ValueError, match="not both"):
        _recorded(samples=str(path))


def test_the_chain_encodes_the_reference_only_for_controllers_that_read_it(checkpoint):
    env = TrackingEnv(TrackingEnvConfig(backend="torch", batch_size=2, t_final=2.0, reference=_recorded()))
    gains = GainsConfig(cgan_checkpoint=str(checkpoint))
    cgan_chain, state = policy_chain("cgan_z0", env, gains)
    assert keys.REF_COEFFS in cgan_chain.module[0].out_keys and ("encoder", "phi") in state
    rise_chain, state = policy_chain("rise", env, gains)
    assert not any(keys.REF_COEFFS in m.out_keys for m in rise_chain.module) and ("encoder", "phi") not in state
    with pytest.raises(ValueError, match="FourierEncoder of an encoded reference .* runs in the module chain only"):
        resolve_engine("fused", "cgan_z0", env, gains)
    assert (
        resolve_engine("auto", "cgan_z0", env, gains) == "modules"
        and resolve_engine("auto", "rise", env, gains) == "fused"
    )


def test_the_encoders_estimate_in_the_closed_loop_converges_to_the_designed_description(checkpoint):
    """cgan_z0 on a clean 100 Hz recording: the logged (C_xd, omega) the CGAN read is the designed one within 2 % after
    12 s."""
    env_cfg = TrackingEnvConfig(
        backend="torch", batch_size=2, t_final=12.0, reference=_recorded(), on_divergence="hold"
    )
    log, _ = run_controller(
        "cgan_z0",
        env_cfg,
        GainsConfig(cgan_checkpoint=str(checkpoint)),
        MetricsConfig(),
        progress=False,
        engine="modules",
    )
    coeffs, omega = log[keys.REF_COEFFS][:, -1], log[keys.REF_OMEGA][:, -1, 0]
    assert float((coeffs - DESIGNED).flatten(1).norm(dim=-1).max() / DESIGNED.norm()) < 0.02
    torch.testing.assert_close(omega, torch.full((2,), PAPER.omega, dtype=torch.float64), atol=0.01, rtol=0)


@pytest.mark.parametrize("controller", ["rise", "oracle"])
def test_the_fused_loop_on_a_sampled_reference_equals_the_module_chain(controller):
    env_cfg = TrackingEnvConfig(
        backend="torch",
        batch_size=3,
        t_final=3.0,
        uncertainty_pct=30.0,
        seed=2,
        reference=_recorded(noise=1e-3, drift=0.05),
    )
    logs = {
        e: run_controller(controller, env_cfg, GainsConfig(), MetricsConfig(), progress=False, engine=e)[0]
        for e in ("modules", "fused")
    }
    torch.testing.assert_close(logs["fused"][keys.POS], logs["modules"][keys.POS], atol=1e-9, rtol=0)


def _settled_guard_run(C: torch.Tensor, dt=1e-3, seconds=6.0):
    """The guard fed x_d = C Phi(t) exactly (its prediction error 0): the running error decays as (1 - dt / T)^k."""
    data = SteadyStateDataConfig()
    guard = EncodedFamilyGuard(
        EncodedFamilyCheck(settle_tol=0.02, every_s=0.1),
        lambda c, w: reference_problems(c, w, data, 2),
        dt,
        PAPER.omega,
    )
    err = torch.ones(1, 1, dtype=torch.float64)
    omega = torch.full((1, 1), PAPER.omega, dtype=torch.float64)
    for k in range(int(seconds / dt)):
        t = torch.full((1, 1), k * dt, dtype=torch.float64)
        x_d = tfs_eval(C, t[:, 0], PAPER.omega)
        err = guard(t, x_d, C.unsqueeze(0), omega, err)
    return err


def test_the_family_check_of_an_encoded_reference_waits_for_it_to_settle_then_refuses_one_outside(caplog):
    period = 2 * math.pi / PAPER.omega
    settle = period * math.log(1 / 0.02)  # (1 - dt / T)^k <= 0.02: k dt ~ T ln 50 = 3.91 s
    first_check = math.ceil(settle / 0.1 + 1e-9) * 0.1
    outside = DESIGNED.clone()
    outside[1, 2] = 3.0  # joint 2's sine amplitude far beyond the data's range
    with caplog.at_level(logging.WARNING, logger="metarl.modules.fourier_encoder"):
        with pytest.raises(
            ReferenceOutsideFamily, match=r"t = (\d+\.\d+) s: plant 0's encoded reference \(settled\) lies outside"
        ) as err:
            _settled_guard_run(outside)
    assert abs(err.value.t - first_check) <= 0.1 + 1e-9, (err.value.t, first_check)
    assert "has not settled on 1 of 1 plants" in caplog.text
    assert float(_settled_guard_run(DESIGNED)[0, 0]) < 0.02  # inside the family: runs to the end
