"""Run a closed loop to the end of the episode, logging what a researcher looks at."""

from __future__ import annotations

import gc
import logging
import os
from contextlib import contextmanager
from typing import NamedTuple

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from metarl import keys
from metarl.envs import SimulationDiverged
from metarl.io import atomic_save
from metarl.modules.tensor_module import TensorModule

LOG_KEYS = (
    keys.TIME,
    keys.POS,
    keys.VEL,
    keys.PLANT_POS,
    keys.REF_POS,
    keys.REF_VEL,
    keys.ACTION,
    keys.FF_U,
    keys.REG_U,
    keys.REG_E,
    keys.REG_BETA,
    keys.LATENT_Z,
    keys.EKF_THETA,
    keys.CRITIC_VALUE,
    keys.CRITIC_REWARD,
    keys.CRITIC_TD,
    keys.REPLAY_LAMBDA_MIN,
    keys.ADAPT_LAMBDA_MIN,
    keys.ADAPT_RESIDUAL,
    keys.ADAPT_UPDATES,
    keys.ADAPT_BOUND_HITS,
    keys.FAULT_SCORE,
    keys.FAULT_FILTERED,
    keys.FAULT_ALARM,
    keys.FAULT_TIME,
)

log = logging.getLogger(__name__)


SMALL_BATCH = (
    256  # below this many plants the closed loop runs on one thread (intra-op threads only synchronise tiny tensors)
)


class ChunkedLog:
    """Per-step tensors gathered in chunks of ``chunk`` steps: each full chunk (B, chunk) is
    handed to ``on_chunk`` (e.g. a metrics accumulator, at the full control rate) and kept
    decimated to every ``every``-th step, so memory stays bounded for long runs of many plants."""

    def __init__(self, log_keys, every: int = 1, chunk: int = 1000, on_chunk=None):
        if every < 1 or chunk < 1:
            raise ValueError(f"log every and chunk must be >= 1, got {every}, {chunk}")
        self.keys, self.every, self.chunk, self.on_chunk = list(log_keys), every, chunk, on_chunk
        self.current = {key: [] for key in self.keys}
        self.kept: list[TensorDict] = []
        self.n = 0  # steps seen
        self.offset = 0  # steps before the current chunk

    def append(self, values) -> None:
        for key, buf in self.current.items():
            buf.append(values[key])  # every entry is a fresh tensor: no copy needed
        self.n += 1
        if self.n - self.offset == self.chunk:
            self.flush()

    def flush(self) -> None:
        if self.n - self.offset == 0:
            return
        stacked = {key: torch.stack(buf, 1) for key, buf in self.current.items()}
        self.current = {key: [] for key in self.keys}
        self._take(stacked)

    def add_chunk(self, values: dict) -> None:
        """Steps already stacked, key -> (B, m, ...) (after the steps appended so far, if any)."""
        self.flush()
        self.n += next(iter(values.values())).shape[1]
        self._take(values)

    def _take(self, stacked: dict) -> None:
        chunk = TensorDict(stacked, batch_size=next(iter(stacked.values())).shape[:2])
        if self.on_chunk is not None:
            self.on_chunk(chunk)
        first = (-self.offset) % self.every  # keep global steps 0, every, 2 every, ...
        kept = chunk[:, first :: self.every]
        self.kept.append(
            kept.clone() if self.every > 1 else kept
        )  # a copy: a strided view would keep the whole chunk alive
        self.offset = self.n

    def result(self) -> TensorDict:
        self.flush()
        if not self.kept:
            return TensorDict({}, batch_size=[])
        return torch.cat(self.kept, 1)


class RunOptions(NamedTuple):
    """How a closed loop's episode runs and what it keeps: :func:`run_closed_loop` and every fused loop's ``run``."""

    log_keys: tuple = LOG_KEYS
    """the keys logged (those the loop has)"""
    progress: bool = True
    """show a progress bar"""
    desc: str = "closed loop"
    """the bar's label"""
    partial_log_path: str | os.PathLike | None = None
    """where the log up to a divergence is saved (None: attached to the error only)"""
    log_every: int = 1
    """keep every n-th control period in the returned log"""
    on_chunk: object = None
    """called with every chunk of the log (every period, e.g. the metrics' accumulator)"""
    chunk: int = 1000
    """control periods per chunk (per kernel call in a fused loop)"""


def run_options(options: RunOptions | None, overrides: dict) -> RunOptions:
    """``options`` (default: RunOptions()) with the fields named in ``overrides`` replaced (an unknown name: an
    error)."""
    base = options if options is not None else RunOptions()
    unknown = set(overrides) - set(RunOptions._fields)
    if unknown:
        raise TypeError(f"unknown run options {sorted(unknown)}; RunOptions has {RunOptions._fields}")
    return base._replace(**overrides)


