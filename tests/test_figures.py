"""paper_figures: every script runs on a tiny store and writes non-empty PNG and PDF; the
table's numbers are the store's."""
import subprocess
import sys

import pytest

from enkmp.store import ResultsStore
from paper_figures import FIGURES, table1

GRID = dict(horizons=(10,), ensembles=(20,))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("figs") / "tiny.db"
    with ResultsStore(path) as s:
        yield s


@pytest.mark.parametrize("name", [f for f in FIGURES if f != "table1"])
def test_every_figure_writes_png_and_pdf(name, store, tmp_path):
    import importlib

    module = importlib.import_module(f"paper_figures.{name}")
    assert module.__doc__ and "paper" in module.__doc__.lower()  # says what it redraws and what differs
    kw = {"fig1_trajectories": dict(horizon=10, ensemble=20), "fig2_controls": dict(horizon=10, ensembles=(20,)),
          "fig3_cost": dict(horizons=(10,), ensembles=(20,)), "pareto": dict(GRID, planners=("ipopt", "enks", "mppi")),
          "uncertainty": dict(horizon=10, ensemble=20)}[name]
    paths = module.make(store, tmp_path, steps=5, progress=False, **kw)
    assert {p.suffix for p in paths} == {".png", ".pdf"}
    assert all(p.stat().st_size > 1000 for p in paths)


def test_table1_numbers_are_the_stores(store, tmp_path):
    """Two seeds: a stochastic planner's cells are the mean over its seeds and a 95 %
    bootstrap interval, its cost change is paired per seed with Ipopt's one run; a
    deterministic planner runs once; the times are the seed-0 run's."""
    import numpy as np

    from enkmp.suite import bootstrap_interval

    paths = table1.make(store, tmp_path, steps=5, progress=False, planners=("ipopt", "ieks", "enks", "random_shooting"),
                        seeds=(0, 1), **GRID)
    text = paths[0].read_text()
    runs = store.runs(steps=5, horizon=10)
    ipopt = next(r for r in runs if r["planner"] == "ipopt")
    enks = sorted((r for r in runs if r["planner"] == "enks[ensemble=20]"), key=lambda r: r["seed"])
    assert [r["seed"] for r in enks] == [0, 1] and sum(r["planner"] == "ieks" for r in runs) == 1
    row = next(line for line in text.splitlines() if "| EnKS (N = 20)" in line).split("|")
    costs = [r["total_cost"] for r in enks]
    lo, hi = bootstrap_interval(costs, np.mean)
    assert row[3].strip() == "2" and row[4].strip() == f"{np.mean(costs):,.1f} [{lo:,.1f}, {hi:,.1f}]"
    change = [100 * (c / ipopt["total_cost"] - 1) for c in costs]
    assert row[5].strip().startswith(f"{np.mean(change):+.1f} [")
    assert row[9].strip() == f"{enks[0]['mean_solve_time_s']:.4f}"  # seed 0's time
    rows = [line for line in text.splitlines() if "| IEKS (Gauss-Newton smoother)" in line]
    assert len(rows) == 1 and rows[0].split("|")[3].strip() == "1 (deterministic)"
    ieks = next(r for r in runs if r["planner"] == "ieks")
    assert rows[0].split("|")[4].strip() == f"{ieks['total_cost']:,.1f}"
    assert "seeds 0, 1" in text and "Optimization (Ipopt)" in text and "\\toprule" in paths[1].read_text()


