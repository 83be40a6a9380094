"""Results store and sweeps: atomic runs, resume after a kill, Dask gives the same rows."""
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from enkmp.store import ResultsStore, StoreError
from enkmp.sweep import SweepError, load_sweep, run_sweep

SWEEP = """
planners = ["enks", "random_shooting"]
horizons = [15]
ensembles = [20, 40]
seeds = [0, 1]
steps = {steps}
[[families]]
base = "overtake"
count = 1
seed = 3
ranges = {{ "obstacles.0.speed" = [5.0, 9.0], "road.segments.1.1" = [150.0, 300.0] }}
"""

COMPARED = ("total_cost", "collisions", "margin_violations", "off_road", "failures", "min_obstacle_distance_m",
            "planner", "horizon", "ensemble", "seed", "steps", "scenario")


def _sweep_file(tmp_path, steps=8, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(SWEEP.format(steps=steps))
    return path


def _rows(db):
    with ResultsStore(db) as store:
        return {r["key"]: {k: r[k] for k in COMPARED} for r in store.runs()}


def test_grid_and_families(tmp_path):
    specs = load_sweep(_sweep_file(tmp_path))
    assert len(specs) == 1 * 2 * 1 * 2 * 2  # scenarios x planners x H x N x seeds
    assert len({s.key for s in specs}) == len(specs)
    speed = specs[0].scenario["obstacles"][0]["speed"]
    assert 5.0 <= speed <= 9.0 and speed != 7.0
    assert load_sweep(_sweep_file(tmp_path))[0].scenario == specs[0].scenario  # seeded: the same draw again


@pytest.mark.parametrize("text, field", [
    ("planners = ['nope']", "planners"),
    ("planners = ['enks']\nhorizons = [0]", "horizons"),
    ("planners = ['enks']\ncolour = 1", "colour"),
    ("planners = ['enks']\n[options.enks]\nbeta = -1.0", "options.enks"),
    ("planners = ['enks']\n[[families]]\nranges = { 'nothing.here' = [0, 1] }", "families[0].ranges"),
    ("planners = ['enks']\n[[families]]\nranges = { 'road.lane_width' = [-5.0, -4.0] }", "road.lane_width"),
])
def test_bad_sweep_files_name_the_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SweepError, match=field.replace("[", r"\[").replace("]", r"\]")):
        load_sweep(path)


def test_store_round_trip_and_resume(tmp_path):
    specs = load_sweep(_sweep_file(tmp_path))
    db = tmp_path / "r.db"
    with ResultsStore(db) as store:
        assert run_sweep(specs[:3], store, workers=1, progress=False) == 3
        assert run_sweep(specs, store, workers=1, progress=False) == len(specs) - 3  # the first three are skipped
        assert run_sweep(specs, store, workers=1, progress=False) == 0
        records = store.runs(planner="enks[ensemble=20]")
        assert len(records) == 2 and {r["seed"] for r in records} == {0, 1}
        series = store.series(records[0]["key"])
        assert series["states"].shape == (9, 4) and series["status"].shape == (8,)
        np.testing.assert_allclose(series["stage_cost"].sum(), records[0]["total_cost"])
    with pytest.raises(ValueError, match="unknown column"):
        ResultsStore(db).runs(colour="red")


def test_store_rejects_corrupt_and_foreign_files(tmp_path):
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"this is not a database at all" * 40)
    with pytest.raises(StoreError, match="not an SQLite database"):
        ResultsStore(garbage)
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as db:
        db.execute("CREATE TABLE people (name TEXT)")
    with pytest.raises(StoreError, match="not an enkmp results store"):
        ResultsStore(foreign)
    assert garbage.read_bytes().startswith(b"this is not")  # untouched


SCHEMA_3 = ("cold_steps", "cold_solve_time_s", "warm_median_solve_time_s", "warm_p95_solve_time_s", "wall_time_s",
            "cpu_time_s", "load_before", "load_after")  # the columns schema 3 added
SCHEMA_4 = ("traffic_max_decel", "min_rear_ttc_s")  # and schema 4
SCHEMA_5 = ("goal_reached", "goal_reached_step")  # and schema 5


