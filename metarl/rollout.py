"""Run a closed loop to the end of the episode, logging what a researcher looks at."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from metarl import keys
from metarl.envs import SimulationDiverged

LOG_KEYS = (keys.TIME, keys.POS, keys.VEL, keys.REF_POS, keys.REF_VEL, keys.ACTION, keys.FF_U, keys.REG_U, keys.REG_E, keys.REG_BETA)

log = logging.getLogger(__name__)


def atomic_save(obj, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then rename (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def run_closed_loop(
    env: TransformedEnv,
    policy,
    log_keys=LOG_KEYS,
    progress: bool = True,
    desc: str = "closed loop",
    partial_log_path: str | os.PathLike | None = None,
) -> TensorDict:
    """Step ``policy`` and ``env`` until the episode ends; return the log, shape (B, T).

    Entry k of the log holds the observation at t_k and the control applied on [t_k, t_k+1).
    If the simulation diverges, the log up to the failure is attached to the raised
    :class:`SimulationDiverged` (``err.log``) and, if ``partial_log_path`` is given, saved there.
    """
    base = env.base_env
    n_steps = base.n_steps
    step = _lean_step(env) or (lambda td: step_mdp(env.step(td), exclude_action=False))
    td = env.reset()
    buffers: dict = {}
    bar = tqdm(total=n_steps, desc=desc, disable=not progress, mininterval=0.5, unit="step")
    k = 0
    try:
        with torch.no_grad():
            for k in range(n_steps):
                td = policy(td)
                if k == 0:
                    buffers = {key: [] for key in log_keys if key in td.keys(True, True)}
                for key, buf in buffers.items():
                    buf.append(td.get(key))  # every entry is a fresh tensor: no copy needed
                td = step(td)
                if k % 1000 == 999:
                    bar.update(1000)
            k = n_steps
    except SimulationDiverged as err:
        err.log = _to_td(buffers, k + 1 if buffers else 0)  # entry k holds the control that diverged
        if partial_log_path is not None:
            atomic_save(err.log.to_dict(), partial_log_path)
            log.error("%s; partial log of %d steps saved to %s", err, err.log.shape[-1] if err.log.batch_dims > 1 else 0, partial_log_path)
        raise
    finally:
        bar.close()
    return _to_td(buffers, k)


def _lean_step(env: TransformedEnv):
    """A step equivalent to ``step_mdp(env.step(td))`` when the only transforms are InitTracker
    and TensorDictPrimers, without TorchRL's per-step plumbing (most of a step's cost for small
    batches). The carried state the policy wrote to ("next", key) becomes key; ``is_init`` is
    cleared. Tested equal to ``env.rollout``. Returns None when other transforms are present.
    """
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if not all(isinstance(t, (InitTracker, TensorDictPrimer)) for t in transforms):
        return None
    init_keys = [t.init_key for t in transforms if isinstance(t, InitTracker)]
    carried = [key if isinstance(key, tuple) else (key,) for t in transforms if isinstance(t, TensorDictPrimer) for key in t.primers.keys(True, True)]
    base = env.base_env
    not_init = torch.zeros(*base.batch_size, 1, dtype=torch.bool)

    def step(td):
        nxt = base._step(td)
        for key in carried:
            value = td.get(("next", *key), None)
            nxt.set(key, td.get(key) if value is None else value)
        for key in init_keys:
            nxt.set(key, not_init.clone())
        return nxt

    return step


def _to_td(buffers: dict, k: int) -> TensorDict:
    if not buffers or k == 0:
        return TensorDict({}, batch_size=[])
    stacked = {key: torch.stack(buf[:k], 1) for key, buf in buffers.items()}
    B = next(iter(stacked.values())).shape[0]
    out = TensorDict({}, batch_size=[B, k])
    for key, value in stacked.items():
        out.set(key, value)
    return out
