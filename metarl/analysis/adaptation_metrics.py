"""How well a latent is adapted: the generator's error against the true plant's steady-state control.

For each plant, the target is the TFS coefficients C_uss of the true plant's exact steady-state
control along the reference (eq3.8, without the disturbance, which no latent can represent):
before the payload step the plant as drawn, after it the loaded plant. The error of a latent z is
|Gen(z | C_xd, omega) - C_uss| / |C_uss| (Frobenius), the measure of :func:`metarl.modules.cgan_policy.best_latent`.
"""

from __future__ import annotations

import math

import torch

from metarl import keys
from metarl.data.steady_state import pad_harmonics, steady_state_control
from metarl.envs import TrackingEnv
from metarl.fourier import tfs_eval, tfs_fit, tfs_fit_period
from metarl.modules.cgan_policy import best_latent

ERROR_TIMES = (5.0, 21.0, 25.0, 40.0)  # s: early, just before / 3 s after sim1's payload at 22 s, the end


def true_coefficients(env: TrackingEnv, params: torch.Tensor, n_u: int, n_points: int = 64) -> torch.Tensor:
    """C_uss (B, n, 2 n_u + 1) of the plants ``params`` (B, P) on the env's reference."""
    B = params.shape[0]
    C_x = env.reference.coeffs.expand(B, -1, -1)
    omega = torch.full((B,), env.reference.omega, dtype=torch.float64)
    _, u = steady_state_control(env.plant, params, C_x, omega, n_points)
    return tfs_fit_period(u, n_u, 0.0, env.reference.omega)


class LatentTargets:
    """The true coefficients and the best z of every plant of ``env`` before and (with a payload
    step of ``load_frac`` on ``events.load_param`` at ``load_time``) after the step."""

    def __init__(self, env: TrackingEnv, cgan, best: list[tuple[torch.Tensor, torch.Tensor]] | None = None):
        """``best``: the best (z, error) of each phase when already found (:meth:`best_of_phases` of the same env and
        CGAN)."""
        self.cgan, self.env = cgan, env
        B = env.batch_size[0]
        self.label = pad_harmonics(env.reference.coeffs, cgan.n_x).expand(B, -1, -1)
        self.omega = torch.full((B,), env.reference.omega, dtype=torch.float64)
        self.load_time = env.cfg.events.load_time
        params = [env.base_params]
        if self.load_time is not None:
            params.append(env.events.loaded(env.base_params))
        self.coeffs = [true_coefficients(env, p, cgan.n_u) for p in params]
        if best is None:
            best = [best_latent(cgan, self.label, self.omega, c) for c in self.coeffs]
        if len(best) != len(self.coeffs) or any(
            z.shape != (B, cgan.cfg.latent_dim) or err.shape != (B,) for z, err in best
        ):
            raise ValueError(
                f"best must hold a (z ({B}, {cgan.cfg.latent_dim}), error ({B},)) pair per phase ({len(self.coeffs)})"
            )
        self.best = best  # [(z (B, l_z), error (B,))]

    def best_of_phases(self) -> dict:
        """The best latents and their errors per phase, {"z": [...], "error": [...]}: what a cache keeps of these
        targets."""
        return {"z": [z for z, _ in self.best], "error": [err for _, err in self.best]}

    def phase(self, t: float) -> int:
        """0 before the payload step, 1 after it."""
        return int(self.load_time is not None and t >= self.load_time)

    def error(self, z: torch.Tensor, t: float) -> torch.Tensor:
        """|Gen(z) - C_uss(t)| / |C_uss(t)| (B,) for latents z (B, l_z) held at time t."""
        target = self.coeffs[self.phase(t)]
        with torch.no_grad():
            C = self.cgan.generate(z, self.label, self.omega)
        return (C - target).flatten(1).norm(dim=-1) / target.flatten(1).norm(dim=-1)

    def best_error(self, t: float) -> torch.Tensor:
        """The best latent's error (B,) at time t: the floor of any z."""
        return self.best[self.phase(t)][1]


def latent_at(log, t: float) -> torch.Tensor:
    """The logged latent z (B, l_z) at the last log entry at or before time t."""
    times = log.get(keys.TIME)[0, :, 0]
    i = int(torch.searchsorted(times, torch.tensor(t + 1e-9, dtype=times.dtype))) - 1
    return log.get(keys.LATENT_Z)[:, max(i, 0)]


