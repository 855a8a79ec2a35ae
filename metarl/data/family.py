"""Whether an env's plants and reference lie inside the family a CGAN's data was drawn from.

A CGAN only knows the steady-state controls of the plants, friction laws and references of its
data (:class:`~metarl.data.steady_state.SteadyStateDataConfig`): every uncertain parameter within
+-p % of the data's nominal (the others at it), one of its friction laws, references with offsets
and amplitudes inside its ranges (or its default reference), its frequency band and harmonics.
:func:`outside_family` names each way an env leaves that family, so that a run says so before it
simulates instead of loading a CGAN for another arm without a word. Scheduled events (sim1's
payload step, faults) are tests of adaptation away from the family and are not checked.
:func:`covering_data` makes a data config follow an env instead; :func:`check_family` stops a run (or warns) before it
simulates.
"""

from __future__ import annotations

import dataclasses
import logging

import torch

from metarl.data.steady_state import (
    SteadyStateDataConfig,
    TrajectoryRanges,
    default_coefficients,
    pad_harmonics,
    sample_references,
)
from metarl.envs import ReferenceConfig, TrackingEnv, TrackingEnvConfig
from metarl.fourier import from_offset_cos_sin

FAMILY_MODES = ("error", "warn")  # what a run does when an env leaves its CGAN's family
log = logging.getLogger(__name__)


def outside_family(env: TrackingEnv, data: SteadyStateDataConfig) -> list[str]:
    """One line per parameter, friction setting or reference feature of ``env`` (its true or drawn plants,
    ``env.base_params``) outside the family of ``data``, naming the env's value or span and the data's range."""
    if data.plant != env.cfg.plant:
        return [f"plant: the env's is {env.cfg.plant!r}, the CGAN's data {data.plant!r}"]
    problems = []
    plant = env.plant
    nominal = plant.nominal_params(1, **data.params)[0]
    u = data.uncertainty_pct / 100.0
    for i, name in enumerate(plant.param_names):
        a, b = (nominal[i] * (1 - u), nominal[i] * (1 + u)) if name in plant.uncertain else (nominal[i], nominal[i])
        lo, hi = float(min(a, b)), float(max(a, b))
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
        col = env.base_params[:, i]
        p_lo, p_hi = float(col.min()), float(col.max())
        if p_lo < lo - tol or p_hi > hi + tol:
            span = f"{p_lo:.4g}" if p_lo == p_hi else f"[{p_lo:.4g}, {p_hi:.4g}]"
            problems.append(f"{name}: the env's plants have {span}, the CGAN's data [{lo:.4g}, {hi:.4g}]")
    friction = env.cfg.friction
    if friction.law not in data.friction_laws:
        problems.append(f"friction law: the env's is {friction.law!r}, the CGAN's data {list(data.friction_laws)}")
    elif friction.law == "tanh" and friction.eps != data.tanh_eps:
        problems.append(f"tanh friction eps: the env's is {friction.eps:g} rad/s, the CGAN's data {data.tanh_eps:g}")
    return problems + _reference_problems(env, data)


def check_family(envs: list[TrackingEnv], data: SteadyStateDataConfig, source: str, mode: str = "error") -> None:
    """``envs`` against the family of ``data`` (the data ``source`` was trained on): a ValueError naming each
    parameter and range outside it, or with ``mode="warn"`` a warning."""
    if mode not in FAMILY_MODES:
        raise ValueError(f"cgan.family must be one of {FAMILY_MODES}, got {mode!r}")
    problems = list(dict.fromkeys(p for env in envs for p in outside_family(env, data)))
    if not problems:
        return
    text = f"the env's plants or reference lie outside the family {source} was trained on: " + "; ".join(problems)
    if mode == "warn":
        log.warning("%s (cgan.family=warn: running anyway)", text)
        return
    raise ValueError(
        text
        + ". Set cgan.data.* to a family that covers them (its CGAN is trained and cached), or cgan.family=warn to run "
        "anyway"
    )


