"""A generator trained for adaptation: the CGAN's generator fine-tuned through the adaptive closed loop.

Control-oriented meta-learning (Richards, Azizan, Slotine & Pavone, RSS 2021 / IJRR 2023; their
spenrich/Control-Oriented-Meta-Learning, pfar/train_ours.py): the features an adaptive law adapts are trained by
back-propagating the tracking cost through the whole closed loop and the adaptation state, so that the law adapts well,
not only so that the features fit a regression target. Here the features are the generator's: the loop is RISE (eq17) +
Phi^T Gen(C_xd, z(t)) (eq16, AdaptiveCGANPolicy's first-order hold between refreshes) on the analytic plant, with z(t)
under the tracking law (metarl.modules.latent_tracking), and :func:`closed_loop_cost` is that loop written with the
modules' own torch forms so that autograd runs through it (tests/test_meta_generator.py: equal to the module chain).

Each Adam step runs ``plants`` plants drawn from the CGAN's family (its data's nominal and +-uncertainty), each on a
reference drawn within the CGAN's ranges, from x(0) = x_d(0) at rest and z(0) = 0, over ``horizon`` seconds with a
payload step half-way (m1 or m2 by +U(0, load_frac_max)), under RISE's k cycled over ``rise_k``. The loss is eq5.1's
tracking cost (IAE, Q = I), relative to the unchanged generator's on the validation set, plus ``cgan_weight`` x the
CGAN's own generator loss (adversarial and reconstruction, CGANLoss) on its D1 data, with the discriminator stepped on
its loss as in training: the discriminator, and the fault detector on it, keep judging the changed generator. Every
``validate_every`` steps the validation plants (a fixed draw of their own) are run; the generator with the best
validation IAE is kept (CoML's rule). The plants, references and events are drawn from a seed of their own, never the
benchmark's populations.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from metarl.data.family import draw_references
from metarl.data.steady_state import make_steady_state_data, pad_harmonics
from metarl.envs import TrackingEnv, TrackingEnvConfig
from metarl.envs.events import EventsConfig
from metarl.io import atomic_save, cached, file_hash, load_artefact, settings_hash
from metarl.modules.cgan import CGAN
from metarl.modules.cgan_policy import AdaptiveCGANPolicy
from metarl.modules.error import FilteredError
from metarl.modules.latent_tracking import TrackingLatentUpdate, tracking_gain
from metarl.modules.meta_generator_config import MetaGeneratorConfig
from metarl.modules.rise import RISE, RISEConfig
from metarl.training.cgan import CHECKPOINT_KEYS, load_cgan
from metarl.training.cgan_loss import CGANLoss

log = logging.getLogger(__name__)
LOAD_PARAMS = ("m1", "m2")


def closed_loop_cost(
    cgan: CGAN, env: TrackingEnv, rise_cfg: RISEConfig, law_cfg, refresh_every: int, z_init: torch.Tensor | None = None
) -> tuple[torch.Tensor, dict]:
    """The closed loop of ``direct`` under a tracking law on ``env`` (torch backend, no sensor, actuator, disturbance or
    fault) as differentiable torch: (IAE (B,) = int |x - x_d|_1 dt over the episode, eq5.1 with Q = I; the trajectory
    {"x", "z", "u"} (B, T, .)). The same equations and order as the module chain (error -> LatentSource ->
    AdaptiveCGANPolicy -> RISE -> TrackingLatentUpdate -> the plant's semi-implicit Euler), the modules' own forms."""
    c = env.cfg
    if (
        c.backend != "torch"
        or env.sensor is not None
        or env.actuator is not None
        or c.events.disturbance
        or env.fault.active_kind
    ):
        raise ValueError(
            "closed_loop_cost runs the torch backend without a sensor, an actuator, a disturbance or a fault"
        )
    env.reset()
    plant, B, n, T, dt, S = env.plant, env.batch_size[0], env.plant.n_dof, env.n_steps, env.dt, c.substeps
    tables = env.kernel_tables()
    if tables.ref.shape[0]:
        ref = torch.from_numpy(tables.ref).unsqueeze(0).expand(B, -1, -1, -1)  # (B, T + 1, 3, n)
    else:
        ref = torch.einsum("bnk,trk->btrn", torch.from_numpy(tables.coeffs), torch.from_numpy(tables.phi))
    p_pre = plant.prepare(env.params)
    p_post = plant.prepare(env.events.loaded(env.params)) if tables.load_step >= 0 else p_pre
    lz = cgan.cfg.latent_dim
    z = torch.zeros(B, lz, dtype=torch.float64) if z_init is None else z_init.to(torch.float64)
    error, rise = FilteredError(rise_cfg.lambda0, rise_cfg.lambda1), RISE(rise_cfg, dt)
    policy = AdaptiveCGANPolicy(cgan, dt, refresh_every)
    law = TrackingLatentUpdate(law_cfg, cgan, z, dt, float(env.reference.omega))
    x_coeffs = env.reference.coeffs.expand(B, -1, -1)
    x_coeffs = (
        x_coeffs if x_coeffs.shape[-1] == 2 * cgan.n_x + 1 else pad_harmonics(x_coeffs, cgan.n_x)
    )  # the generator's label
    omega = torch.full((B,), float(env.reference.omega), dtype=torch.float64)
    om = omega.unsqueeze(-1)
    q, qd = env.backend.q.clone(), env.backend.qd.clone()
    integral, u0 = torch.zeros(B, n, dtype=torch.float64), torch.zeros(B, n, dtype=torch.float64)
    first = torch.ones(B, 1, dtype=torch.bool)
    h = dt / S
    iae = torch.zeros(B, dtype=torch.float64)
    xs, zs, us = [], [], []
    for k in range(T):
        t = torch.full((B, 1), k * dt, dtype=torch.float64)
        xd, xd_dot = ref[:, k, 0], ref[:, k, 1]
        e = error(q, qd, xd, xd_dot)
        if k % refresh_every == 0:  # AdaptiveCGANPolicy.refresh, with autograd
            c_hold, j_hold = cgan.generate_with_jacobian(z, x_coeffs, omega)
            z_hold = z
            if k == 0:
                gain = tracking_gain(law_cfg, j_hold)
        _, u_ff, du_dz = policy.held_output(t, om, c_hold, j_hold, z, z_hold)
        _, act, integral, u0 = rise(e, first if k == 0 else ~first, integral, u0, u_ff)
        iae = iae + dt * (q - xd).abs().sum(-1)
        xs.append(q), zs.append(z), us.append(act)
        z, _, _ = law.step(t, z, e, du_dz, gain)
        p = p_post if 0 <= tables.load_step <= k else p_pre
        for _ in range(S):
            qdd = plant.forward_dynamics(q, qd, act, p)
            qd = qd + h * qdd
            q = q + h * qd
    return iae, {"x": torch.stack(xs, 1), "z": torch.stack(zs, 1), "u": torch.stack(us, 1)}


def draw_rollouts(data_cfg, cfg: MetaGeneratorConfig, n: int, seed: int) -> TrackingEnvConfig:
    """``n`` plants of the CGAN's family (its data's nominal and uncertainty) with references within its ranges and a
    payload at half the horizon, from ``seed``: a TrackingEnvConfig (torch backend, x(0) = x_d(0) at rest)."""
    g = torch.Generator().manual_seed(seed)
    which = LOAD_PARAMS[int(torch.randint(len(LOAD_PARAMS), (1,), generator=g))]
    frac = float(torch.rand(1, generator=g, dtype=torch.float64)) * cfg.load_frac_max
    refs = draw_references(data_cfg.trajectories, n, 2, 2 * math.pi, seed)
    return TrackingEnvConfig(
        plant="manipulator2dof",
        backend="torch",
        batch_size=n,
        params=dict(data_cfg.params),
        uncertainty_pct=data_cfg.uncertainty_pct,
        seed=seed,
        control_dt=cfg.control_dt,
        t_final=cfg.horizon,
        x0_on_reference=True,
        plant_references=refs,
        events=EventsConfig(load_time=cfg.horizon / 2, load_frac=frac, load_param=which),
        on_divergence="hold",
    )


def meta_train_generator(
    cgan: CGAN, data_cfg, law_cfg, cfg: MetaGeneratorConfig, train_meta: dict | None = None, progress: bool = True
) -> tuple[CGAN, dict]:
    """A copy of ``cgan`` with its generator (and discriminator) fine-tuned as the module docstring says, and the
    learning curve {"step", "train_iae", "val_step", "val_iae", "loss_generator", "d_real", "d_fake", "seconds"}."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the rollouts' tensors are (plants, 2): intra-op threads only synchronise them
    try:
        return _meta_train(cgan, data_cfg, law_cfg, cfg, train_meta or {}, progress)
    finally:
        torch.set_num_threads(threads)