@pytest.mark.parametrize("schema, missing", [("2", SCHEMA_3 + SCHEMA_4 + SCHEMA_5), ("3", SCHEMA_4 + SCHEMA_5),
                                             ("4", SCHEMA_5)])
def test_an_older_store_is_upgraded_in_place(tmp_path, monkeypatch, schema, missing):
    from types import SimpleNamespace

    from enkmp import store as store_module

    metrics = dict(store_module.METRICS)
    db = tmp_path / "old.db"
    config = {"scenario_name": "s", "horizon": 5, "seed": 0, "steps": 1, "version": "t"}
    episode = SimpleNamespace(states=np.zeros((2, 4)), status=("ok",), fallback=("",))
    with monkeypatch.context() as old:  # a store as that schema's enkmp wrote it
        old.setattr(store_module, "SCHEMA", schema)
        old.setattr(store_module, "METRICS", {k: v for k, v in metrics.items() if k not in missing})
        with ResultsStore(db) as store:
            key = store.put(config, {"planner": "p", "steps": 1, "total_cost": 3.0}, episode)
    with sqlite3.connect(db) as raw:
        assert not set(missing) & {row[1] for row in raw.execute("PRAGMA table_info(runs)")}
    with ResultsStore(db) as store:  # today's enkmp opens it, adding the columns, empty for the old run
        (record,) = store.runs()
        assert record["key"] == key and record["total_cost"] == 3.0
        assert all(name in record and record[name] is None for name in missing)
        new = store.put(dict(config, seed=1), {"planner": "p", "steps": 1, "total_cost": 4.0, "traffic_max_decel": 9.0,
                                               "min_rear_ttc_s": 1.5}, episode)
        assert [r["key"] for r in store.runs(traffic_max_decel=9.0)] == [new]
    with sqlite3.connect(db) as raw:
        assert dict(raw.execute("SELECT key, value FROM meta"))["schema"] == store_module.SCHEMA == "5"
    with ResultsStore(db) as store:  # and opens it again, now of today's schema
        assert len(store.runs()) == 2
    with sqlite3.connect(db) as raw:
        raw.execute("UPDATE meta SET value = '6' WHERE key = 'schema'")
    with pytest.raises(StoreError, match="schema '6'"):  # a newer one is refused, not guessed at
        ResultsStore(db)