def test_table1_times_every_seed_when_asked(tmp_path, monkeypatch):
    """time_every_seed, from runs made two at a time: every seed's run is re-timed alone, the
    mean step reads the mean and 95 % bootstrap interval over the seeds (four: with fewer a
    percentile interval is the min and max), the time change is that of the means, and the
    footer names the timed seeds; a deterministic planner's one run stays a point. Without it,
    seed 0's time alone (the load is pinned low, so nothing else is re-timed)."""
    import os

    import numpy as np

    from enkmp.store import timed_alone
    from enkmp.suite import bootstrap_interval
    from enkmp.sweep import run_sweep

    monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    grid = dict(planners=("ipopt", "enks"), seeds=(0, 1, 2, 3), **GRID)
    with ResultsStore(tmp_path / "t.db") as store:
        run_sweep(table1.specs(5, **grid), store, workers=2, progress=False)
        assert any(not timed_alone(r) for r in store.runs())  # two at a time: not alone
        text = table1.make(store, tmp_path, steps=5, progress=False, time_every_seed=True, **grid)[0].read_text()
        runs = store.runs(steps=5, horizon=10)
        assert len(runs) == 5 and all(timed_alone(r) for r in runs)
        enks = sorted((r for r in runs if r["planner"] == "enks[ensemble=20]"), key=lambda r: r["seed"])
        ipopt = next(r for r in runs if r["planner"] == "ipopt")
        times = [r["mean_solve_time_s"] for r in enks]
        lo, hi = bootstrap_interval(times, np.mean)
        row = next(line for line in text.splitlines() if "| EnKS (N = 20)" in line).split("|")
        assert row[9].strip() == f"{np.mean(times):.4f} [{lo:.4f}, {hi:.4f}]"
        assert row[10].strip() == f"{100 * (np.mean(times) / ipopt['mean_solve_time_s'] - 1):+.1f}"
        warm = np.mean([r["warm_median_solve_time_s"] for r in enks])
        cold = np.mean([r["cold_solve_time_s"] for r in enks])
        assert row[11].strip().startswith(f"{1e3 * warm:.1f} / ") and row[12].strip() == f"{1e3 * cold:.1f}"
        line = next(line for line in text.splitlines() if "| Optimization (Ipopt)" in line).split("|")
        assert "[" not in line[9] and ", seeds 0-3; machine" in text
        default = table1.make(store, tmp_path, steps=5, progress=False, **grid)[0].read_text()
        seed0 = next(r for r in store.runs(steps=5, horizon=10) if r["planner"] == "enks[ensemble=20]" and r["seed"] == 0)
        row = next(line for line in default.splitlines() if "| EnKS (N = 20)" in line).split("|")
        assert row[9].strip() == f"{seed0['mean_solve_time_s']:.4f}" and ", seed 0; machine" in default


def test_time_every_seed_is_table_is_not_the_suites(tmp_path):
    from enkmp_cli import main

    assert main(["compare", "--suite", "--time-every-seed", "--db", str(tmp_path / "r.db")]) == 2


@pytest.mark.parametrize("flag", [True, False])
def test_compare_passes_time_every_seed_to_the_table(flag, tmp_path, monkeypatch):
    from enkmp_cli import main

    seen = []

    def make(store, out, steps=500, workers=1, progress=True, seeds=(0,), time_every_seed=False, **grid):
        seen.append(time_every_seed)
        path = tmp_path / "table1.md"
        path.write_text("table\n")
        return [path]

    monkeypatch.setattr(table1, "make", make)
    monkeypatch.setattr("paper_figures.pareto.make", lambda *a, **k: [])
    args = ["compare", "--steps", "3", "--horizons", "10", "--ensembles", "20", "--planners", "ieks,mppi",
            "--db", str(tmp_path / "r.db"), "--out", str(tmp_path), "--quiet"] + (["--time-every-seed"] if flag else [])
    assert main(args) == 0 and seen == [flag]


def test_pareto_points_are_table1s_rows(store):
    """Over four seeds (with two or three a 95 % percentile interval of the mean is the min and
    max, so a min-max range would pass) the cost point is the
    mean of the seeds' runs with its bootstrap interval, the time is seed 0's; a deterministic
    planner is one run with no bar; the count of times not taken alone comes from the store."""
    import numpy as np

    from enkmp.store import timed_alone
    from enkmp.suite import bootstrap_interval
    from paper_figures import pareto

    data = pareto.points(store, steps=5, progress=False, planners=("ipopt", "enks"), seeds=(0, 1, 2, 3), **GRID)
    runs = store.runs(steps=5, horizon=10)
    enks = sorted((r for r in runs if r["planner"] == "enks[ensemble=20]"), key=lambda r: r["seed"])
    costs = [r["total_cost"] for r in enks]
    assert len(costs) == 4 and len(set(costs)) == 4
    (N, t, mean, lo, hi), = data[10]["EnKS"]
    assert N == 20 and mean == np.mean(costs) and (lo, hi) == bootstrap_interval(costs, np.mean)
    assert min(costs) <= lo < hi <= max(costs) and (lo, hi) != (min(costs), max(costs))
    assert t == 1e3 * enks[0]["mean_solve_time_s"]
    ipopt = next(r for r in runs if r["planner"] == "ipopt")
    assert data[10]["Optimization (Ipopt)"] == [(None, 1e3 * ipopt["mean_solve_time_s"], ipopt["total_cost"],
                                                ipopt["total_cost"], ipopt["total_cost"])]
    assert data["not_alone"] == sum(not timed_alone(r) for r in (ipopt, enks[0]))