def _meta_train(
    cgan: CGAN, data_cfg, law_cfg, cfg: MetaGeneratorConfig, train_meta: dict, progress: bool
) -> tuple[CGAN, dict]:
    torch.manual_seed(cfg.seed)
    tuned = copy.deepcopy(cgan).train()
    data = make_steady_state_data(data_cfg)
    rng = torch.Generator().manual_seed(cfg.seed)
    # the CGAN's own losses, weighted as its training weighted them (its checkpoint's "train" settings)
    loss_fn = CGANLoss(
        tuned,
        rng,
        float(train_meta.get("r1_gamma", 0.0)),
        float(train_meta.get("reconstruction_weight", 0.0)),
        float(train_meta.get("kl_weight", 0.0)),
    )
    g_params = list(tuned.generator.parameters())
    opt_g = torch.optim.Adam(g_params, lr=cfg.lr)
    opt_d = torch.optim.Adam(tuned.discriminator.parameters(), lr=cfg.lr)
    val_env = TrackingEnv(draw_rollouts(data_cfg, cfg, cfg.validation_plants, cfg.seed + 1))

    def validate(model) -> float:
        model.eval()
        with torch.no_grad():
            costs = [
                closed_loop_cost(model, val_env, RISEConfig(k=k), law_cfg, cfg.refresh_every)[0] for k in cfg.rise_k
            ]
        model.train()
        return float(torch.cat(costs).mean())

    reference_iae = validate(tuned)
    best, best_state = reference_iae, copy.deepcopy(tuned.state_dict())
    curve = {
        "step": [],
        "train_iae": [],
        "loss_generator": [],
        "d_real": [],
        "d_fake": [],
        "val_step": [0],
        "val_iae": [reference_iae],
    }
    started = time.perf_counter()
    n = data.batch_size[0]
    for step in tqdm(range(cfg.steps), desc="meta-training the generator", disable=not progress, mininterval=1.0):
        env = TrackingEnv(draw_rollouts(data_cfg, cfg, cfg.plants, cfg.seed + 2 + step))
        k = cfg.rise_k[step % len(cfg.rise_k)]
        iae, _ = closed_loop_cost(tuned, env, RISEConfig(k=k), law_cfg, cfg.refresh_every)
        out = loss_fn(data[torch.randint(n, (cfg.cgan_batch,), generator=rng)])
        if step == 0:
            reference_gan = float(out["loss_generator"].detach())  # both terms relative to their start
        loss = iae.mean() / reference_iae + cfg.cgan_weight * out["loss_generator"] / reference_gan
        if not torch.isfinite(loss):
            raise FloatingPointError(f"meta-training diverged at step {step}: loss {float(loss)}")
        opt_g.zero_grad()
        loss.backward(inputs=g_params)
        opt_g.step()
        opt_d.zero_grad()
        out["loss_discriminator"].backward(inputs=list(tuned.discriminator.parameters()))
        opt_d.step()
        curve["step"].append(step + 1)
        curve["train_iae"].append(float(iae.mean().detach()))
        for key in ("loss_generator", "d_real", "d_fake"):
            curve[key].append(float(out[key].detach()))
        if (step + 1) % cfg.validate_every == 0 or step + 1 == cfg.steps:
            v = validate(tuned)
            curve["val_step"].append(step + 1)
            curve["val_iae"].append(v)
            if v < best:
                best, best_state = v, copy.deepcopy(tuned.state_dict())
    tuned.load_state_dict(best_state)
    curve["seconds"] = time.perf_counter() - started
    curve["best_val_iae"], curve["reference_val_iae"] = best, reference_iae
    log.info("meta-trained generator: validation IAE %.4f -> %.4f (%.1f s)", reference_iae, best, curve["seconds"])
    return tuned.eval(), curve