def generator_errors(log, targets: LatentTargets, times=ERROR_TIMES) -> dict[str, torch.Tensor]:
    """{"gen_err_<t>": (B,), "gen_err_ratio_<t>": error / the best latent's error} at each time (the
    last logged z at or before it) for a log holding the latent."""
    out = {}
    for t in times:
        err = targets.error(latent_at(log, t), t)
        out[f"gen_err_{t:g}"] = err
        out[f"gen_err_ratio_{t:g}"] = err / targets.best_error(t).clamp(min=1e-12)
    return out


SETTLE_FACTOR = (
    1.5  # a latent is settled after the payload once Gen(z)'s error stays within this multiple of the loaded best z's
)


def latent_settle_time(log, targets: LatentTargets, factor: float = SETTLE_FACTOR) -> torch.Tensor:
    """Seconds after the payload step until the error of Gen(z(t)) stays within ``factor`` x the loaded plant's best z's
    error to the end of the log (B,), inf where it never settles; over the log's entries (its decimation is the
    resolution). NaN without a payload step."""
    B = log.batch_size[0]
    if targets.load_time is None:
        return torch.full((B,), math.nan, dtype=torch.float64)
    times = log.get(keys.TIME)[0, :, 0]
    after = (times >= targets.load_time - 1e-9).nonzero().flatten()
    z = log.get(keys.LATENT_Z)
    floor = targets.best_error(targets.load_time).clamp(min=1e-12)
    outside = torch.stack(
        [targets.error(z[:, int(i)], float(times[i])) > factor * floor for i in after], 1
    )  # (B, T_after)
    return time_inside_to_end(outside, times[after], targets.load_time)


def time_inside_to_end(outside: torch.Tensor, times: torch.Tensor, start: float) -> torch.Tensor:
    """Seconds from ``start`` to the first of the entries ``times`` (T,) from which a plant's ``outside`` (B, T) stays
    False to the last entry (B,), inf where it never does."""
    inside_to_end = (~outside).flip(1).cumprod(1).flip(1).bool()  # within the band from this entry to the end
    first = inside_to_end.to(torch.int64).argmax(1)
    return torch.where(inside_to_end.any(1), times[first] - start, math.inf)


def window_leakage(
    amplitude: float, omega_d: float, omega: float, n_harmonics: int, length: float, starts: int = 64, dt: float = 1e-3
) -> torch.Tensor:
    """What a sinusoid amplitude sin(omega_d t) leaks into the least-squares TFS coefficients (eq3.13) of
    ``n_harmonics`` harmonics of ``omega`` over a window of ``length`` s: the largest amplitude
    sqrt(a_k^2 + b_k^2) per harmonic k = 1..n over ``starts`` window start times within one period of
    the disturbance, (n,). A disturbance off the harmonics (eq5.2: 10 rad/s against 2 pi) is what a
    windowed latent law mistakes for a steady-state control."""
    t = torch.arange(int(round(length / dt)), dtype=torch.float64) * dt
    worst = torch.zeros(n_harmonics, dtype=torch.float64)
    for s in torch.arange(starts, dtype=torch.float64) / starts * (2 * math.pi / omega_d):
        C = tfs_fit(t + s, (amplitude * torch.sin(omega_d * (t + s))).unsqueeze(-1), omega, n_harmonics)[0]  # (2n + 1,)
        worst = torch.maximum(worst, torch.hypot(C[1 : n_harmonics + 1], C[n_harmonics + 1 :]))
    return worst


FF_ERROR_TIMES = (21.0, 25.0, 40.0)  # s: just before / 3 s after sim1's payload at 22 s, the end


