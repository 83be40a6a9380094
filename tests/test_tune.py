"""Equal tuning: seeded Optuna searches, a training set apart from the evaluated scenarios,
and tuned settings that every entry point reads through `solvers.make`."""
import itertools
import json
import subprocess
import sys

import pytest

import solvers

optuna = pytest.importorskip("optuna", reason="the tune extra (Optuna) is not installed")

from enkmp import tune as tuning  # noqa: E402


SMALL = dict(variants=1, steps=4, horizons=(10,), ensemble=8, seeds=2, rescore=2, rescore_variants=1, progress=False)


def test_the_same_seed_gives_the_same_search():
    a = tuning.tune("random_shooting", trials=3, seed=5, **SMALL)
    b = tuning.tune("random_shooting", trials=3, seed=5, **SMALL)
    c = tuning.tune("random_shooting", trials=3, seed=6, **SMALL)
    assert [h["options"] for h in a["history"]] == [h["options"] for h in b["history"]]
    assert a["options"] == b["options"] and a["score"] == b["score"]
    assert [h["options"] for h in a["history"]] != [h["options"] for h in c["history"]]
    # the search starts from the planner's own defaults, so it can only improve on them
    assert a["history"][0]["options"] == {"penalty": solvers.code_defaults("random_shooting")["penalty"]}
    assert a["budget"] == {"trials": 3, "episodes_per_trial": 2, "steps": 4, "horizons": [10], "ensemble": 8,
                           "seeds": [0, 1], "variants": 1}
    # a stochastic planner runs every seed of every episode; the re-score runs fresh seeds on a held-out variant
    assert [e["seed"] for e in a["history"][0]["episodes"]] == [0, 1]
    assert a["rescore"]["seeds"] == [2, 3] and a["rescore"]["variants"] == ["overtake~tune.0.1"]
    assert a["training"]["variants"] == ["overtake~tune.0.0"]
    assert {e["variant"] for c in a["rescore"]["candidates"] for e in c["episodes"]} == {"overtake~tune.0.1"}
    both = tuning.tune("random_shooting", trials=1, **dict(SMALL, horizons=(8, 10), rescore=0))
    assert both["budget"]["episodes_per_trial"] == 4 and [e["horizon"] for e in both["history"][0]["episodes"]] == [8, 8, 10, 10]


def test_a_deterministic_planner_runs_one_seed_per_episode():
    record = tuning.tune("ipopt", trials=1, **dict(SMALL, steps=2, horizons=(8,), rescore=1))
    assert record["training"]["seeds"] == [0] and record["rescore"]["seeds"] == [2]
    assert all(len(h["episodes"]) == 1 for h in record["history"])


def test_training_variants_are_not_the_evaluated_scenarios():
    import scenarios

    training = tuning.training_scenarios(3)
    assert len({name for name, _, _ in training}) == 3 and all("~tune." in name for name, _, _ in training)
    base = scenarios.load(tuning.TRAINING_FAMILY)
    assert all(config != base.config for _, config, _ in training)
    evaluated = [c for _, c, _ in scenarios.variants(base, 20, seed=0, split="eval")]
    assert not any({**config, "name": ""} == {**e, "name": ""} for _, config, _ in training for e in evaluated)


def test_safety_is_a_constraint_not_a_price():
    safe = {"total_cost": 10.0, "collisions": 0, "margin_violations": 0, "off_road": 0, "failures": 0}
    unsafe = dict(safe, total_cost=1.0, collisions=1, margin_violations=2, failures=1)
    assert tuning.score([safe, safe]) == {"cost": 20.0, "unsafe": 0}
    assert tuning.score([safe, unsafe]) == {"cost": 11.0, "unsafe": 4}
    assert tuning.score([dict(safe, total_cost=float("nan"))])["unsafe"] == 1  # a blown-up run is not safe
    # however much cheaper, a trial with an unsafe step ranks below every safe one
    entries = [tuning.score([safe] * 100), tuning.score([unsafe]), tuning.score([dict(unsafe, collisions=0, failures=0)])]
    assert sorted(entries, key=tuning.rank) == [entries[0], entries[2], entries[1]]


def _fake_episodes(costs):
    """`_episodes` answering from a table: option penalty -> (cost, unsafe steps) on the
    training variants and on the re-score's held-out ones."""
    def episodes(planner, options, training, steps, horizons, ensemble, seeds=(0,)):
        held_out = any(name.endswith(".1") for name, _, _ in training)
        cost, unsafe = costs[round(options["penalty"])][held_out]
        return [{"total_cost": cost, "collisions": unsafe, "margin_violations": 0, "off_road": 0, "failures": 0,
                 "mean_solve_time_s": 0.0, "variant": training[0][0], "horizon": H, "seed": s}
                for H in horizons for s in seeds]
    return episodes


