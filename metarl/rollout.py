"""Run a closed loop to the end of the episode, logging what a researcher looks at."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from metarl import keys
from metarl.envs import SimulationDiverged
from metarl.modules.td import TensorModule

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

    When the policy is a chain of :class:`~metarl.modules.td.TensorModule` and the env's only
    transforms are InitTracker and TensorDictPrimers (every closed loop metarl builds), the loop
    runs the same modules and the same env dynamics on a plain dict of tensors instead of a
    TensorDict per step (TorchRL's per-step plumbing is most of a step's cost for small batches);
    it is tested equal to ``env.rollout``. Otherwise it uses ``env.step`` and ``step_mdp``.
    """
    base = env.base_env
    n_steps = base.n_steps
    program = _tensor_program(env, policy)
    td = env.reset()
    state = {key: td.get(key) for key in td.keys(True, True)} if program else td
    buffers: dict = {}
    bar = tqdm(total=n_steps, desc=desc, disable=not progress, mininterval=0.5, unit="step")
    k = 0
    try:
        with torch.no_grad():
            if program:
                modules, carried, init_keys = program
                _check_keys(modules, state)
                not_init = torch.zeros(*base.batch_size, 1, dtype=torch.bool)
                buffers = {key: [] for key in log_keys if key in state or any(key in m.out_keys for m in modules)}
                for k in range(n_steps):
                    for m in modules:
                        out = m.module(*[state[key] for key in m.in_keys])
                        if not isinstance(out, tuple):
                            out = (out,)
                        for key, value in zip(m.out_keys, out):
                            state[key] = value
                    for key, buf in buffers.items():
                        buf.append(state[key])  # every entry is a fresh tensor: no copy needed
                    nxt = base.advance(state[keys.ACTION])
                    for key in carried:
                        nxt[key] = state.get(("next", *key), state[key])
                    for key in init_keys:
                        nxt[key] = not_init
                    state = nxt
                    if k % 1000 == 999:
                        bar.update(1000)
            else:
                for k in range(n_steps):
                    td = policy(td)
                    if k == 0:
                        buffers = {key: [] for key in log_keys if key in td.keys(True, True)}
                    for key, buf in buffers.items():
                        buf.append(td.get(key))
                    td = step_mdp(env.step(td), exclude_action=False)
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


def _tensor_program(env: TransformedEnv, policy):
    """(modules, carried keys, init keys) if the closed loop can run on a dict of tensors, else None."""
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if not all(isinstance(t, (InitTracker, TensorDictPrimer)) for t in transforms):
        return None
    modules = _flatten(policy)
    if modules is None:
        return None
    init_keys = [t.init_key for t in transforms if isinstance(t, InitTracker)]
    carried = [key if isinstance(key, tuple) else (key,) for t in transforms if isinstance(t, TensorDictPrimer) for key in t.primers.keys(True, True)]
    return modules, carried, init_keys


def _flatten(policy):
    if isinstance(policy, TensorModule):
        return [policy]
    if isinstance(policy, TensorDictSequential) and not policy._select_before_return and policy.inplace in (None, True):
        out = []
        for m in policy.module:
            sub = _flatten(m)
            if sub is None:
                return None
            out += sub
        return out
    return None


def _check_keys(modules, state) -> None:
    """The strict=True check, once: every module finds its inputs."""
    known = set(state)
    for m in modules:
        missing = [key for key in m.in_keys if key not in known]
        if missing:
            raise KeyError(f"{type(m.module).__name__} needs the keys {missing}, which neither the env nor an earlier module provides")
        known.update(m.out_keys)


def _to_td(buffers: dict, k: int) -> TensorDict:
    if not buffers or k == 0:
        return TensorDict({}, batch_size=[])
    stacked = {key: torch.stack(buf[:k], 1) for key, buf in buffers.items()}
    B = next(iter(stacked.values())).shape[0]
    out = TensorDict({}, batch_size=[B, k])
    for key, value in stacked.items():
        out.set(key, value)
    return out