def feedforward_errors(log, env: TrackingEnv, times=FF_ERROR_TIMES) -> dict[str, torch.Tensor]:
    """The feedforward's error against the true plant's steady-state control, for any controller with a feedforward (its
    parametrisation aside: Gen(z), Y pi-hat, an agent's residual): at each log entry, over the reference period ending
    there, e(t) = RMS|u_ff - u_ss| / RMS|u_ss|, u_ss the true plant's inverse dynamics along x_d (eq3.8, without d; the
    loaded plant from the payload step on). Returns ff_err_<t> (B,): e at the last entry at or before each t. A
    feedforward evaluated at the measured state (slotine_li's Y(x, x_dot, v, a) pi-hat) holds feedback too: its e need
    not vanish where tracking is exact, and RISE's integral supplies the rest."""
    t_log = log.get(keys.TIME)[0, :, 0]
    u_ff = log.get(keys.FF_U).to(torch.float64)
    B, T = u_ff.shape[:2]
    load_time = env.cfg.events.load_time
    pre = env.base_params
    post = env.events.loaded(pre) if load_time is not None else pre
    p_pre, p_post = env.plant.prepare(pre), env.plant.prepare(post)
    u_ss = torch.empty_like(u_ff)
    for i in range(T):
        t = t_log[i].expand(B)
        xd, xdd, xddd = (env.reference(t, order) for order in range(3))
        loaded = load_time is not None and float(t_log[i]) >= load_time - 1e-9
        u_ss[:, i] = env.plant.inverse_dynamics(xd, xdd, xddd, p_post if loaded else p_pre)
    period = 2 * math.pi / env.reference.omega
    span = max(1, int(round(period / float(t_log[1] - t_log[0])))) if T > 1 else 1
    csum = lambda x: torch.nn.functional.pad(x.cumsum(1), (1, 0))  # noqa: E731
    ce, cs = csum(((u_ff - u_ss) ** 2).sum(-1)), csum((u_ss**2).sum(-1))
    lo, hi = (torch.arange(T) + 1 - span).clamp(min=0), torch.arange(T) + 1
    err = (
        (ce[:, hi] - ce[:, lo]) / (cs[:, hi] - cs[:, lo]).clamp(min=1e-300)
    ).sqrt()  # (B, T): the window ending at each entry
    out = {}
    for t in times:
        i = int(torch.searchsorted(t_log, torch.tensor(t + 1e-9, dtype=t_log.dtype))) - 1
        out[f"ff_err_{t:g}"] = err[:, max(i, 0)]
    return out


def estimate_coefficients(env: TrackingEnv, theta: torch.Tensor, n_u: int, n_points: int = 64) -> torch.Tensor:
    """C (B, n, 2 n_u + 1) of the steady-state control an estimate of the base parameters ``theta`` (B, K) implies along
    the reference, Y(x_d, x_d_dot, x_d_dot, x_d_ddot) theta, over one period as :func:`true_coefficients` fits C_uss."""
    B = theta.shape[0]
    t = torch.arange(n_points, dtype=torch.float64) / n_points * (2 * math.pi / env.reference.omega)
    coeffs = env.reference.coeffs.expand(B, -1, -1)
    x, xd, xdd = (
        tfs_eval(coeffs[:, None], t[None, :].expand(B, -1), env.reference.omega, order) for order in range(3)
    )  # (B, N, n)
    Y = env.plant.regressor(x, xd, xd, xdd)  # (B, N, n, K)
    u = (Y @ theta.to(torch.float64)[:, None, :, None]).squeeze(-1)
    return tfs_fit_period(u, n_u, 0.0, env.reference.omega)


def estimate_errors(
    log,
    env: TrackingEnv,
    targets: LatentTargets,
    theta_key=keys.SLI_THETA,
    times=ERROR_TIMES,
    factor: float = SETTLE_FACTOR,
) -> dict[str, torch.Tensor]:
    """For an estimator of the base parameters (slotine_li's pi-hat, logged under ``theta_key``): the error of the
    steady-state control its estimate implies (:func:`estimate_coefficients`) against C_uss, the same relative error as
    a latent's Gen(z) error (:meth:`LatentTargets.error`), at each time (model_err_<t>), and settle_s: seconds after the
    payload step until that error stays within ``factor`` x the loaded plant's best z's error, the same threshold as a
    latent's :func:`latent_settle_time`, so the two compare (inf if never, NaN without a payload)."""
    times_log = log.get(keys.TIME)[0, :, 0]
    theta = log.get(theta_key)
    n_u = (targets.coeffs[0].shape[-1] - 1) // 2

    def error(i: int) -> torch.Tensor:
        target = targets.coeffs[targets.phase(float(times_log[i]))]
        C = estimate_coefficients(env, theta[:, i], n_u)
        return (C - target).flatten(1).norm(dim=-1) / target.flatten(1).norm(dim=-1)

    out = {}
    for t in times:
        i = max(int(torch.searchsorted(times_log, torch.tensor(t + 1e-9, dtype=times_log.dtype))) - 1, 0)
        out[f"model_err_{t:g}"] = error(i)
    B = theta.shape[0]
    if targets.load_time is None:
        out["settle_s"] = torch.full((B,), math.nan, dtype=torch.float64)
        return out
    after = (times_log >= targets.load_time - 1e-9).nonzero().flatten()
    floor = targets.best_error(targets.load_time).clamp(min=1e-12)
    outside = torch.stack([error(int(i)) > factor * floor for i in after], 1)
    out["settle_s"] = time_inside_to_end(outside, times_log[after], targets.load_time)
    return out