def _reference_problems(env: TrackingEnv, data: SteadyStateDataConfig) -> list[str]:
    """Where the env's reference (each plant's, with plant_references) lies outside the data's family."""
    n = env.plant.n_dof
    coeffs = env.reference.coeffs.reshape(-1, n, env.reference.coeffs.shape[-1])  # (plants, n, K): one row when shared
    problems = [
        p for C in coeffs for p in _one_reference_problems(C, env.reference.omega, env.reference.n_harmonics, data, n)
    ]
    return list(dict.fromkeys(problems))


def reference_problems(C: torch.Tensor, omega: float, data: SteadyStateDataConfig, n: int) -> list[str]:
    """How the reference of TFS coefficients ``C`` (n, 2 m + 1) and ``omega`` lies outside the family of ``data``
    (empty: inside)."""
    return _one_reference_problems(C, omega, (C.shape[-1] - 1) // 2, data, n)


def _one_reference_problems(C: torch.Tensor, omega: float, m: int, data: SteadyStateDataConfig, n: int) -> list[str]:
    r = data.trajectories
    if (
        m <= r.n_harmonics and len(data.reference.offset) == n
    ):  # the data's default reference is in the family whatever the ranges
        C_def, w_def = default_coefficients(data, n)
        if w_def == omega and torch.allclose(pad_harmonics(C, r.n_harmonics), C_def, rtol=0.0, atol=1e-12):
            return []
    problems = []
    if m > r.n_harmonics and bool(
        (C[:, r.n_harmonics + 1 : m + 1] != 0).any() | (C[:, m + 1 + r.n_harmonics :] != 0).any()
    ):
        problems.append(f"reference harmonics: the env's has {m}, the CGAN's data {r.n_harmonics}")
    if not r.omega_low <= omega <= r.omega_high:
        problems.append(
            f"reference omega: the env's is {omega:.4g} rad/s, the CGAN's data [{r.omega_low:.4g}, {r.omega_high:.4g}]"
        )
    if len(r.offset_low) != n:
        return problems + [f"reference ranges: the CGAN's data has {len(r.offset_low)} joints, the plant {n}"]
    for j in range(n):
        offset = float(C[j, 0]) / 2
        if not r.offset_low[j] - 1e-12 <= offset <= r.offset_high[j] + 1e-12:
            problems.append(
                f"reference offset of joint {j + 1}: the env's is {offset:.4g} rad, the CGAN's data "
                f"[{r.offset_low[j]:.4g}, {r.offset_high[j]:.4g}]"
            )
        for k in range(1, min(m, r.n_harmonics) + 1):
            bound = r.amplitude[j] / k
            for kind, value in (("cos", float(C[j, k])), ("sin", float(C[j, m + k]))):
                if abs(value) > bound + 1e-12:
                    problems.append(
                        f"reference {kind} amplitude of joint {j + 1}, harmonic {k}: the env's is {value:.4g} rad, "
                        f"the CGAN's data at most {bound:.4g}"
                    )
    return problems


def covering_data(
    data: SteadyStateDataConfig, envs: list[TrackingEnvConfig], explicit: frozenset[str] = frozenset()
) -> SteadyStateDataConfig:
    """``data`` made to follow the envs' nominal plant, friction and reference (the first env's; every env's
    uncertainty), except the fields named in ``explicit`` (set by the user; "trajectories" covers its ranges):

    - ``plant``, ``params`` (the nominal's overrides) and ``reference`` (the data's default trajectory) are the env's;
    - ``uncertainty_pct`` is the largest of the data's and the envs';
    - the env's friction law joins ``friction_laws`` when it is not among them, and for tanh ``tanh_eps`` is the env's;
    - when the env's reference lies outside ``trajectories``, the ranges are centred on it: offsets at the env's
      with the data's half-widths, amplitudes and harmonics enough for it, the band of omega scaled to its omega.

    On the paper's arm and reference this is ``data`` unchanged (tested), so its cached CGAN stays valid."""
    env = envs[0]
    keep = lambda name: name in explicit or "*" in explicit  # noqa: E731 ("*": the whole group was given)
    out = dataclasses.replace(data)
    if not keep("plant"):
        out.plant = env.plant
    if not keep("params"):
        out.params = dict(env.params)
    if not keep("uncertainty_pct"):
        out.uncertainty_pct = max([data.uncertainty_pct, *(e.uncertainty_pct for e in envs)])
    law = env.friction.law
    if not keep("friction_laws") and law not in data.friction_laws:
        out.friction_laws = [*data.friction_laws, law]
    if not keep("tanh_eps") and law == "tanh":
        out.tanh_eps = env.friction.eps
    from_file = getattr(env.reference, "samples", None) is not None  # a file's reference: checked on its offline fit
    if not keep("reference") and not from_file:  # the designed TFS part (of a recording: the design it records)
        out.reference = env.reference.designed()
    if not keep("trajectories") and not from_file:
        out.trajectories = _ranges_around(data.trajectories, env.reference, data.reference.omega)
    return out


def _ranges_around(r: TrajectoryRanges, ref: ReferenceConfig, omega_mid: float) -> TrajectoryRanges:
    """``r`` if the reference ``ref`` lies inside it, else ``r`` centred on ``ref`` (see covering_data)."""
    C = from_offset_cos_sin(ref.offset, ref.cos, ref.sin)
    n, m = C.shape[0], (C.shape[1] - 1) // 2
    k = torch.arange(1, m + 1, dtype=torch.float64)
    offsets = [float(C[j, 0]) / 2 for j in range(n)]
    needed = [
        float(max((C[j, 1 : m + 1].abs() * k).max(), (C[j, m + 1 :].abs() * k).max())) if m else 0.0 for j in range(n)
    ]
    inside = (
        len(r.offset_low) == n
        and m <= r.n_harmonics
        and r.omega_low <= ref.omega <= r.omega_high
        and all(r.offset_low[j] <= offsets[j] <= r.offset_high[j] and needed[j] <= r.amplitude[j] for j in range(n))
    )
    if inside:
        return dataclasses.replace(r)
    if len(r.offset_low) != n:  # another plant's ranges: keep their average half-width and amplitude per joint
        half = [sum(h - lo for lo, h in zip(r.offset_low, r.offset_high)) / (2 * len(r.offset_low))] * n
        amp = [max(r.amplitude)] * n
    else:
        half = [(h - lo) / 2 for lo, h in zip(r.offset_low, r.offset_high)]
        amp = list(r.amplitude)
    scale = ref.omega / omega_mid
    return dataclasses.replace(
        r,
        n_harmonics=max(r.n_harmonics, m),
        offset_low=[o - h for o, h in zip(offsets, half)],
        offset_high=[o + h for o, h in zip(offsets, half)],
        amplitude=[max(a, x) for a, x in zip(amp, needed)],
        omega_low=r.omega_low * scale,
        omega_high=r.omega_high * scale,
    )


def draw_references(
    ranges: TrajectoryRanges, n_plants: int, n_dof: int, omega: float, seed: int
) -> list[ReferenceConfig]:
    """``n_plants`` references within ``ranges`` (random draws only: no share on the default trajectory), seeded, on
    ``omega``."""
    data = SteadyStateDataConfig(trajectories=dataclasses.replace(ranges, default_fraction=0.0, perturbed_fraction=0.0))
    C, _ = sample_references(data, n_plants, n_dof, torch.Generator().manual_seed(seed))
    nx = (C.shape[-1] - 1) // 2
    return [
        ReferenceConfig(
            offset=(C[i, :, 0] / 2).tolist(),
            cos=C[i, :, 1 : nx + 1].tolist(),
            sin=C[i, :, nx + 1 :].tolist(),
            omega=omega,
        )
        for i in range(n_plants)
    ]