def test_the_choice_is_the_best_safe_trial_on_the_re_score(monkeypatch):
    penalties = itertools.cycle([1e3, 1e4, 1e5, 1e6, 1e7])
    monkeypatch.setattr(tuning.Param, "suggest", lambda self, trial, name: next(penalties))
    monkeypatch.setattr(solvers, "code_defaults", lambda name: {"penalty": 1e3})
    costs = {1000: ((50.0, 0), (50.0, 0)),  # the code defaults
             10000: ((1.0, 3), (1.0, 3)),  # cheapest, unsafe: never chosen
             100000: ((20.0, 0), (90.0, 0)),  # the search's best safe trial, worse on held-out data
             1000000: ((30.0, 0), (40.0, 0)),  # second in the search, best on the re-score
             10000000: ((35.0, 0), (35.0, 2))}
    monkeypatch.setattr(tuning, "_episodes", _fake_episodes(costs))
    record = tuning.tune("random_shooting", trials=5, **dict(SMALL, rescore=2))
    assert [c["trial"] for c in record["rescore"]["candidates"]] == [2, 3, 0]  # best 2 safe, then the code defaults
    assert record["chosen_trial"] == 3 and record["options"] == {"penalty": 1e6}
    assert record["score"] == {"cost": 40.0 * 2, "unsafe": 0}
    without = tuning.tune("random_shooting", trials=5, **dict(SMALL, rescore=0))
    assert without["chosen_trial"] == 2  # no re-score: the search's best safe trial
    # a candidate under 1 % cheaper than the code defaults on the re-score does not replace them
    costs.update({1000: ((50.0, 0), (40.2, 0))})
    assert tuning.tune("random_shooting", trials=5, **dict(SMALL, rescore=2))["chosen_trial"] == 0


def test_a_grid_of_solver_options_keeps_the_fewest_iterations_among_equal_costs(monkeypatch):
    """Ipopt's grid: costs equal to 1e-6 (on the search and on the re-score) do not pick a
    setting that takes 3x the iterations; a 1 % cheaper one does win."""
    iterations = {(True, "adaptive"): 2.2, (False, "adaptive"): 6.3, (True, "monotone"): 4.2, (False, "monotone"): 7.8}

    def episodes(planner, options, training, steps, horizons, ensemble, seeds=(0,)):
        key = (options["dual_warm_start"], options["mu_strategy"])
        cost = 817.03 - (1e-6 if key == (False, "monotone") else 0.0) - (cheaper.get(key, 0.0))
        return [{"total_cost": cost, "collisions": 0, "margin_violations": 0, "off_road": 0, "failures": 0,
                 "mean_solve_time_s": 0.0, "mean_iterations": iterations[key], "variant": training[0][0],
                 "horizon": H, "seed": 0} for H in horizons]

    monkeypatch.setattr(tuning, "_episodes", episodes)
    cheaper = {}
    for rescore in (0, 5):
        record = tuning.tune("ipopt", trials=1, **dict(SMALL, steps=2, horizons=(8,), rescore=rescore))
        assert record["options"] == {"dual_warm_start": True, "mu_strategy": "adaptive"}, rescore
    cheaper = {(False, "adaptive"): 10.0}  # 1.2 % cheaper: cost decides
    record = tuning.tune("ipopt", trials=1, **dict(SMALL, steps=2, horizons=(8,), rescore=5))
    assert record["options"] == {"dual_warm_start": False, "mu_strategy": "adaptive"}


def test_an_optimum_on_the_edge_of_its_space_is_flagged():
    space = {"a": tuning.Param(1e-3, 1e-1, log=True), "b": tuning.Param(0.0, 1.0), "c": tuning.Param(choices=(1, 2))}
    assert tuning.on_edge({"a": 0.095, "b": 0.5, "c": 1}, space) == ["a"]
    assert tuning.on_edge({"a": 0.01, "b": 0.01, "c": 2}, space) == ["b"]
    assert tuning.on_edge({"a": 0.01, "b": 0.5}, space) == []


def test_ipopt_options_are_searched_exhaustively():
    record = tuning.tune("ipopt", trials=1, **dict(SMALL, steps=2, horizons=(8,), rescore=0))
    assert len(record["history"]) == 4 and record["budget"]["ensemble"] is None
    assert {(h["options"]["dual_warm_start"], h["options"]["mu_strategy"]) for h in record["history"]} == {
        (False, "adaptive"), (True, "adaptive"), (False, "monotone"), (True, "monotone")}