@pytest.mark.parametrize("load, not_alone", [(0.5, 0), (3.0, 1)])
def test_pareto_counts_the_times_not_taken_alone(load, not_alone, tmp_path, monkeypatch):
    import os

    from paper_figures import pareto

    monkeypatch.setattr(os, "getloadavg", lambda: (load, load, load))
    with ResultsStore(tmp_path / "r.db") as s:
        data = pareto.points(s, steps=3, progress=False, planners=("ieks",), **GRID)
    assert data["not_alone"] == not_alone and list(data[10]) == ["IEKS (Gauss-Newton smoother)"]


def test_the_footer_sums_the_runs_wall_time(tmp_path):
    from paper_figures.common import conditions, ensure, spec

    with ResultsStore(tmp_path / "r.db") as s:
        runs = ensure(s, [spec("ieks", 10, None, 3, seed=0), spec("mppi", 10, 20, 3, seed=1)], progress=False)
    assert len(runs) == 2 and "of runs summed over 2;" in conditions(runs)
    assert "1 h 10 min of runs summed over 2;" in conditions([dict(r, wall_time_s=w) for r, w in zip(runs, (1800.0, 2400.0))])
    assert "40 s of runs summed" in conditions([dict(r, wall_time_s=20.0) for r in runs])
    assert "of runs summed" not in conditions([runs[0], dict(runs[1], wall_time_s=None)])  # an older store's row


@pytest.mark.parametrize("command", ["compare", "figures"])
def test_seeds_reach_the_pareto_figure(command, tmp_path, monkeypatch):
    """`compare --seeds S` and `figures --seeds S` draw the cost-against-time figure over
    seeds 0..S-1, as the table."""
    from enkmp_cli import main
    from paper_figures import pareto

    seen = []

    def make(store, out, steps=500, workers=1, progress=True, seeds=(0,), **grid):
        seen.append(tuple(seeds))
        return []

    monkeypatch.setattr(pareto, "make", make)
    args = ["--steps", "3", "--seeds", "2", "--db", str(tmp_path / "r.db"), "--out", str(tmp_path), "--quiet"]
    if command == "compare":
        args += ["--horizons", "10", "--ensembles", "20", "--planners", "ieks,mppi"]
    else:
        args = ["pareto"] + args
    assert main([command, *args]) == 0
    assert seen == [(0, 1)]


def test_cli_compare_and_figures(tmp_path):
    db, out = tmp_path / "c.db", tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "enkmp", "compare", "--steps", "4", "--horizons", "10", "--ensembles",
                        "20", "--planners", "ipopt,enks", "--db", str(db), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "| 10 | EnKS (N = 20) |" in r.stdout and "iterative" not in r.stdout
    for name in ("table1.md", "fig1_trajectories.png", "fig2_controls.pdf", "fig3_cost.png", "pareto.png", "uncertainty.pdf"):
        assert (out / name).stat().st_size > 0, name
    r = subprocess.run([sys.executable, "-m", "enkmp", "figures", "nope", "--db", str(db)], capture_output=True, text=True)
    assert r.returncode == 2 and "nope" in r.stderr
    r = subprocess.run([sys.executable, "-m", "enkmp", "compare", "--horizons", "x"], capture_output=True, text=True)
    assert r.returncode == 2


