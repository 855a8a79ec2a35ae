"""A diverging plant: the error survives processes, and a population marks the plant and carries on."""

import math
import pickle

import pytest
import torch

from metarl.analysis.metrics import MetricsConfig
from metarl.envs import SimulationDiverged, TrackingEnvConfig
from metarl.loop.controllers import GainsConfig
from metarl.loop.experiment import run_controller, run_jobs
from metarl.outcomes import DIVERGED


def test_simulation_diverged_survives_pickling():
    err = SimulationDiverged(
        "simulation diverged at t = 1.2340 s: the plant state diverged (plants [3])", 1.234, {"x": [[1e3, 0.0]]}
    )
    err.log = {"x": torch.ones(2, 3)}
    back = pickle.loads(pickle.dumps(err))
    assert (
        type(back) is SimulationDiverged
        and str(back) == str(err)
        and back.t == 1.234
        and back.state == {"x": [[1e3, 0.0]]}
    )
    assert torch.equal(back.log["x"], err.log["x"])


def test_the_error_crosses_a_process_pool_intact():
    cfg = TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=50.0, seed=3, max_velocity=0.05)
    ok = TrackingEnvConfig(backend="torch", batch_size=2, t_final=0.3, uncertainty_pct=50.0, seed=3)
    jobs = [
        dict(names=["rise"], env_cfg=env, gains=GainsConfig(), metrics=MetricsConfig(rms_windows=[]), progress=False)
        for env in (ok, cfg)
    ]
    with pytest.raises(SimulationDiverged) as here:
        run_jobs(jobs[1:], workers=1)
    with pytest.raises(SimulationDiverged) as there:
        run_jobs(jobs, workers=2)
    assert (
        str(there.value) == str(here.value)
        and there.value.t == here.value.t
        and "simulation diverged at t = " in str(there.value)
    )
    assert there.value.log is not None and there.value.log.shape == here.value.log.shape


@pytest.mark.parametrize("engine", ["modules", "fused"])
def test_a_population_holds_the_diverging_plants_and_runs_the_others_on(engine):
    # rise with a velocity box some plants leave: they are marked at the time their |x_dot| first crosses it (read
    # off a run in the full box), and the plants that stay have exactly the metrics of that run (an RMS window past the
    # first divergence included: the held plants' samples count in it, or the window would be dropped for every plant)
    base = dict(backend="torch", batch_size=6, t_final=1.5, uncertainty_pct=50.0, seed=4)
    free_log, free = run_controller(
        "rise",
        TrackingEnvConfig(**base),
        GainsConfig(),
        MetricsConfig(rms_windows=[[1.0, 1.5]]),
        progress=False,
        engine="modules",
    )
    speed = free_log["x_dot"].abs().amax(-1)  # (B, T): the state logged at the start of each period
    peaks = speed.amax(-1).sort().values
    vmax = float(
        0.5 * (peaks[2] + peaks[3])
    )  # half the plants cross it, none within rounding of it (a median would be one plant's peak)
    boxed_log, boxed = run_controller(
        "rise",
        TrackingEnvConfig(**base, max_velocity=vmax, on_divergence="hold"),
        GainsConfig(),
        MetricsConfig(rms_windows=[[1.0, 1.5]]),
        progress=False,
        engine=engine,
    )
    gone = torch.isfinite(boxed[DIVERGED])
    assert 0 < int(gone.sum()) < 6 and "rms_1_1.5" in boxed
    t = free_log["t"][0, :, 0]
    for p in range(6):
        crossed = (speed[p] > vmax).nonzero()
        if gone[p]:  # the state after period k is logged at k + 1: the env marks the end of the period, t_{k+1}
            assert boxed[DIVERGED][p] == pytest.approx(float(t[int(crossed[0])]), abs=1e-9)
            assert all(math.isnan(float(v[p])) for m, v in boxed.items() if m != DIVERGED)
        else:
            assert len(crossed) == 0
            for m, v in free.items():
                torch.testing.assert_close(boxed[m][p], v[p], rtol=1e-12, atol=1e-12, equal_nan=True)


def test_the_population_table_says_how_many_and_which():
    from metarl.analysis import population as manipulator

    vals = {
        "IAE": torch.tensor([1.0, math.nan, 3.0]),
        "CE": torch.tensor([1.0, math.nan, 1.0]),
        "IAR": torch.ones(3),
        "J_p": torch.tensor([2.0, math.nan, 4.0]),
        DIVERGED: torch.tensor([math.inf, 2.5, math.inf]),
    }
    base = {
        "IAE": torch.full((3,), 2.0),
        "CE": torch.ones(3),
        "IAR": torch.ones(3),
        "J_p": torch.full((3,), 3.0),
        DIVERGED: torch.full((3,), math.inf),
    }
    population, summary = manipulator.population_results(MetricsConfig(), {"sim1": {"oracle": vals, "baseline": base}})
    assert population["diverged"] == {"sim1/oracle": {"count": 1, "of": 3, "plants": [1], "t": [2.5]}}
    assert (
        summary["sim1/oracle"]["IAE"]["n"] == 2
        and summary["sim1/oracle"]["IAE"]["mean"] == 2.0
        and DIVERGED not in summary["sim1/oracle"]
    )
    assert (
        population["ratio_to_baseline"]["sim1/oracle"]["J_p below baseline"]["mean"] == 0.5
    )  # over the 2 plants both kept
    text = manipulator.divergence_text(population["diverged"], 3)
    assert "| sim1/oracle | 1 of 3 | 1 (2.50 s) |" in text
    assert "Every plant stayed" in manipulator.divergence_text({}, 3)