def _clear_tuned_caches():
    solvers._tuned_file.cache_clear()
    solvers._variant_files.cache_clear()


def test_make_reads_tuned_defaults(tmp_path, monkeypatch):
    record = {"planner": "enks", "options": {"beta": 7.5, "r_eta": 0.02}}
    (tmp_path / "enks.json").write_text(json.dumps(record))
    monkeypatch.setattr(solvers, "TUNED_DIR", tmp_path)
    _clear_tuned_caches()
    try:
        planner = solvers.make("enks", ensemble=50)
        assert (planner.beta, planner.r_eta) == (7.5, 0.02)
        assert planner.name == "enks[ensemble=50]"  # the tuned settings are the defaults
        assert solvers.defaults("enks")["beta"] == 7.5 and solvers.options_of("enks")["r_eta"] == 0.02
        assert solvers.make("enks", ensemble=50, beta=20.0).beta == 20.0  # an explicit option wins
        from solvers.enks import EnKS

        assert "beta=" in EnKS(ensemble=50).name  # code defaults differ from the tuned ones: named
        # a variant's own record: the options that select it get its tuned settings, in the
        # planner, its name and the store's key alike
        variant = {"planner": "enks", "options": {"beta": 3.0, "init_spread": 0.5},
                   "fixed_options": {"passes": 2}}
        (tmp_path / "enks_mda.json").write_text(json.dumps(variant))
        _clear_tuned_caches()
        paper = solvers.make("enks", ensemble=50, passes=2)
        assert (paper.beta, paper.init_spread, paper.r_eta) == (3.0, 0.5, 0.01)  # r_eta: the code default
        assert paper.name == "enks[ensemble=50,passes=2]"
        key = solvers.options_of("enks", passes=2)
        assert (key["beta"], key["init_spread"], key["r_eta"]) == (3.0, 0.5, 0.01)
        assert solvers.make("enks", ensemble=50).beta == 7.5  # the default variant keeps enks.json
        (tmp_path / "enks.json").write_text("{not json")
        _clear_tuned_caches()
        with pytest.raises(ValueError, match="enks.json"):
            solvers.make("enks")
    finally:
        monkeypatch.undo()
        _clear_tuned_caches()


