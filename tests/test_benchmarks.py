"""Every asv benchmark class imports and runs one quick iteration."""
import importlib
import os

import pytest


@pytest.fixture(scope="module")
def bench():
    os.environ["ENKMP_BENCH_SMOKE"] = "1"
    try:
        import benchmarks.bench_planners as module

        yield importlib.reload(module)
    finally:
        del os.environ["ENKMP_BENCH_SMOKE"]


def test_plan_step_benchmarks_run(bench):
    for planner in bench.SAMPLING:
        b = bench.SamplingPlanStep()
        b.setup(planner, "40", "50")
        b.time_plan_step(planner, "40", "50")
        b.peakmem_plan_step(planner, "40", "50")
    assert "ipopt" in bench.GRADIENT and "ipopt" not in bench.SAMPLING  # the registry says which is which
    for planner in bench.GRADIENT:
        b = bench.GradientPlanStep()
        b.setup(planner, "40")
        b.time_plan_step(planner, "40")


def test_closed_loop_benchmarks_track_numbers(bench):
    b = bench.ClosedLoop()
    b.setup("enks", "40", "50")
    assert b.track_total_cost("enks", "40", "50") > 0
    failures = b.track_failures("enks", "40", "50")
    assert isinstance(failures, int) and 0 <= failures <= 50 and b.track_collisions("enks", "40", "50") == 0
    assert b.track_total_cost.unit == "cost"
    with pytest.raises(NotImplementedError):
        b.setup("ipopt", "40", "100")


def test_overhead_script_runs(capsys):
    from benchmarks import enks_overhead

    enks_overhead.main(["--repeat", "1"])
    out = capsys.readouterr().out
    assert "ratio" in out and len(out.strip().splitlines()) == 7


def test_enks_vs_mppi_script_runs(capsys):
    from benchmarks import enks_vs_mppi

    enks_vs_mppi.main(["--repeat", "1", "--ensembles", "20", "--horizons", "10"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert "EnKS/MPPI" in lines[0] and "float64" in lines[0] and len(lines) == 2
    n, h, enks, mppi, ratio = lines[1].split()
    assert (n, h) == ("20", "10") and float(ratio) == pytest.approx(float(enks) / float(mppi), rel=0.02)