def meta_generator_path(cgan_path: str | Path, data_cfg, law_cfg, cfg: MetaGeneratorConfig) -> Path:
    """Where the meta-trained generator of this CGAN and these settings is cached: beside the CGAN, keyed by their
    hash."""
    cgan_path = Path(cgan_path)
    law = {
        **{
            k: v
            for k, v in dataclasses.asdict(law_cfg).items()
            if k in ("tracking_gain", "gain_scaling", "z_bound", "leakage", "dead_zone")
        },
        "start": law_cfg.adapt_from,
    }
    key = settings_hash([file_hash(cgan_path), dataclasses.asdict(data_cfg), law, dataclasses.asdict(cfg)])
    return cgan_path.with_name(f"{cgan_path.stem}_meta_{key}.pt")


def ensure_meta_generator(
    cgan_path: str | Path, data_cfg, law_cfg, cfg: MetaGeneratorConfig, progress: bool = True
) -> Path:
    """The meta-trained generator's checkpoint (a CGAN checkpoint: load it with :func:`metarl.training.cgan.load_cgan`),
    trained and cached beside ``cgan_path`` (atomically) unless it is there."""

    path = meta_generator_path(cgan_path, data_cfg, law_cfg, cfg)

    def complete(p: Path) -> Path | None:

        return p if "meta_training" in load_artefact(p, "meta-trained generator", CHECKPOINT_KEYS)["meta"] else None

    def train() -> Path:
        cgan, meta = load_cgan(cgan_path)
        tuned, curve = meta_train_generator(cgan, data_cfg, law_cfg, cfg, meta.get("train"), progress)
        meta = {**meta, "meta_training": {"config": dataclasses.asdict(cfg), "from": str(Path(cgan_path).name)}}
        atomic_save(
            {
                "meta": meta,
                "step": cfg.steps,
                "model": tuned.state_dict(),
                "opt_generator": {},
                "opt_discriminator": {},
                "history": {k: torch.tensor(v) for k, v in curve.items()},
                "rng": torch.Generator().get_state(),
                "ema_generator": {},
            },
            path,
        )
        return path

    return cached(path, complete, train, "meta-trained generator")