def run_closed_loop(env: TransformedEnv, policy, options: RunOptions | None = None, **overrides) -> TensorDict:
    """Step ``policy`` and ``env`` until the episode ends; return the log, shape (B, T / log_every). ``options`` (a
    :class:`RunOptions`) or its fields by name say how.

    Entry k of the log holds the observation at t_k and the control applied on [t_k, t_k+1).
    ``on_chunk`` sees every step (in chunks of ``chunk`` steps, e.g. to accumulate metrics)
    while the returned log keeps every ``log_every``-th. If the simulation diverges, the log up
    to the failure is attached to the raised :class:`SimulationDiverged` (``err.log``) and, if
    ``partial_log_path`` is given, saved there.

    When the policy is a chain of :class:`~metarl.modules.tensor_module.TensorModule` and the env's only
    transforms are InitTracker and TensorDictPrimers (every closed loop metarl builds), the loop
    runs the same modules and the same env dynamics on a plain dict of tensors instead of a
    TensorDict per step (TorchRL's per-step plumbing is most of a step's cost for small batches);
    it is tested equal to ``env.rollout``. Otherwise it uses ``env.step`` and ``step_mdp``.
    """
    log_keys, progress, desc, partial_log_path, log_every, on_chunk, chunk = run_options(options, overrides)
    base = env.base_env
    n_steps = base.n_steps
    program = tensor_program(env, policy)
    td = env.reset()
    state = {key: td.get(key) for key in td.keys(True, True)} if program else td
    record = None
    gc_was_enabled = gc.isenabled()
    gc.disable()  # the loop makes ~10 short-lived tensors a step and no reference cycles
    try:
        with closed_loop_run(base.batch_size[0], n_steps, desc, progress, partial_log_path, lambda: record) as bar:
            if program:
                modules, carried, init_keys = program
                _check_keys(modules, state)
                not_init = torch.zeros(*base.batch_size, 1, dtype=torch.bool)
                produced = set(state).union(*(m.out_keys for m in modules))
                record = ChunkedLog([key for key in log_keys if key in produced], log_every, chunk, on_chunk)
                calls = program_calls(modules)
                action_key = base.action_key
                for k in range(n_steps):
                    run_calls(calls, state)
                    record.append(state)
                    state = carry_state(state, base.advance(state[action_key]), carried, init_keys, not_init)
                    if k % 1000 == 999:
                        bar.update(1000)
            else:
                for k in range(n_steps):
                    td = policy(td)
                    if record is None:
                        record = ChunkedLog(
                            [key for key in log_keys if key in td.keys(True, True)], log_every, chunk, on_chunk
                        )
                    record.append(td)
                    td = step_mdp(env.step(td), exclude_action=False)
                    if k % 1000 == 999:
                        bar.update(1000)
    finally:
        if gc_was_enabled:
            gc.enable()
    return record.result()


@contextmanager
def closed_loop_run(
    batch: int, steps: int, desc: str, progress: bool, partial_log_path: str | os.PathLike | None, record
):
    """What every closed-loop runner does around its steps: a progress bar (yielded), one intra-op
    thread below ``SMALL_BATCH`` plants, no autograd, and on a divergence the log so far (``record()``,
    the runner's ChunkedLog or None) attached to the error and saved (:func:`save_partial_log`)."""
    bar = tqdm(total=steps, desc=desc, disable=not progress, mininterval=0.5, unit="step")
    threads = torch.get_num_threads()
    if batch < SMALL_BATCH:  # intra-op threads only add synchronisation to tiny tensors
        torch.set_num_threads(1)
    try:
        with torch.no_grad():
            yield bar
    except SimulationDiverged as err:
        save_partial_log(err, record(), partial_log_path)  # the last entry holds the control that diverged
        raise
    finally:
        torch.set_num_threads(threads)
        bar.close()


def save_partial_log(err: SimulationDiverged, record: ChunkedLog | None, path: str | os.PathLike | None) -> None:
    """Attach what was logged before a divergence to the error (``err.log``) and, with a path, save it."""
    err.log = record.result() if record is not None else TensorDict({}, batch_size=[])
    if path is not None:
        atomic_save(err.log.to_dict(), path)
        log.error(
            "%s; partial log of %d entries saved to %s", err, err.log.shape[-1] if err.log.batch_dims > 1 else 0, path
        )


def program_calls(modules) -> list:
    """(function, in_keys, out_keys) of each module of a tensor program, called on a flat dict of tensors by
    :func:`run_calls`."""
    return [(_callable(m.module), tuple(m.in_keys), tuple(m.out_keys)) for m in modules]


def run_calls(calls, state: dict) -> None:
    """One pass of the policy's modules over ``state`` (a flat dict of tensors), in place."""
    for fn, in_keys, out_keys in calls:
        out = fn(*[state[key] for key in in_keys])
        if not isinstance(out, tuple):
            out = (out,)
        for key, value in zip(out_keys, out):
            state[key] = value


def carry_state(state: dict, nxt: dict, carried, init_keys, not_init: torch.Tensor) -> dict:
    """The env's next observation ``nxt`` with the carried state (the modules' ("next", key) outputs, else as it was)
    and the init flags cleared: what step_mdp makes of a step, on flat dicts."""
    for key in carried:
        nxt[key] = state.get(("next", *key), state[key])
    for key in init_keys:
        nxt[key] = not_init
    return nxt


def tensor_program(env: TransformedEnv, policy):
    """(modules, carried keys, init keys) if the closed loop can run on a dict of tensors, else None."""
    transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
    if not hasattr(env.base_env, "advance"):  # the env has no flat-dict step
        return None
    if not all(isinstance(t, (InitTracker, TensorDictPrimer)) for t in transforms):
        return None
    modules = _flatten(policy)
    if modules is None:
        return None
    init_keys = [t.init_key for t in transforms if isinstance(t, InitTracker)]
    carried = [
        key if isinstance(key, tuple) else (key,)
        for t in transforms
        if isinstance(t, TensorDictPrimer)
        for key in t.primers.keys(True, True)
    ]
    return modules, carried, init_keys


def _callable(module):
    """``module.forward`` when no hooks are registered (saves nn.Module's call machinery)."""
    hooks = (module._forward_hooks, module._forward_pre_hooks, module._backward_hooks, module._backward_pre_hooks)
    return module if any(hooks) or torch.nn.modules.module._has_any_global_hook() else module.forward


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
            raise KeyError(
                f"{type(m.module).__name__} needs the keys {missing}, which neither the env nor an earlier module "
                "provides"
            )
        known.update(m.out_keys)