def test_cli_tune_writes_the_record_and_rejects_bad_input(tmp_path):
    out = tmp_path / "rs.json"
    run = lambda *a: subprocess.run([sys.executable, "-m", "enkmp", "tune", *a], capture_output=True, text=True,  # noqa: E731
                                    timeout=300)
    r = run("random_shooting", "--trials", "2", "--variants", "1", "--steps", "3", "--horizons", "8",
            "--ensemble", "5", "--seeds", "2", "--rescore", "1", "--rescore-variants", "1", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    record = json.loads(out.read_text())
    assert record["planner"] == "random_shooting" and "penalty =" in r.stdout
    assert record["training"]["seeds"] == [0, 1] and len(record["rescore"]["candidates"]) >= 1
    r = run("random_shooting", "--seeds", "0", "--out", str(tmp_path / "y.json"))
    assert r.returncode == 2 and "--seeds" in r.stderr and not (tmp_path / "y.json").exists()
    r = run("nope", "--out", str(tmp_path / "x.json"))
    assert r.returncode == 2 and "nope" in r.stderr and not (tmp_path / "x.json").exists()


def test_the_readme_table_shows_code_defaults_and_the_chosen_trial(tmp_path, monkeypatch):
    from paper_figures.tuning_table import table

    penalties = itertools.cycle([1e3, 1e5, 1e4])
    monkeypatch.setattr(tuning.Param, "suggest", lambda self, trial, name: next(penalties))
    monkeypatch.setattr(solvers, "code_defaults", lambda name: {"penalty": 1e3})
    costs = {1000: ((50.0, 0), (60.0, 1)), 100000: ((20.0, 0), (30.0, 0)), 10000: ((40.0, 0), (45.0, 0))}
    monkeypatch.setattr(tuning, "_episodes", _fake_episodes(costs))
    record = tuning.tune("random_shooting", trials=3, **dict(SMALL, rescore=1))
    tuning.write_record(record, tmp_path / "random_shooting.json")
    cells = table(tmp_path).splitlines()[2].split("|")
    assert cells[1].strip() == "`random_shooting`" and cells[3].strip() == "3 x 2 x 4, seeds 0-1"
    assert "penalty = 1e+03: 100.0 (0 unsafe)" in cells[4]  # the code defaults' search score
    assert "penalty = 1e+05: 40.0 (0 unsafe)" in cells[5]  # the chosen trial's
    assert "defaults 120.0 (2 unsafe); chosen 60.0 (0 unsafe)" in cells[6]  # both on the re-score
    record["chosen_trial"] = 0  # a search that kept the defaults says so
    tuning.write_record(record, tmp_path / "random_shooting.json")
    assert "the code defaults kept" in table(tmp_path).splitlines()[2]


def test_a_record_tuned_per_horizon_gives_each_horizon_its_settings(tmp_path, monkeypatch):
    """The re-score's best differs by H: the record keeps one setting per H, and make, the
    planner's name and the store's key follow the H a run plans over."""
    penalties = itertools.cycle([1e3, 1e4, 1e5])
    monkeypatch.setattr(tuning.Param, "suggest", lambda self, trial, name: next(penalties))
    monkeypatch.setattr(solvers, "code_defaults", lambda name: {"penalty": 1e3})

    def episodes(planner, options, training, steps, horizons, ensemble, seeds=(0,)):
        # penalty 1e4 is best at H = 8, 1e5 at H = 10, 1e3 nowhere
        cost = {(8, 10000): 1.0, (10, 100000): 1.0}
        return [{"total_cost": cost.get((H, round(options["penalty"])), 5.0), "collisions": 0, "margin_violations": 0,
                 "off_road": 0, "failures": 0, "mean_solve_time_s": 0.0, "variant": training[0][0], "horizon": H,
                 "seed": s} for H in horizons for s in seeds]

    monkeypatch.setattr(tuning, "_episodes", episodes)
    record = tuning.tune("random_shooting", trials=3, **dict(SMALL, horizons=(8, 10), rescore=3))
    assert record["per_horizon"]["best_trial"] == {"8": 1, "10": 2} and record["per_horizon"]["differs"]
    assert record["by_horizon"] == {"8": {"penalty": 1e4}, "10": {"penalty": 1e5}}
    # a gain under PER_HORIZON_GAIN is no reason for settings of its own (a flat search's 1e-9 noise)
    flat = [dict(r, per_horizon={"8": {"cost": 10.0, "unsafe": 0}, "10": {"cost": 10.0 - 1e-9 * r["trial"], "unsafe": 0}})
            for r in record["rescore"]["candidates"]]
    assert tuning.per_horizon_choice(flat, flat[0], False) == {"8": flat[0]["trial"], "10": flat[0]["trial"]}
    safer = [dict(r, per_horizon={"8": {"cost": 10.0, "unsafe": 1 if r is flat[0] else 0}, "10": {"cost": 1.0, "unsafe": 0}})
             for r in flat]
    assert tuning.per_horizon_choice(safer, safer[0], False)["8"] != safer[0]["trial"]  # fewer unsafe steps always count
    monkeypatch.undo()

    tuning.write_record(dict(record, options={"penalty": 3e4}), tmp_path / "random_shooting.json")  # main: neither H's
    from paper_figures.tuning_table import table

    assert "per horizon: H = 8: trial 1 (penalty = 1e+04); H = 10: trial 2 (penalty = 1e+05)" in table(tmp_path)
    monkeypatch.setattr(solvers, "TUNED_DIR", tmp_path)
    _clear_tuned_caches()
    try:
        assert solvers.make("random_shooting", horizon=8).penalty == 1e4
        assert solvers.make("random_shooting", horizon=10).penalty == 1e5
        assert solvers.make("random_shooting", horizon=20).penalty == 3e4  # no setting of its own: the main one
        assert solvers.make("random_shooting").penalty == 3e4
        assert solvers.make("random_shooting", horizon=10, penalty=7.0).penalty == 7.0  # an explicit option wins
        # at each H its own tuned set is the default (unnamed); another set at that H is named: one name per set
        assert solvers.make("random_shooting", horizon=10, ensemble=8).name == "random_shooting[ensemble=8]"
        assert solvers.make("random_shooting", horizon=8, ensemble=8).name == "random_shooting[ensemble=8]"
        assert solvers.make("random_shooting", horizon=8, ensemble=8, penalty=1e5).name == \
            "random_shooting[ensemble=8,penalty=100000.0]"
        from enkmp.sweep import RunSpec
        import scenarios

        sc = scenarios.load("overtake")
        keyed = {H: RunSpec(sc.name, sc.config, sc.source, "random_shooting", {}, H, 8).config()["planner_options"]
                 for H in (8, 10)}
        assert keyed[8]["penalty"] == 1e4 and keyed[10]["penalty"] == 1e5
    finally:
        monkeypatch.undo()
        _clear_tuned_caches()


def test_under_the_suites_conditions_the_search_and_the_re_score_see_other_families():
    """`--conditions suite`: the tune split of the scripted families in turn, on the dynamic
    plant with the suite's comfort limits; never an eval variant the suite runs; the search's
    variants and the re-score's come from different families, and the record says so."""
    pytest.importorskip("vehiclemodels", reason="the suite's dynamic plant needs the commonroad extra")
    from enkmp import suite

    training = tuning.training_scenarios(9, "suite")
    names = [name for name, _, _ in training]
    assert [n.split("~")[0] for n in names] == [*suite.TUNE_FAMILIES, "overtake", "cut_in"]
    assert names[7] == "overtake~tune.0.1" and all("~tune." in n for n in names)
    for _, config, _ in training:
        assert (config["plant"], config["model"]) == ("single_track", "nn_single_track")
        assert config["comfort"]["lat_accel_max"] == suite.COMFORT["comfort.lat_accel_max"]
    evaluated = suite.suite_variants([e for e in suite.SUITE if e.family != suite.RECORDED], 3)
    assert not any({**c, "name": ""} == {**e[2], "name": ""} for _, c, _ in training for e in evaluated)
    record = tuning.tune("random_shooting", trials=2, conditions="suite",
                         **dict(SMALL, variants=2, rescore=1, rescore_variants=1, steps=2, seeds=1))
    assert record["training"]["conditions"] == "suite" and record["training"]["family"] == list(suite.TUNE_FAMILIES)
    assert record["training"]["variants"] == ["overtake~tune.0.0", "cut_in~tune.0.0"]
    assert record["rescore"]["variants"] == ["merge~tune.0.0"]
    with pytest.raises(tuning.TuneError, match="conditions = 'kinematic'"):
        tuning.tune("random_shooting", trials=1, conditions="kinematic", **SMALL)
    assert tuning.tuned_path("enks", "suite") == solvers.TUNED_DIR / "suite" / "enks.json"
    assert tuning.tuned_path("enks") == solvers.TUNED_DIR / "enks.json"


def test_the_suite_runs_a_suite_tuned_record_as_a_row_of_its_own(tmp_path, monkeypatch):
    """A record in solvers/tuned/suite/ adds the row "<planner>+suite-tuned" with its options
    beside the planner's own forms; solvers.make's defaults do not read it."""
    from enkmp import suite

    monkeypatch.setattr(solvers, "TUNED_DIR", tmp_path)
    _clear_tuned_caches()
    try:
        before = suite.forms("enks")
        assert before == [{}, {"scheme": "iterative"}] and suite.suite_tuned("enks") == {}
        (tmp_path / "suite").mkdir()
        (tmp_path / "suite" / "enks.json").write_text(json.dumps({"planner": "enks", "options": {"beta": 3.5, "r_eta": 0.02}}))
        _clear_tuned_caches()
        forms = suite.forms("enks")
        assert forms == [*before, {"beta": 3.5, "r_eta": 0.02}]
        assert [suite.planner_label("enks", f) for f in forms] == ["enks", "enks+iterative", "enks+suite-tuned"]
        assert suite.planner_label("enks", {"beta": 3.5}) == "enks" and suite.forms("mppi") == [{}]
        # the row is exactly the record's settings: more options on top are another configuration
        assert suite.planner_label("enks", {"beta": 3.5, "r_eta": 0.02, "passes": 2}) == "enks"
        assert solvers.make("enks", ensemble=20).beta != 3.5  # not the planner's defaults
    finally:
        monkeypatch.undo()
        _clear_tuned_caches()


def test_rescore_point_scores_a_point_on_the_records_own_episodes(tmp_path, capsys):
    """scripts/rescore_point.py gives a record's trial its recorded scores on the search's
    episodes and on the re-score's (the same variants, seeds, steps, H and N)."""
    import importlib.util
    from pathlib import Path

    record = tuning.tune("random_shooting", trials=2, seed=5, **SMALL)
    path = tmp_path / "record.json"
    path.write_text(json.dumps(record))
    trial = record["rescore"]["candidates"][0]
    spec = importlib.util.spec_from_file_location("rescore_point", Path(__file__).parents[1] / "scripts" / "rescore_point.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.main([str(path)] + [a for k, v in trial["options"].items() for a in ("-o", f"{k}={v!r}")])
    out = capsys.readouterr().out.splitlines()
    search = next(h for h in record["history"] if h["trial"] == trial["trial"])
    searched = next(line for line in out if line.startswith("search:"))
    assert f"cost {search['cost']:,.1f}, {search['unsafe']} unsafe" in searched
    rescored = next(line for line in out if line.startswith("re-score:"))
    assert f"cost {trial['cost']:,.1f}, {trial['unsafe']} unsafe" in rescored
