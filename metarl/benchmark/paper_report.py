"""The manipulator recipe's outputs from its runs (:mod:`metarl.benchmark.paper`): table.md (Table 4 beside the
paper's, the ratio to the baseline, the population's tables), table_population.md, metrics.json, the logs and
the figures F_Result_x / F_Result_u / F_z of each simulation, and the run logger's record."""

from __future__ import annotations

import logging
from pathlib import Path

from metarl.analysis.metrics import PAPER_TABLE_4, markdown_table, median_table, summarize, write_json
from metarl.analysis.plotting import plot_controls, plot_latent, plot_tracking
from metarl.analysis.population import divergence_text, population_results
from metarl.analysis.run_logging import log_run
from metarl.analysis.sweeps import config_record
from metarl.benchmark.paper import adaptation_rows, latent_targets
from metarl.envs import TrackingEnv
from metarl.loop.controllers import CONTROLLERS, adaptive_controllers, tunable_parameters
from metarl.loop.experiment import save_log
from metarl.outcomes import DIVERGED, HOLD_TOL

log = logging.getLogger("manipulator")

METRICS = ["IAE", "CE", "IAR", "J_p", "recovery_s"]


def write_simulation_outputs(cfg, out: Path, env_cfgs: dict, singles: dict) -> tuple[dict, dict, dict]:
    """Each simulation's logs (log_<sim>_<controller>.pt) and figures (F_Result_x / F_Result_u, their zoom on the
    payload, F_z); returns the single runs' summaries, their per-plant values and their logs by "<sim>/<controller>"."""
    results, raw = {}, {}
    all_logs = {}
    for sim, env_cfg in env_cfgs.items():
        logs = {}
        runs, targets = singles[sim]
        for name, (trajectory, values) in runs.items():
            logs[name] = all_logs[f"{sim}/{name}"] = trajectory
            results[f"{sim}/{name}"] = {m: summarize(v) for m, v in values.items() if m != DIVERGED}
            raw[f"{sim}/{name}"] = {m: v.tolist() for m, v in values.items()}
            save_log(trajectory, out / f"log_{sim}_{name}.pt", cfg.run.log_every)
        load_time, load_frac = env_cfg.events.load_time, env_cfg.events.load_frac
        events = {"payload": load_time} if load_time is not None else {}
        title = f"{sim}: " + (
            "+%d %% payload at %g s" % (round(100 * load_frac), load_time) if events else "disturbance eq5.2"
        )
        plot_tracking(logs, out / f"F_Result_x_{sim}.png", title=title, events=events)
        plot_controls(logs, out / f"F_Result_u_{sim}.png", title=title, events=events)
        if any(name in adaptive_controllers() for name in logs):
            plot_latent(
                {n: lg for n, lg in logs.items() if n in adaptive_controllers()},
                out / f"F_z_{sim}.png",
                title=f"{title}: the latent z(t)",
                events=events,
                targets=latent_targets(targets, env_cfg.t_final),
            )
        if events:  # a close look at the recovery after the payload
            window = (load_time - 2.0, min(load_time + 4.0, env_cfg.t_final))
            plot_tracking(logs, out / f"F_Result_x_{sim}_zoom.png", title=title, events=events, window=window)
            plot_controls(logs, out / f"F_Result_u_{sim}_zoom.png", title=title, events=events, window=window)
    return results, raw, all_logs


