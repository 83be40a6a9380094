"""Equal tuning: seeded Optuna searches, a training set apart from the evaluated scenarios,
and tuned settings that every entry point reads through `solvers.make`."""
import json
import subprocess
import sys

import pytest

import solvers

optuna = pytest.importorskip("optuna", reason="the tune extra (Optuna) is not installed")

from enkmp import tune as tuning  # noqa: E402


def test_the_same_seed_gives_the_same_search():
    a = tuning.tune("random_shooting", trials=3, variants=1, steps=4, horizons=(10,), ensemble=8, seed=5, progress=False)
    b = tuning.tune("random_shooting", trials=3, variants=1, steps=4, horizons=(10,), ensemble=8, seed=5, progress=False)
    c = tuning.tune("random_shooting", trials=3, variants=1, steps=4, horizons=(10,), ensemble=8, seed=6, progress=False)
    assert [h["options"] for h in a["history"]] == [h["options"] for h in b["history"]]
    assert a["options"] == b["options"] and a["objective"] == b["objective"]
    assert [h["options"] for h in a["history"]] != [h["options"] for h in c["history"]]
    assert a["objective"] == min(h["objective"] for h in a["history"])
    # the search starts from the planner's own defaults, so it can only improve on them
    assert a["history"][0]["options"] == {"penalty": solvers.code_defaults("random_shooting")["penalty"]}
    assert a["budget"] == {"trials": 3, "episodes_per_trial": 1, "steps": 4, "horizons": [10], "ensemble": 8}
    both = tuning.tune("random_shooting", trials=1, variants=1, steps=3, horizons=(8, 10), ensemble=8, progress=False)
    assert both["budget"]["episodes_per_trial"] == 2 and len(both["history"][0]["total_cost"]) == 2


def test_training_variants_are_not_the_evaluated_scenarios():
    import scenarios

    training = tuning.training_scenarios(3)
    assert len({name for name, _, _ in training}) == 3 and all("~tune." in name for name, _, _ in training)
    base = scenarios.load(tuning.TRAINING_FAMILY)
    assert all(config != base.config for _, config, _ in training)
    evaluated = [c for _, c, _ in scenarios.variants(base, 20, seed=0, split="eval")]
    assert not any({**config, "name": ""} == {**e, "name": ""} for _, config, _ in training for e in evaluated)


def test_the_objective_charges_every_unsafe_step():
    safe = {"total_cost": 10.0, "collisions": 0, "margin_violations": 0, "off_road": 0, "failures": 0}
    unsafe = dict(safe, collisions=1, margin_violations=2, failures=1)
    assert tuning.objective([safe]) == 10.0
    assert tuning.objective([safe, unsafe]) == 20.0 + 4 * tuning.SAFETY_PENALTY


def test_ipopt_options_are_searched_exhaustively():
    record = tuning.tune("ipopt", trials=1, variants=1, steps=2, horizons=(8,), progress=False)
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
            "--ensemble", "5", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["planner"] == "random_shooting" and "penalty =" in r.stdout
    r = run("nope", "--out", str(tmp_path / "x.json"))
    assert r.returncode == 2 and "nope" in r.stderr and not (tmp_path / "x.json").exists()


def test_the_readme_table_shows_code_defaults_and_the_chosen_trial(tmp_path):
    from paper_figures.tuning_table import table

    record = tuning.tune("random_shooting", trials=3, variants=1, steps=4, horizons=(10,), ensemble=8, seed=5, progress=False)
    tuning.write_record(record, tmp_path / "random_shooting.json")
    line = table(tmp_path).splitlines()[2]
    first, chosen = record["history"][0], min(record["history"], key=lambda h: (h["objective"], h["trial"]))
    assert line.startswith("| `random_shooting` | penalty [100, 1e+08] log | 3 x 1 x 4 |")
    assert f"{first['objective']:,.1f}" in line.split("|")[4]  # the code defaults' score in its column
    if chosen is first:
        assert "unchanged" in line
    else:
        assert f"{chosen['objective']:,.1f}" in line.split("|")[5] and "unchanged" not in line
    record["options"] = first["options"]  # a search that kept the defaults says so
    tuning.write_record(record, tmp_path / "random_shooting.json")
    assert "unchanged" in table(tmp_path).splitlines()[2]