def test_killed_sweep_resumes_without_loss_or_duplicates(tmp_path):
    path = _sweep_file(tmp_path, steps=150)
    db = tmp_path / "kill.db"
    cmd = [sys.executable, "-m", "enkmp", "sweep", str(path), "--db", str(db), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    done = 0
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        if db.exists():
            try:
                with sqlite3.connect(db, timeout=5) as con:
                    done = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
            except sqlite3.OperationalError:
                continue
            if done >= 2:
                break
    assert proc.poll() is None, "the sweep finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the process and its workers, no goodbye
    proc.wait()
    before = _rows(db)
    assert len(before) >= 2
    specs = load_sweep(path)
    assert len(before) < len(specs)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    after = _rows(db)
    assert set(after) == {s.key for s in specs}  # every run, once (the key is the primary key)
    assert all(after[k] == v for k, v in before.items())  # nothing finished before the kill was lost or redone
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM series").fetchone()[0] == len(specs)


def test_dask_gives_the_same_rows_as_local_processes(tmp_path):
    distributed = pytest.importorskip("dask.distributed", reason="the dask extra is not installed")
    specs = load_sweep(_sweep_file(tmp_path))
    local_db, dask_db = tmp_path / "local.db", tmp_path / "dask.db"
    with ResultsStore(local_db) as store:
        run_sweep(specs, store, workers=2, progress=False)
    with distributed.LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with ResultsStore(dask_db) as store:
            run_sweep(specs, store, scheduler=cluster.scheduler_address, progress=False)
    assert _rows(local_db) == _rows(dask_db)


def test_cli_sweep_status_summary_and_bad_input(tmp_path):
    path = _sweep_file(tmp_path, steps=4)
    db = tmp_path / "cli.db"
    run = lambda *a: subprocess.run([sys.executable, "-m", "enkmp", "sweep", str(path), "--db", str(db), *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=600)
    assert "0 of 8 runs done" in run("--status").stdout
    r = run("--workers", "1", "--quiet")
    assert r.returncode == 0 and "enks[ensemble=20]" in r.stdout and "collide" in r.stdout
    assert "8 of 8 runs done" in run("--status").stdout
    assert "random_shooting[ensemble=40]" in run("--summary").stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("planners = ['nope']")
    r = subprocess.run([sys.executable, "-m", "enkmp", "sweep", str(bad), "--db", str(tmp_path / "x.db")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "planners" in r.stderr and not (tmp_path / "x.db").exists()


def _overtake_spec(**changes):
    import dataclasses

    import scenarios
    from enkmp.sweep import RunSpec

    sc = scenarios.load("overtake")
    return dataclasses.replace(RunSpec(sc.name, sc.config, sc.source, "enks", {}, 40, 200, 0, 10), **changes)


def test_one_run_spelled_three_ways_has_one_key():
    import solvers

    default_alpha = solvers.options_of("enks")["alpha"]
    assert isinstance(default_alpha, float) and default_alpha.is_integer()
    spellings = [_overtake_spec(), _overtake_spec(options={"alpha": default_alpha}),
                 _overtake_spec(options={"alpha": int(default_alpha)})]
    assert len({s.key for s in spellings}) == 1
    # and what changes the run changes the key: an option, the seed, the threads
    assert _overtake_spec(options={"alpha": default_alpha / 2}).key != spellings[0].key
    assert _overtake_spec(seed=1).key != spellings[0].key
    assert _overtake_spec(threads=2).key != spellings[0].key


def test_the_key_names_the_weights_the_code_and_the_libraries(tmp_path, monkeypatch):
    import shutil

    from enkmp import provenance
    from scenarios.nn_model import default_weights_path

    base = _overtake_spec()
    # a scenario that names its own copy of the weights: same bytes, same key; other bytes, another
    weights = tmp_path / "weights.npz"
    shutil.copy(default_weights_path(), weights)
    own = _overtake_spec(scenario=dict(base.scenario, model=str(weights)), source=str(tmp_path / "s.toml"))
    assert own.config()["model_weights"] == base.config()["model_weights"]
    with np.load(weights) as data:
        arrays = {k: data[k] for k in data.files}
    first = next(k for k in arrays if arrays[k].dtype.kind == "f")
    arrays[first] = arrays[first] * (1 + 1e-6)
    np.savez(weights, **arrays)
    assert own.config()["model_weights"] != base.config()["model_weights"]
    # an edited planner source or another library version
    monkeypatch.setattr(provenance, "code_digest", lambda: "edited")
    edited = base.key
    monkeypatch.undo()
    real = provenance.library_versions()
    monkeypatch.setattr(provenance, "library_versions", lambda: dict(real, numpy="0.0"))
    older = base.key
    monkeypatch.undo()
    # another CPU model, BLAS build or Python (MPPI's numbers differed between an Intel and an AMD CPU)
    platform = provenance.platform_key()
    assert platform["cpu"] == provenance.cpu_model() and "blas" in platform["numpy"]
    others = []
    for field, value in (("cpu", "another CPU"), ("python", "CPython 0.0"), ("numpy", {"blas": "mkl 1"})):
        monkeypatch.setattr(provenance, "platform_key", lambda: dict(platform, **{field: value}))
        others.append(base.key)
        monkeypatch.undo()
    assert len({base.key, edited, older, *others}) == 6


def test_equal_values_spelled_two_ways_give_one_key():
    """MPPI's noise as one number or the same number per input runs the same: one key; a
    different value per input is another run."""
    from enkmp.sweep import RunSpec

    def spec(noise):
        import scenarios

        sc = scenarios.load("overtake")
        return RunSpec(sc.name, sc.config, sc.source, "mppi", {"noise": noise}, 15, 20, 0, 5)
    assert spec(0.03).key == spec([0.03, 0.03]).key == spec((0.03, 0.03)).key
    assert spec([0.03, 0.05]).key != spec(0.03).key


def test_an_option_that_changes_nothing_makes_no_new_key():
    """Ipopt's log switch, and sqp_rti's warm-step tolerance when a warm step takes one
    iteration whatever it is, give the run they do not change; where they act, a new key."""
    import dataclasses

    base = _overtake_spec(planner="ipopt", ensemble=None)
    assert dataclasses.replace(base, options={"verbose": True}).key == base.key
    assert dataclasses.replace(base, options={"tol": 1e-4}).key != base.key
    rti = dataclasses.replace(base, planner="sqp_rti")
    assert dataclasses.replace(rti, options={"tol": 1e-3}).key == rti.key
    several = dataclasses.replace(rti, options={"max_iter": 3})
    assert dataclasses.replace(several, options={"max_iter": 3, "tol": 1e-3}).key != several.key


def test_code_digest_follows_the_source(tmp_path, monkeypatch):
    from enkmp import provenance

    provenance.code_digest.cache_clear()
    before = provenance.code_digest()
    import solvers

    copy = tmp_path / "solvers"
    import shutil

    shutil.copytree(os.path.dirname(solvers.__file__), copy)
    (copy / "enks.py").write_text((copy / "enks.py").read_text() + "\n# edited\n")
    monkeypatch.setattr(solvers, "__file__", str(copy / "__init__.py"))
    provenance.code_digest.cache_clear()
    try:
        assert provenance.code_digest() != before
    finally:
        monkeypatch.undo()
        provenance.code_digest.cache_clear()
    assert provenance.code_digest() == before


def test_a_failing_run_is_an_error_row_and_the_sweep_goes_on(tmp_path, capsys):
    import dataclasses

    good = _overtake_spec(planner="random_shooting", ensemble=10, steps=3)
    # a scenario whose NN weights file is missing raises inside the worker
    bad = dataclasses.replace(good, scenario=dict(good.scenario, model="missing.npz"), source=str(tmp_path / "s.toml"))
    with ResultsStore(tmp_path / "r.db") as store:
        assert run_sweep([bad, good], store, workers=1, progress=False) == 2
        out = capsys.readouterr().out
        assert out.count("\n") == 1 and "run failed" in out and "missing.npz" in out
        assert [r["key"] for r in store.runs()] == [good.key]
        (error,) = store.runs(errors=True, planner=None)
        assert error["key"] == bad.key and "missing.npz" in error["error"]
        assert run_sweep([bad, good], store, workers=1, progress=False) == 0  # not retried on resume


def test_timings_taken_beside_other_runs_are_rerun_alone(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))  # an idle machine (in this process's runs)
    a = _overtake_spec(planner="random_shooting", ensemble=10, steps=3)
    b = _overtake_spec(planner="random_shooting", ensemble=10, steps=3, seed=1)
    with ResultsStore(tmp_path / "r.db") as store:
        assert run_sweep([a, b], store, workers=2, progress=False) == 2
        assert {r["concurrent"] for r in store.runs()} == {2}
        assert {r["threads"] for r in store.runs()} == {1} and all(r["machine"] for r in store.runs())
        assert run_sweep([a, b], store, workers=1, progress=False) == 0
        assert run_sweep([a, b], store, workers=1, progress=False, alone=True) == 2
        assert {r["concurrent"] for r in store.runs()} == {1} and len(store.runs()) == 2
        assert run_sweep([a, b], store, workers=1, progress=False, alone=True) == 0
        with pytest.raises(SweepError, match="alone"):
            run_sweep([_overtake_spec(planner="random_shooting", ensemble=10, steps=3, seed=2)], store, workers=2,
                      progress=False, alone=True)


def test_a_run_timed_under_load_is_not_shown_as_timed_alone(tmp_path, monkeypatch):
    """One worker, but the machine busy with other work (load average 3 on 2 cores): the row
    records its load, CPU and wall time; it is rerun by `alone`, and a table built from it
    says it was not timed alone."""
    from enkmp.store import timed_alone
    from paper_figures.common import conditions

    spec = _overtake_spec(planner="ieks", ensemble=None, steps=4)
    loads = iter([(3.0, 3.0, 3.0), (3.1, 3.0, 3.0)])
    monkeypatch.setattr(os, "getloadavg", lambda: next(loads))
    with ResultsStore(tmp_path / "r.db") as store:
        assert run_sweep([spec], store, workers=1, progress=False) == 1
        (row,) = store.runs()
        assert (row["concurrent"], row["load_before"], row["load_after"]) == (1, 3.0, 3.1)
        assert 0 < row["cpu_time_s"] and 0 < row["wall_time_s"]
        # cold: the first step and each after a fallback to the brake (no warm start there)
        fallback = list(store.series(row["key"])["fallback"])
        assert row["cold_steps"] == 1 + fallback[:-1].count("brake")
        assert row["warm_median_solve_time_s"] <= row["max_solve_time_s"]
        assert not timed_alone(row) and "1 OF 1 TIMED RUNS NOT TIMED ALONE" in conditions([row])
        monkeypatch.setattr(os, "getloadavg", lambda: (0.9, 0.9, 0.9))
        assert run_sweep([spec], store, workers=1, progress=False, alone=True) == 1  # rerun on an idle machine
        (row,) = store.runs()
        assert timed_alone(row) and "times from runs timed alone" in conditions([row])


def test_the_key_covers_every_effective_option():
    import dataclasses

    import solvers
    from paper_figures.common import spec

    base = spec("enks", 40, 200, 10)
    default_beta = solvers.options_of("enks", horizon=40)["beta"]
    same = dataclasses.replace(base, options={"beta": default_beta})
    other = dataclasses.replace(base, options={"beta": default_beta / 2})
    assert base.config()["planner_options"]["beta"] == default_beta
    assert same.config()["planner_options"] == base.config()["planner_options"]
    assert other.key != base.key


def test_a_failed_rerun_keeps_the_result_and_a_foreign_worker_is_refused(tmp_path, monkeypatch):
    from enkmp import sweep

    original = sweep.execute
    a = _overtake_spec(planner="random_shooting", ensemble=10, steps=3)
    b = _overtake_spec(planner="random_shooting", ensemble=10, steps=3, seed=1)
    with ResultsStore(tmp_path / "r.db") as store:
        run_sweep([a, b], store, workers=2, progress=False)
        monkeypatch.setattr(sweep, "execute", lambda spec: (spec.config(), None, "RuntimeError: flaky"))
        assert run_sweep([a], store, workers=1, progress=False, alone=True) == 1
        (row,) = store.runs(key=a.key)
        assert row["error"] is None and row["total_cost"] is not None and row["concurrent"] == 2
        # a worker whose code differs from this process's: its numbers are not stored under the key

        def foreign(spec):
            config, summary, episode = original(spec)
            return dict(config, code="another"), summary, episode

        monkeypatch.setattr(sweep, "execute", foreign)
        c = _overtake_spec(planner="random_shooting", ensemble=10, steps=3, seed=2)
        run_sweep([c], store, workers=1, progress=False)
        (error,) = store.runs(errors=True, key=c.key)
        assert error["error"] is not None and "differs" in error["error"]


ORPHAN_SCRIPT = '''
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from enkmp.sweep import exit_with_parent

def sleeper(path):
    with open(path, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(60)

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=exit_with_parent)
    pool.submit(sleeper, sys.argv[1])
    while not (os.path.exists(sys.argv[1]) and open(sys.argv[1]).read()):
        time.sleep(0.05)
    os._exit(9)  # killed: no pool shutdown
'''


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads the worker's state from /proc")
def test_a_sweeps_worker_ends_when_the_sweep_is_killed(tmp_path):
    """The pool's workers watch the sweep's process: when it is killed mid-run, its worker
    stops at once instead of running its episode on as an orphan."""
    script, marker = tmp_path / "orphan.py", tmp_path / "pid.txt"
    script.write_text(ORPHAN_SCRIPT)
    assert subprocess.run([sys.executable, str(script), str(marker)], timeout=60).returncode == 9
    status = Path(f"/proc/{int(marker.read_text())}/status")
    deadline = time.monotonic() + 10.0
    while status.exists() and "(zombie)" not in status.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not status.exists() or "(zombie)" in status.read_text()  # ended (this container's init may not reap it)


def test_a_spec_listed_twice_is_pending_once(tmp_path):
    from enkmp.sweep import pending

    a = _overtake_spec(planner="random_shooting", ensemble=10, steps=3)
    b = _overtake_spec(planner="random_shooting", ensemble=10, steps=3, seed=1)
    with ResultsStore(tmp_path / "r.db") as store:
        assert [s.key for s in pending([a, b, a], store)] == [a.key, b.key]
        assert run_sweep([a, b, a], store, workers=1, progress=False) == 2 and len(store.runs()) == 2