def test_scripts_run_as_modules(tmp_path):
    r = subprocess.run([sys.executable, "-m", "paper_figures.fig3_cost", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "Fig. 3" in r.stdout


def test_tuning_eval_pairs_tuned_and_code_defaults_per_seed(store, tmp_path, monkeypatch):
    """Each planner with a record runs its tuned settings and its code defaults on the same
    seeds; the change is paired per seed; a deterministic planner runs once."""
    import numpy as np

    import solvers
    from paper_figures import tuning_eval

    records = {r["planner"]: r for r in tuning_eval.records_on_disk()}
    enks = dict(records["enks"], budget=dict(records["enks"]["budget"], ensemble=20))
    assert tuning_eval.code_options(enks) == {k: solvers.code_defaults("enks")[k] for k in enks["options"]}
    monkeypatch.setattr(tuning_eval, "records_on_disk", lambda: [enks, records["ieks"]])
    planned = tuning_eval.specs([enks, records["ieks"]], steps=5, horizons=(10,), seeds=(0, 1))
    assert [(p, setting, s.seed) for p, _, setting, s in planned] == [
        ("enks", "tuned", 0), ("enks", "tuned", 1), ("enks", "code", 0), ("enks", "code", 1),
        ("ieks", "tuned", 0), ("ieks", "code", 0)]
    tuned, code = planned[0][3], planned[2][3]
    assert tuned.key != code.key and solvers.make("enks", **code.make_options).beta == solvers.code_defaults("enks")["beta"]
    path, = tuning_eval.make(store, tmp_path, steps=5, progress=False, seeds=(0, 1), horizons=(10,))
    by_key = {r["key"]: r for r in store.runs()}
    costs = {(p, setting, s.seed): by_key[s.key]["total_cost"] for p, _, setting, s in planned}
    row = next(line for line in path.read_text().splitlines() if line.startswith("| `enks` | 10 |")).split("|")
    change = [100 * (costs["enks", "tuned", k] / costs["enks", "code", k] - 1) for k in (0, 1)]
    assert row[4].strip() == "2" and row[7].strip().startswith(f"{np.mean(change):+.1f} [")
    assert row[6].strip().startswith(f"{np.mean([costs['enks', 'tuned', k] for k in (0, 1)]):,.1f} [")
    ieks = next(line for line in path.read_text().splitlines() if line.startswith("| `ieks` | 10 |")).split("|")
    assert ieks[7].strip() == "same settings"  # its record keeps the code defaults: one run, not a measured +0.0


def test_stored_table_names_the_iterative_scheme_apart(store, tmp_path):
    """`paper_figures.stored_table` on a store with Algorithm 1 and the iterative scheme: two
    rows under two labels (the iterative rows never carry Algorithm 1's), paired with Ipopt."""
    from enkmp.sweep import run_sweep
    from paper_figures.common import spec
    from paper_figures import stored_table

    specs = [spec("ipopt", 10, None, 5), spec("enks", 10, 20, 5),
             spec("enks", 10, 20, 5, options={"scheme": "iterative"}),
             spec("enks", 10, 20, 5, seed=1, options={"scheme": "iterative"})]
    run_sweep(specs, store, workers=1, progress=False)
    stored_table.main(["--db", str(store.path), "--out", str(tmp_path)])
    text = (tmp_path / "table.md").read_text()
    assert "| EnKS (N = 20) |" in text and "| IES-LM, K = 3 (N = 20) | 2 |" in text
    iterative = next(line for line in text.splitlines() if "IES-LM" in line).split("|")
    assert iterative[5].strip() != "---"  # paired with Ipopt's run


def test_the_label_names_the_iterative_schemes_options():
    from paper_figures.common import label

    def row(**options):
        return {"config": {"planner": "enks", "planner_options": dict(scheme="iterative", **options)}, "ensemble": 50}

    assert label(row()) == "IES-LM, K = 3 (N = 50)"
    assert label(row(draw_correlation=0.9, iterations=6)) == "IES-LM, K = 6, draws correlated 0.9 (N = 50)"
    assert label(row(draw_correlation=0.0)) == "IES-LM, K = 3 (N = 50)"
    # the barrier and the draws' scale where they are not the scheme's own defaults (Algorithm
    # 1's tuned record is not the iterative scheme's: beta 20 is its default, so unnamed)
    assert label(row(init_spread=0.25, r_eta=0.001, beta=20.0, cold_iterations=20)) == \
        "IES-LM, K = 3, 20 cold, init_spread 0.25, r_eta 0.001 (N = 50)"
