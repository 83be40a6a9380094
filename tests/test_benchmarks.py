"""Every asv benchmark class imports and runs one quick iteration."""
import importlib
import os

import numpy as np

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
    from solvers.ipopt import structure_key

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
        w = bench.WarmGradientPlanStep()
        w.setup(planner, "40")
        # the step after the mid-episode one, warm started from its plan shifted
        assert w.problem.warm_start is not None and not np.allclose(w.problem.x0, b.problem.x0)
        np.testing.assert_array_equal(w.problem.warm_start[:-1], w.previous.controls[1:])
        # ... and the planner takes the warm path: its last solve has this problem's structure
        # (a planner that keeps no solve between plans, ieks, takes it from the warm start alone)
        if hasattr(w.planner, "_last"):
            assert w.planner._last is not None and w.planner._last[0] == structure_key(w.problem)
        w.time_plan_step(planner, "40")


def test_closed_loop_benchmarks_track_numbers(bench):
    b = bench.ClosedLoop()
    b.setup("enks", "40", "50")
    assert b.track_total_cost("enks", "40", "50") > 0
    failures = b.track_failures("enks", "40", "50")
    assert isinstance(failures, int) and 0 <= failures <= 50 and b.track_collisions("enks", "40", "50") == 0
    assert b.track_total_cost.unit == "cost"
    with pytest.raises(NotImplementedError):
        b.setup("ipopt", "40", "100")


def _assert_names_its_run(line):
    """A timing benchmark's last line names the machine, the code, the libraries, the threads
    and the load (benchmarks.common.provenance_line)."""
    import numpy as np
    import torch

    from enkmp.provenance import code_digest, machine

    assert line.startswith("# " + machine()) and code_digest()[:12] in line
    assert f"numpy {np.__version__}" in line and f"torch {torch.__version__}" in line
    assert "torch 1;" in line  # the thread count in force: the benchmark pinned one


def test_overhead_script_runs(capsys):
    from benchmarks import enks_overhead

    enks_overhead.main(["--repeat", "1"])
    out = capsys.readouterr().out
    assert "ratio" in out and len(out.strip().splitlines()) == 8
    _assert_names_its_run(out.strip().splitlines()[-1])


def test_enks_vs_mppi_script_runs(capsys):
    from benchmarks import enks_vs_mppi

    enks_vs_mppi.main(["--repeat", "1", "--ensembles", "20", "--horizons", "10"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert "EnKS/MPPI" in lines[0] and "float64" in lines[0] and len(lines) == 3
    _assert_names_its_run(lines.pop())
    n, h, enks, mppi, ratio = lines[1].split()
    assert (n, h) == ("20", "10") and float(ratio) == pytest.approx(float(enks) / float(mppi), rel=0.02, abs=0.01)  # both printed to 2 decimals
    assert "tuned" in lines[0]


def test_enks_vs_mppi_times_the_variant_it_is_given(capsys, monkeypatch):
    """`--options` reaches the EnKS planner that is timed (and the header names it)."""
    from benchmarks import enks_vs_mppi
    from solvers.enks import EnKS

    seen = []
    original = EnKS.plan
    monkeypatch.setattr(EnKS, "plan", lambda self, problem: seen.append(self.scheme) or original(self, problem))
    enks_vs_mppi.main(["--repeat", "1", "--ensembles", "20", "--horizons", "10", "--options", "scheme=iterative"])
    assert "scheme" in capsys.readouterr().out.splitlines()[0]
    assert seen and set(seen) == {"iterative"}


@pytest.mark.parametrize("options", [{}, {"passes": 2}], ids=["algorithm1", "passes=2"])
def test_enks_profile_sees_every_part_and_leaves_the_planner_as_it_was(options):
    import numpy as np

    import solvers
    import solvers.enks
    from benchmarks import enks_profile
    from benchmarks.common import mid_episode_problem

    p = enks_profile.profile(20, 10, repeat=2, options=options)
    parts = (*enks_profile.PARTS, "updates, rest")
    # every wrapped call is reached (a renamed method would show as a silent 0), and the
    # parts timed directly stay inside the step
    assert all(p[part] > 0 for part in enks_profile.PARTS), p
    assert p["updates, rest"] > 0 and set(parts) < set(p)
    _, problem = mid_episode_problem(10)
    timed, plain = (solvers.make("enks", ensemble=20, **options) for _ in range(2))
    timed.reset(3), plain.reset(3)
    undo = enks_profile.instrument(timed, enks_profile._Timed())
    first = timed.plan(problem).controls
    undo()
    assert solvers.enks.VirtualSystem is solvers.virtual_system.VirtualSystem
    assert not {"_gain", "_normal", "_model"} & set(timed.__dict__)
    assert solvers.base.Plan.from_controls.__func__.__name__ == "from_controls"
    np.testing.assert_array_equal(first, plain.plan(problem).controls)  # timers change no number
    np.testing.assert_array_equal(timed.plan(problem).controls, plain.plan(problem).controls)


def test_nested_timers_charge_each_part_its_own_time():
    import time

    from benchmarks.enks_profile import _Timed

    timer = _Timed()
    inner = timer.wrap("inner", lambda: time.sleep(0.1))

    def outer_fn():
        time.sleep(0.05)
        inner()
    timer.wrap("outer", outer_fn)()
    # inclusive timing would give outer >= 0.15
    assert timer.seconds["inner"] >= 0.1 and 0.05 <= timer.seconds["outer"] < 0.1, dict(timer.seconds)


def test_ipopt_build_script_compares_the_builds(capsys):
    """Two builds at a short horizon: one table row each, the costs checked against sx's."""
    from benchmarks import ipopt_build

    ipopt_build.main(["--repeat", "1", "--horizons", "10", "--builds", "sx,mx"])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 10 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["sx", "mx"], out
    assert "costs agree" in out and "load average before" in out

