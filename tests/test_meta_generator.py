"""The generator trained for adaptation (metarl.training.meta_generator): its differentiable closed loop against the
module chain and against finite differences, its cache, and the direct controller running it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from metarl import keys
from metarl.envs import TrackingEnv
from metarl.loop.controllers import GainsConfig, make_closed_loop
from metarl.loop.rollout import run_closed_loop
from metarl.modules.latent_window import LatentAdaptationConfig
from metarl.modules.meta_generator_config import MetaGeneratorConfig
from metarl.modules.rise import RISEConfig
from metarl.training.cgan import load_cgan, stored_data_config
from metarl.training.meta_generator import closed_loop_cost, draw_rollouts, ensure_meta_generator, meta_generator_path

LAW = LatentAdaptationConfig(law="tracking", start=0.0, tracking_gain=1.0)
SMALL = MetaGeneratorConfig(
    steps=4, plants=2, horizon=0.3, validate_every=2, validation_plants=2, cgan_batch=32, lr=3e-3
)


def _env_config(checkpoint, n=3, horizon=0.6, dt=1e-3):
    _, meta = load_cgan(checkpoint)
    return draw_rollouts(stored_data_config(meta), dataclasses.replace(SMALL, horizon=horizon, control_dt=dt), n, 5)


def test_the_differentiable_closed_loop_is_the_module_chain(checkpoint):
    """closed_loop_cost (no grad) against direct's module chain on the same plants, references and payload: x, z and u,
    and its IAE against the chain's log's int |x - x_d|_1 dt. To the float32 generator's rounding: a z that differs by
    1e-16 can round to another float32 input (measured: x 1e-9, z 6e-7 over 1 s)."""
    cgan, _ = load_cgan(checkpoint)
    cfg, rise = _env_config(checkpoint), RISEConfig(k=70.0)
    gains = GainsConfig(rise=rise, cgan_checkpoint=str(checkpoint), direct=LAW, generator_refresh=10)
    chain = run_closed_loop(*make_closed_loop("direct", TrackingEnv(cfg), gains), progress=False)
    with torch.no_grad():
        iae, traj = closed_loop_cost(cgan, TrackingEnv(cfg), rise, LAW, 10)
    for key, ours in ((keys.POS, traj["x"]), (keys.LATENT_Z, traj["z"]), (keys.ACTION, traj["u"])):
        x = chain.get(key)
        torch.testing.assert_close(ours, x, rtol=0, atol=1e-5 * float(x.abs().max()), msg=lambda m: f"{key}: {m}")
    iae_chain = (chain.get(keys.POS) - chain.get(keys.REF_POS)).abs().sum(-1).sum(-1) * cfg.control_dt
    torch.testing.assert_close(iae, iae_chain, rtol=1e-6, atol=0)
    assert float(traj["z"][:, -1].abs().max()) > 1e-3  # z adapted


def test_the_gradient_through_the_closed_loop_matches_finite_differences(checkpoint):
    """d IAE / d b (a bias of the generator's last layer, through the feedforward, the tracking law's z and the plant)
    by autograd against a central difference of the closed loop's IAE."""
    cgan, _ = load_cgan(checkpoint)
    cfg, rise = _env_config(checkpoint, n=2, horizon=0.4), RISEConfig(k=20.0)
    bias = cgan.generator[-1].bias
    iae, _ = closed_loop_cost(cgan, TrackingEnv(cfg), rise, LAW, 10)
    (grad,) = torch.autograd.grad(iae.sum(), bias)
    for i in (0, int(grad.abs().argmax())):
        h = 1e-2
        costs = []
        for sign in (1, -1):
            with torch.no_grad():
                bias[i] += sign * h
                costs.append(float(closed_loop_cost(cgan, TrackingEnv(cfg), rise, LAW, 10)[0].sum()))
                bias[i] -= sign * h
        fd = (costs[0] - costs[1]) / (2 * h)
        assert abs(float(grad[i]) - fd) <= 0.03 * abs(fd) + 1e-6, (i, float(grad[i]), fd)


def test_meta_generator_is_trained_once_cached_and_run_by_direct(checkpoint, tmp_path, caplog):
    import shutil

    path = tmp_path / "cgan.pt"
    shutil.copy(checkpoint, path)
    _, meta = load_cgan(path)
    data_cfg = stored_data_config(meta)
    out = ensure_meta_generator(path, data_cfg, LAW, SMALL, progress=False)
    assert out == meta_generator_path(path, data_cfg, LAW, SMALL) and out.parent == path.parent
    tuned, tuned_meta = load_cgan(out)
    assert tuned_meta["meta_training"]["config"]["steps"] == 4
    stamp = out.stat().st_mtime_ns
    assert (
        ensure_meta_generator(path, data_cfg, LAW, SMALL, progress=False) == out and out.stat().st_mtime_ns == stamp
    )  # loaded, not retrained
    other = meta_generator_path(path, data_cfg, dataclasses.replace(LAW, tracking_gain=2.0), SMALL)
    assert other != out  # keyed by the law's settings
    # the kept generator is the one with the best validation IAE: a changed one where a step improved on the CGAN's
    history = torch.load(out, weights_only=True)["history"]
    improved = float(history["best_val_iae"]) < float(history["reference_val_iae"])
    original, _ = load_cgan(path)
    changed = any(not torch.equal(a, b) for a, b in zip(tuned.generator.parameters(), original.generator.parameters()))
    assert changed == improved
    # direct with generator=meta runs the cached file's generator (made to differ here, so that it shows)
    from metarl.io import atomic_save

    ckpt = torch.load(out, weights_only=True)
    last = [k for k in ckpt["model"] if k.startswith("generator.") and k.endswith(".bias")][-1]
    ckpt["model"][last] = ckpt["model"][last] + 0.5
    atomic_save(ckpt, out)
    tuned, _ = load_cgan(out)
    cfg = _env_config(path, n=1, horizon=0.2)
    runs = {}
    for generator in ("cgan", "meta"):
        gains = GainsConfig(cgan_checkpoint=str(path), direct=dataclasses.replace(LAW, generator=generator, meta=SMALL))
        runs[generator] = run_closed_loop(*make_closed_loop("direct", TrackingEnv(cfg), gains), progress=False)
    with torch.no_grad():
        _, traj = closed_loop_cost(tuned, TrackingEnv(cfg), GainsConfig().rise, LAW, 10)
    torch.testing.assert_close(runs["meta"].get(keys.POS), traj["x"], rtol=0, atol=1e-6)
    assert float((runs["meta"].get(keys.FF_U) - runs["cgan"].get(keys.FF_U)).abs().max()) > 1e-3


@pytest.mark.parametrize(
    "field,value",
    [
        ("steps", 0),
        ("lr", 0.0),
        ("horizon", float("nan")),
        ("rise_k", []),
        ("cgan_weight", -1.0),
        ("control_dt", -1e-3),
    ],
)
def test_impossible_meta_generator_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=f"^{field} "):
        MetaGeneratorConfig(**{field: value})
    with pytest.raises(ValueError, match="^generator "):
        LatentAdaptationConfig(generator="gan")