def write_paper_report(cfg, out: Path, env_cfgs: dict, singles: dict, pop_values: dict) -> dict:
    """Every output of the manipulator recipe's config ``cfg`` in ``out`` from its single runs and population values
    (:func:`metarl.benchmark.paper.simulation_results`); returns the single runs' summaries."""
    results, raw, all_logs = write_simulation_outputs(cfg, out, env_cfgs, singles)
    any_env = TrackingEnv(next(iter(env_cfgs.values())))
    n_p = {name: float(tunable_parameters(name, any_env, cfg.gains)) for name in cfg.controllers}
    for col in results:
        results[col]["N_p"] = {"mean": n_p[col.split("/")[1]]}
    table = markdown_table(results, METRICS + adaptation_rows(cfg.metrics) + ["N_p"])
    ratios = {}
    for col, res in results.items():
        sim = col.split("/")[0]
        base = results.get(f"{sim}/baseline")
        if base is not None:
            ratios[col] = {m: {"mean": res[m]["mean"] / base[m]["mean"]} for m in ("IAE", "CE", "IAR", "J_p")}
    paper = {
        f"{sim}/{name}": {m: {"mean": v} for m, v in vals.items()}
        for sim, cols in PAPER_TABLE_4.items()
        for name, vals in cols.items()
    }
    priors = {
        name: CONTROLLERS[name].prior(cfg.gains)
        for name in dict.fromkeys([*cfg.controllers, *cfg.population.controllers])
        if CONTROLLERS[name].prior
    }
    text = "# Manipulator: performance (eq5.1)\n\n" + table
    if priors:
        text += (
            "\nThe adaptive controllers start from: " + "; ".join(f"{name} {p}" for name, p in priors.items()) + ".\n"
        )
        log.info("priors: %s", priors)
    if ratios:
        text += "\n## Ratio to the baseline\n\n" + markdown_table(ratios, ["IAE", "CE", "IAR", "J_p"], digits=3)
    text += "\n## The paper's Table 4\n\n" + markdown_table(paper, ["IAE", "CE", "IAR", "J_p"])
    population = None
    if cfg.population.n_plants:
        population, pop_results = population_results(cfg.metrics, pop_values)
        pop = cfg.population
        pop_text = (
            f"# Population: {pop.n_plants} random plants within +-{cfg.env.uncertainty_pct:g} % (seed {pop.seed}, "
            f"{cfg.env.backend} backend)\n\n"
            "Median [95 % CI of the median, distribution-free] over the plants (eta: over the plants where the "
            "oracle_nod beats cgan_z0).\n\n"
            + median_table(population["median"], METRICS + adaptation_rows(cfg.metrics))
            + "\n## Mean +- 95 % CI (Student t) over the plants\n\n"
            + markdown_table(pop_results, METRICS + adaptation_rows(cfg.metrics))
        )
        if population["held"]:
            t0, t1 = cfg.metrics.rms_windows[-1]
            counts = ", ".join(f"{sim} {n} of {of}" for sim, (n, of) in population["held"].items())
            pop_text += (
                "\n## Over the plants the oracle holds\n\nMedian [95 % CI] over the plants where oracle_nod keeps RMS "
                f"x̃ ≤ {HOLD_TOL} rad over "
                f"[{t0:g}, {t1:g}] s ({counts}): the headline of adaptation (elsewhere RISE itself fails).\n\n"
                + median_table(population["median_held"], METRICS + adaptation_rows(cfg.metrics))
            )
        pop_text += divergence_text(population["diverged"], pop.n_plants)
        if population["ratio_to_baseline"]:
            pop_text += "\n## Paired ratio to the baseline (per plant, then mean +- 95 % CI)\n\n" + markdown_table(
                population["ratio_to_baseline"], ["IAE", "CE", "IAR", "J_p", "J_p below baseline"], digits=3
            )
        (out / "table_population.md").write_text(pop_text)
        text += "\n" + pop_text.replace("# Population", "## Population", 1).replace("\n## Paired", "\n### Paired")
    (out / "table.md").write_text(text)
    config = config_record(cfg)
    write_json({"config": config, "summary": results, "per_plant": raw, "population": population}, out / "metrics.json")
    log_run(
        cfg.logger,
        out,
        "manipulator",
        config,
        all_logs,
        cfg.run.log_every,
        any_env.dt,
        sorted(out.glob("F_*.png")),
        results,
    )
    log.info("results in %s\n%s", out, text)
    return results
