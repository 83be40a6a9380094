"""Suite statistics against hand-computed values, and the runner on a tiny suite."""
import importlib.util
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

import solvers
from enkmp import suite
from enkmp.suite import (bootstrap_interval, bootstrap_median_interval, group_statistics, paired_ratios, verdicts,
                         wilson_interval)


# the suite's scripted families drive the dynamic plant by default, which needs the commonroad
# extra (commonroad-vehicle-models); without it these tests skip, like the extra's own
DYNAMIC_PLANT = pytest.mark.skipif(importlib.util.find_spec("vehiclemodels") is None,
                                   reason="the suite's default plant needs the commonroad extra")


def test_wilson_interval_of_7_of_10_by_hand():
    # p = 0.7, z = 1.96: centre (0.7 + z^2/20) / (1 + z^2/10) = 0.57511, half-width
    # z sqrt(0.021 + z^2/400) / (1 + z^2/10) = 0.24773 -> [0.3968, 0.8922] (Brown, Cai, DasGupta 2001)
    z = 1.959963984540054
    centre = (0.7 + z * z / 20) / (1 + z * z / 10)
    half = z * math.sqrt(0.7 * 0.3 / 10 + z * z / 400) / (1 + z * z / 10)
    lo, hi = wilson_interval(7, 10)
    assert (lo, hi) == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert (lo, hi) == pytest.approx((0.3968, 0.8922), abs=5e-5)


def test_wilson_interval_edges():
    lo, hi = wilson_interval(0, 5)
    assert lo == 0.0 and hi == pytest.approx(1.959963984540054 ** 2 / (5 + 1.959963984540054 ** 2))
    lo, hi = wilson_interval(5, 5)
    assert hi == 1.0 and lo == pytest.approx(5 / (5 + 1.959963984540054 ** 2))
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_interval_is_the_direct_computation():
    values = np.array([0.9, 1.3, 1.1, 2.0, 1.05])
    lo, hi = bootstrap_median_interval(values, seed=7, resamples=500)
    # direct: the same seeded generator, one resample at a time
    rng = np.random.default_rng(7)
    draws = rng.integers(0, 5, (500, 5))
    medians = sorted(float(np.median(values[row])) for row in draws)
    assert (lo, hi) == (float(np.quantile(medians, 0.025)), float(np.quantile(medians, 0.975)))
    assert bootstrap_median_interval(values, seed=7, resamples=500) == (lo, hi)  # seeded


def test_bootstrap_interval_matches_the_exact_bootstrap_distribution():
    # n = 3 values 1, 2, 10: the resample median is 1 with probability 7/27, 2 with 13/27, 10 with 7/27;
    # the exact 2.5 % and 97.5 % quantiles are 1 and 10, and the 30 % quantile is 2
    values = np.array([1.0, 2.0, 10.0])
    exact = {1.0: 0, 2.0: 0, 10.0: 0}
    for resample in itertools.product(values, repeat=3):
        exact[float(np.median(resample))] += 1
    assert exact == {1.0: 7, 2.0: 13, 10.0: 7}
    assert bootstrap_median_interval(values, seed=0, resamples=20000) == (1.0, 10.0)
    assert bootstrap_median_interval(values, seed=0, resamples=20000, level=0.4) == (2.0, 2.0)


def test_paired_ratios_pair_the_same_variant_seed_and_horizon():
    runs = [dict(planner="ipopt", horizon=40, variant="a", seed=0, total_cost=100.0),
            dict(planner="ipopt", horizon=40, variant="b", seed=0, total_cost=200.0),
            dict(planner="enks", horizon=40, variant="a", seed=0, total_cost=110.0),
            dict(planner="enks", horizon=40, variant="b", seed=0, total_cost=210.0),
            # ipopt is deterministic: it ran seed 0 only, and that run stands for every seed
            dict(planner="enks", horizon=40, variant="b", seed=1, total_cost=220.0),
            dict(planner="ipopt", horizon=40, variant="c", seed=3, total_cost=50.0),
            dict(planner="enks", horizon=40, variant="c", seed=3, total_cost=60.0),   # the same seed's where it ran
            dict(planner="enks", horizon=40, variant="c", seed=4, total_cost=60.0),   # no seed 4, no seed 0 run
            dict(planner="enks", horizon=60, variant="a", seed=0, total_cost=110.0)]   # no ipopt run at H = 60
    assert paired_ratios(runs) == [1.0, 1.0, 1.1, 1.05, 1.1, 1.0, 1.2, None, None]


def _counts(collisions=0, margin_violations=0, off_road=0, failures=0):
    return dict(collisions=collisions, margin_violations=margin_violations, off_road=off_road, failures=failures)


def test_verdicts_separate_the_planner_from_the_plant():
    # one rejected plan in an otherwise perfect run: safe, not clean (before: a failure like a crash)
    assert verdicts(_counts(failures=1)) == {"safe": 1, "clean": 0, "rejected": 1}
    # a collision without any rejected plan: clean, not safe
    assert verdicts(_counts(collisions=2)) == {"safe": 0, "clean": 1, "rejected": 0}
    assert verdicts(_counts(margin_violations=1))["safe"] == 0 and verdicts(_counts(off_road=5))["safe"] == 0
    assert verdicts(_counts()) == {"safe": 1, "clean": 1, "rejected": 0}
    assert verdicts(_counts(off_road=3, failures=4)) == {"safe": 0, "clean": 0, "rejected": 4}


def test_group_statistics():
    runs = [dict(**verdicts(c), ratio=r, progress_ratio=p, min_ttc_s=t, max_abs_lon_jerk=1.0, max_abs_lat_accel=2.0,
                 uncomfortable_steps=u)
            for c, r, p, t, u in [(_counts(failures=1), 1.1, 0.9, None, 0), (_counts(), 1.3, 0.8, 4.0, 2),
                                  (_counts(collisions=1), 1.2, 0.7, 2.0, 5)]]
    times = [np.array([0.01, 0.02]), np.array([0.03]), np.array([0.04, 0.05, 0.06, 0.07])]
    st = group_statistics(runs, times, seed=3)
    assert st["runs"] == 3 and st["safe"] == 2 and st["clean"] == 2 and "success_rate" not in st
    assert st["safe_rate"] == pytest.approx(2 / 3) and st["clean_rate"] == pytest.approx(2 / 3)
    assert (st["safe_lo"], st["safe_hi"]) == wilson_interval(2, 3) == (st["clean_lo"], st["clean_hi"])
    # safe and clean in one run: only the second
    assert st["safe_and_clean"] == 1 and st["safe_and_clean_rate"] == pytest.approx(1 / 3)
    assert (st["safe_and_clean_lo"], st["safe_and_clean_hi"]) == wilson_interval(1, 3)
    assert st["rejected_mean"] == pytest.approx(1 / 3) and st["rejected_total"] == 1
    assert st["rejected_lo"] is None and st["rejected_hi"] is None  # 3 runs: no interval
    assert st["ratio_median"] == pytest.approx(1.2)
    assert (st["ratio_lo"], st["ratio_hi"]) == bootstrap_median_interval([1.1, 1.3, 1.2], seed=3)
    assert st["time_median_s"] == pytest.approx(0.04)  # over all 7 steps, not per run
    assert st["time_p95_s"] == pytest.approx(np.percentile([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07], 95))
    assert st["min_ttc_s"] == 4.0  # None (never closing) counts as infinite
    assert st["progress_ratio"] == pytest.approx(0.8) and st["uncomfortable_steps"] == 2


def test_suite_rows_report_safe_clean_and_rejected_plans_apart():
    # four enks runs on two entries, two ipopt runs; counts as the store keeps them
    made = [("a", "enks", _counts(failures=1)),        # safe, not clean
            ("a", "enks", _counts(collisions=1)),      # clean, not safe
            ("b", "enks", _counts()),                  # safe and clean
            ("b", "enks", _counts(failures=3)),        # safe, not clean
            ("a", "ipopt", _counts()), ("b", "ipopt", _counts(off_road=2, failures=2))]
    records = [dict(entry=e, variant=f"{e}~{i}", planner=p, label=p, horizon=40, seed=0, total_cost=100.0,
                    ratio=1.0, **verdicts(c), **{m: 1.0 for m in suite.DRIVING})
               for i, (e, p, c) in enumerate(made)]
    times = {i: np.array([0.01]) for i in range(len(records))}
    rows = {(r["entry"], r["planner"]): r for r in suite.suite_rows(records, times, seed=5)}
    assert list(rows) == [("a", "enks"), ("a", "ipopt"), ("b", "enks"), ("b", "ipopt"), ("all", "enks"),
                          ("all", "ipopt")]
    every = rows[("all", "enks")]
    assert (every["runs"], every["safe"], every["clean"]) == (4, 3, 2)
    assert (every["safe_rate"], every["clean_rate"], every["rejected_mean"]) == (0.75, 0.5, 1.0)
    # Wilson by hand, z = 1.96: 3 of 4 -> [0.3006, 0.9544], 2 of 4 -> [0.1500, 0.8500]
    assert (every["safe_lo"], every["safe_hi"]) == pytest.approx((0.3006, 0.9544), abs=5e-5)
    assert (every["clean_lo"], every["clean_hi"]) == pytest.approx((0.1500, 0.8500), abs=5e-5)
    # both at once: one run of the four (1 of 4 -> [0.0456, 0.6994])
    assert (every["safe_and_clean"], every["safe_and_clean_rate"]) == (1, 0.25)
    assert (every["safe_and_clean_lo"], every["safe_and_clean_hi"]) == pytest.approx((0.0456, 0.6994), abs=5e-5)
    # 4 runs: too few for a bootstrap interval of the rejected plans' mean, which shows with its total
    assert (every["rejected_total"], every["rejected_lo"], every["rejected_hi"]) == (4, None, None)
    # per entry: a has one unsafe run and one with a rejected plan, b two safe runs, one not clean
    a, b = rows[("a", "enks")], rows[("b", "enks")]
    assert (a["safe"], a["clean"], a["rejected_mean"]) == (1, 1, 0.5)
    assert (b["safe"], b["clean"], b["rejected_mean"]) == (2, 1, 1.5)
    assert (a["safe_lo"], a["safe_hi"]) == pytest.approx((0.0945, 0.9055), abs=5e-5)  # 1 of 2
    assert (b["safe_lo"], b["safe_hi"]) == pytest.approx((0.3424, 1.0), abs=5e-5)     # 2 of 2
    ipopt = rows[("all", "ipopt")]
    assert (ipopt["safe"], ipopt["clean"], ipopt["rejected_mean"]) == (1, 1, 1.0)
    # the table prints the four apart, in the header's order
    header = suite.markdown([every]).splitlines()[0]
    assert header.index("safe [95 % Wilson]") < header.index("clean [95 % Wilson]") \
        < header.index("safe and clean [95 % Wilson]") < header.index("rejected plans per run") \
        and "success" not in header
    cells = suite.markdown([every]).splitlines()[2].split(" | ")
    assert cells[4:9] == ["---", "0.75 [0.30, 0.95]", "0.50 [0.15, 0.85]", "0.25 [0.05, 0.70]", "1.00 (4 in 4)"]
    assert suite.markdown([a]).splitlines()[2].split(" | ")[8] == "0.50 (1 in 2)"
    assert "0.75 [0.30, 0.95] & 0.50 [0.15, 0.85] & 0.25 [0.05, 0.70] & 1.00 (4 in 4)" in suite.latex([every])


def _runs(rejected, safe=None):
    safe = [1] * len(rejected) if safe is None else safe
    return [dict(safe=s, clean=int(k == 0), rejected=k, ratio=None, **{m: 1.0 for m in suite.DRIVING})
            for s, k in zip(safe, rejected)]


def test_rejected_plans_get_a_bootstrap_interval_from_ten_runs_on():
    rejected = [0, 0, 1, 0, 3, 0, 0, 0, 2, 0]
    ten = group_statistics(_runs(rejected), [np.array([0.01])] * 10, seed=5)
    assert ten["runs"] == 10
    # the mean's bootstrap: the same seeded resamples, one at a time
    draws = np.random.default_rng(5).integers(0, 10, (2000, 10))
    means = [float(np.mean(np.array(rejected, dtype=float)[row])) for row in draws]
    assert (ten["rejected_lo"], ten["rejected_hi"]) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))
    assert 0.0 <= ten["rejected_lo"] < 0.6 < ten["rejected_hi"] <= 3.0
    row = dict(entry="e", planner="enks", horizon=40, **ten)
    assert suite.markdown([row]).splitlines()[2].split(" | ")[8] == \
        f"0.60 [{ten['rejected_lo']:.2f}, {ten['rejected_hi']:.2f}]"
    nine = group_statistics(_runs(rejected[:9]), [np.array([0.01])] * 9, seed=5)
    assert (nine["rejected_mean"], nine["rejected_total"], nine["rejected_lo"]) == (pytest.approx(6 / 9), 6, None)
    row = dict(entry="e", planner="enks", horizon=40, **nine)
    assert suite.markdown([row]).splitlines()[2].split(" | ")[8] == "0.67 (6 in 9)"


def test_the_joint_rate_is_not_made_of_the_two_rates():
    # two groups, each half safe and half clean: the same halves (joint 1/2) or the other halves (joint 0)
    same = group_statistics(_runs([0, 0, 1, 1], safe=[1, 1, 0, 0]), [np.array([0.01])] * 4)
    other = group_statistics(_runs([0, 0, 1, 1], safe=[0, 0, 1, 1]), [np.array([0.01])] * 4)
    for st in (same, other):
        assert (st["safe_rate"], st["clean_rate"]) == (0.5, 0.5)
    assert (same["safe_and_clean"], other["safe_and_clean"]) == (2, 0)
    assert (other["safe_and_clean_lo"], other["safe_and_clean_hi"]) == wilson_interval(0, 4)


@DYNAMIC_PLANT
def test_suite_entries_override_their_variants():
    rows = suite.suite_variants([e for e in suite.SUITE if e.name in ("cut_in", "cut_in/cv", "overtake/disturbed")], 2)
    names = [(entry, name) for entry, name, _, _ in rows]
    assert names == [("cut_in", "cut_in~eval.0.0"), ("cut_in", "cut_in~eval.0.1"),
                     ("cut_in/cv", "cut_in~eval.0.0/cv"), ("cut_in/cv", "cut_in~eval.0.1/cv"),
                     ("overtake/disturbed", "overtake~eval.0.0/disturbed"),
                     ("overtake/disturbed", "overtake~eval.0.1/disturbed")]
    configs = [c for _, _, c, _ in rows]
    assert configs[0]["prediction"] == "exact" and configs[2]["prediction"] == "constant_velocity"
    # the same variant with and without the override: only the override differs
    assert {k: v for k, v in configs[0].items() if k not in ("prediction", "name")} == \
        {k: v for k, v in configs[2].items() if k not in ("prediction", "name")}
    # the scripted families drive the dynamic plant on its network; the disturbed entry keeps
    # its process noise there, and its kinematic stand-ins for tyres and geometry only on the bicycle
    assert {(c["plant"], c["model"], c["vehicle"]) for c in configs} == {("single_track", "nn_single_track", "commonroad:2")}
    assert configs[4]["disturbance"]["wheelbase_factor"] == 1.0 and configs[4]["disturbance"]["process_noise_std"][0] == 0.02
    kinematic = suite.suite_variants([e for e in suite.SUITE if e.name == "overtake/disturbed"], 1, plant="bicycle")
    config = kinematic[0][2]
    assert (config["plant"], config["model"]) == ("bicycle", "nn") and config["disturbance"]["wheelbase_factor"] == 1.15
    with pytest.raises(ValueError, match="suite plant = 'kinematic'"):
        suite.suite_variants(suite.SUITE[:1], 1, plant="kinematic")


@DYNAMIC_PLANT
def test_tiny_suite_runs_pairs_and_resumes(tmp_path, monkeypatch):
    from enkmp.store import ResultsStore

    monkeypatch.setattr(suite, "suite_tuned", lambda planner: {})  # the forms without a suite-tuned row (tested apart)

    entries = [e for e in suite.SUITE if e.name == "cut_in"]
    with ResultsStore(tmp_path / "r.db") as store:
        runs = suite.run_suite(["ipopt", "enks"], entries, variants=1, seeds=1, horizons=(10,), ensembles=(20,),
                               store=store, steps=10, progress=False)
        # ipopt in both forms (hard, and slacked: the gradient planners' two practices), enks in
        # both schemes (Algorithm 1, and the iterative smoother: a row of its own)
        assert len(runs) == 4 and {r.spec.steps for r in runs} == {10}
        assert [r.spec.options.get("slack", 0.0) for r in runs] == [0.0, suite.SLACK_WEIGHT, 0.0, 0.0]
        assert [r.spec.options.get("scheme") for r in runs] == [None, None, None, "iterative"]
        assert suite.run_suite(["ipopt", "enks"], entries, variants=1, seeds=1, horizons=(10,), ensembles=(20,),
                               store=store, steps=10, progress=False) == runs  # nothing runs again
        # the four runs and the variant's certificate: the oracle, Ipopt over H = 60 with the true futures
        assert len(store.runs()) == 5
        oracle = [r for r in store.runs() if r["config"]["horizon"] == suite.CERTIFY_HORIZON]
        assert len(oracle) == 1 and oracle[0]["config"]["planner"] == suite.CERTIFIER
        records, times = suite.suite_records(runs, store)
        assert {r["certified"] for r in records} == {suite.certified(oracle[0], runs[0].spec.scenario)}
        unchecked, _ = suite.suite_records(runs, store, certify=False)  # --no-certify: the stored oracle is not read
        assert {r["certified"] for r in unchecked} == {None}
        assert {r["certified"] for r in suite.suite_rows(unchecked, times)} == {"---"}
        stored = {suite.planner_label(r["config"]["planner"], r["config"]["planner_options"]): r for r in store.runs()
                  if r["config"]["horizon"] == 10}
        costs = {label: r["total_cost"] for label, r in stored.items()}
    by = {r["planner"]: r for r in records}
    assert by["ipopt"]["ratio"] == 1.0 and by["enks"]["ratio"] == pytest.approx(costs["enks"] / costs["ipopt"])
    assert by["ipopt+slack"]["ratio"] == pytest.approx(costs["ipopt+slack"] / costs["ipopt"])  # paired with the hard form
    assert all(len(t) == 10 for t in times.values())
    for label, r in by.items():  # each record's verdicts are its stored run's counts
        row = stored[label]
        assert r["safe"] == int(row["collisions"] + row["margin_violations"] + row["off_road"] == 0)
        assert (r["clean"], r["rejected"]) == (int(row["failures"] == 0), row["failures"]) and "success" not in r
    rows = suite.suite_rows(records, times)
    assert [(r["entry"], r["planner"]) for r in rows] == [
        ("cut_in", "ipopt"), ("cut_in", "ipopt+slack"), ("cut_in", "enks[N=20]"), ("cut_in", "enks+iterative[N=20]"),
        ("all", "ipopt"), ("all", "ipopt+slack"), ("all", "enks[N=20]"), ("all", "enks+iterative[N=20]")]
    assert rows[2]["ratio_median"] == pytest.approx(costs["enks"] / costs["ipopt"])
    assert rows[2]["rejected_mean"] == stored["enks"]["failures"] and rows[2]["clean"] == by["enks"]["clean"]
    assert {r["certified"] for r in rows} == {"1 of 1"}  # the oracle drove this variant safely
    md, tex = suite.markdown(rows), suite.latex(rows)
    assert md.count("\n") == 2 + len(rows) and "1 (ref.)" in md and "cut\\_in" in tex and r"\toprule" in tex

    from paper_figures.suite import make_figures

    written = make_figures(rows, tmp_path / "fig")
    assert sorted(p.name for p in written) == sorted(f"suite_{n}.{ext}" for n in ("safe", "clean", "cost_ratio", "pareto")
                                                     for ext in ("png", "pdf"))
    assert all(p.stat().st_size > 1000 for p in written)


def test_runs_on_a_variant_without_a_certificate_are_reported_apart():
    """A variant whose oracle failed is no scenario to hold against a planner: its runs form the
    rows "<entry> (not certified)" and stay out of "all"; an unchecked variant (None) counts."""
    made = [("a", "a~0", True, _counts()), ("a", "a~1", False, _counts(collisions=2)),
            ("b", "b~0", None, _counts(failures=1)), ("a", "a~2", True, _counts(off_road=1))]
    records = [dict(entry=e, variant=v, planner="enks", label="enks", horizon=40, seed=0, total_cost=100.0, ratio=1.0,
                    certified=c, certificate_seed=0, **verdicts(n), **{m: 1.0 for m in suite.DRIVING})
               for e, v, c, n in made]
    rows = {r["entry"]: r for r in suite.suite_rows(records, {i: np.array([0.01]) for i in range(4)})}
    assert list(rows) == ["a", "a (not certified)", "b", "all"]
    assert (rows["a"]["runs"], rows["a"]["safe"]) == (2, 1) and (rows["a (not certified)"]["runs"], rows["a (not certified)"]["safe"]) == (1, 0)
    assert (rows["all"]["runs"], rows["all"]["safe"]) == (3, 2)  # the uncertified crash is not counted
    assert rows["a"]["certified"] == rows["a (not certified)"]["certified"] == "2 of 3"
    assert rows["b"]["certified"] == "---" and rows["all"]["certified"] == "2 of 3 (1 not checked)"
    assert "2 of 3" in suite.markdown(list(rows.values()))


@DYNAMIC_PLANT
def test_the_oracle_knows_the_true_futures_where_they_exist():
    variants = suite.suite_variants([e for e in suite.SUITE if e.name in ("cut_in/cv", "merge", "overtake/disturbed")], 1)
    from enkmp.sweep import RunSpec

    runs = [suite.SuiteRun(entry, name, RunSpec(name, config, source, "mppi", {}, 40, 200, seed, 150))
            for entry, name, config, source in variants for seed in (0, 1)]
    oracle = {(r.variant, r.spec.seed): r.spec for r in suite.certificate_runs(runs)}
    # one per variant, per seed only where the variant draws from it (overtake/disturbed's noise)
    assert sorted(oracle) == [("cut_in~eval.0.0/cv", 0), ("merge~eval.0.0", 0), ("overtake~eval.0.0/disturbed", 0),
                              ("overtake~eval.0.0/disturbed", 1)]
    cv, merge = oracle[("cut_in~eval.0.0/cv", 0)], oracle[("merge~eval.0.0", 0)]
    assert cv.scenario["prediction"] == "exact"  # the planners were told constant velocity; the oracle the truth
    assert merge.scenario["prediction"] == "lane_constant_velocity"  # an idm car's future is not known to anyone
    assert (cv.planner, cv.horizon, cv.steps, cv.options) == (suite.CERTIFIER, suite.CERTIFY_HORIZON, 150, suite.CERTIFY_OPTIONS)
    # the same scenario but for the prediction and the name, the base variant's (shared with cut_in's)
    assert {k: v for k, v in cv.scenario.items() if k not in ("prediction", "name")} == {
        k: v for k, v in runs[0].spec.scenario.items() if k not in ("prediction", "name")}
    assert cv.scenario["name"] == cv.scenario_name == "cut_in~eval.0.0"
    # safe and within the lateral-acceleration and jerk limits on the plant (to 10 %) certifies
    limit, jerk = cv.scenario["comfort"]["lat_accel_max"], cv.scenario["comfort"]["jerk_max"]
    assert suite.certified(dict(_counts(), max_abs_lat_accel=limit * 1.05, max_abs_lon_jerk=jerk), cv.scenario)
    assert not suite.certified(dict(_counts(), max_abs_lat_accel=limit * 1.2, max_abs_lon_jerk=0.0), cv.scenario)
    assert not suite.certified(dict(_counts(), max_abs_lat_accel=0.0, max_abs_lon_jerk=jerk * 1.2), cv.scenario)
    assert not suite.certified(dict(_counts(margin_violations=1), max_abs_lat_accel=0.0), cv.scenario)


class _Store:
    """The two calls `suite.certificates` makes of a results store, over hand-made rows."""

    def __init__(self, rows):
        self.rows = rows

    def runs(self):
        return self.rows


@DYNAMIC_PLANT
def test_any_safe_run_certifies_and_a_random_variant_is_certified_per_seed():
    from enkmp.sweep import RunSpec

    variants = suite.suite_variants([e for e in suite.SUITE if e.name in ("cut_in", "overtake/disturbed")], 1)
    runs = [suite.SuiteRun(entry, name, RunSpec(name, config, source, "mppi", {}, 40, 200, seed, 150))
            for entry, name, config, source in variants for seed in (0, 1)]
    oracle = {(r.variant, r.spec.seed): r.spec.key for r in suite.certificate_runs(runs)}
    ok = dict(_counts(), max_abs_lat_accel=1.0, max_abs_lon_jerk=1.0)
    crash = dict(ok, collisions=3)
    cut, noisy = variants[0][1], variants[1][1]
    # cut_in: the oracle crashed, but one planner run got through safely: certified
    rows = [dict(crash, key=oracle[(cut, 0)]), dict(ok, key=runs[1].spec.key), dict(crash, key=runs[0].spec.key)]
    # overtake/disturbed: seed 0's oracle safe, seed 1's absent and no safe run of seed 1
    rows += [dict(ok, key=oracle[(noisy, 0)]), dict(crash, key=runs[3].spec.key)]
    certs = suite.certificates(runs, _Store(rows))
    assert certs == {(cut, 0): True, (noisy, 0): True, (noisy, 1): None}
    rows[1] = dict(crash, key=runs[1].spec.key)  # no safe run at all now
    assert suite.certificates(runs, _Store(rows))[(cut, 0)] is False
    assert [suite.certificate_key(r) for r in runs] == [(cut, 0), (cut, 0), (noisy, 0), (noisy, 1)]
    # comfort on the plant: a safe run past the jerk limit certifies nothing, but on a noisy
    # plant (overtake/disturbed, noise on the speed) the states' jerk is the noise's: there the jerk
    # counts through the commands (no brake fallback, which alone may break it); the lateral
    # acceleration still counts on the plant
    jerky = dict(ok, max_abs_lon_jerk=9.0, fallback_brake=0)
    assert not suite.certified(jerky, runs[0].spec.scenario) and suite.certified(jerky, runs[2].spec.scenario)
    assert not suite.certified(dict(jerky, collisions=1), runs[2].spec.scenario)
    assert not suite.certified(dict(jerky, fallback_brake=1), runs[2].spec.scenario)
    assert not suite.certified(dict(jerky, max_abs_lat_accel=4.5), runs[2].spec.scenario)


def test_cli_suite_bad_family_exits_2(tmp_path, capsys):
    from enkmp_cli import main

    assert main(["compare", "--suite", "--families", "nope", "--db", str(tmp_path / "r.db")]) == 2
    err = capsys.readouterr().err
    assert "--families" in err and "nope" in err and len(err.strip().splitlines()) == 1


@DYNAMIC_PLANT
def test_the_suite_gives_ipopt_a_real_time_budget_and_enks_its_iterative_row_and_no_one_else_options():
    specs = suite.suite_specs(["ipopt", "enks", "sqp_rti"], entries=suite.SUITE[:1], variants=1, steps=3)
    options = {suite.planner_label(r.spec.planner, r.spec.options): r.spec.options for r in specs}
    # and enks's settings tuned under the suite's conditions, shipped in solvers/tuned/suite/enks.json
    assert suite.suite_tuned("enks") and not suite.suite_tuned("ipopt")
    assert options == {"ipopt": {"max_cpu_time": 1.0}, "ipopt+slack": {"max_cpu_time": 1.0, "slack": suite.SLACK_WEIGHT},
                       "enks": {}, "enks+iterative": {"scheme": "iterative"}, "enks+suite-tuned": suite.suite_tuned("enks"),
                       "sqp_rti": {}, "sqp_rti+slack": {"slack": suite.SLACK_WEIGHT}}
    twice = suite.suite_specs(["enks", "enks+suite-tuned"], entries=suite.SUITE[:1], variants=1, steps=3)
    assert len(twice) == len(suite.forms("enks")) == 3  # a form asked for twice runs once
    hard_only = suite.suite_specs(["ipopt", "sqp_rti"], entries=suite.SUITE[:1], variants=1, steps=3, slacked=False)
    assert [r.spec.options for r in hard_only] == [{"max_cpu_time": 1.0}, {}]
    # the cap reaches the planner the run builds, so a slow step ends after 1 s of CPU
    assert solvers.make("ipopt", **options["ipopt"]).max_cpu_time == 1.0
    # the own-start form (scripts/slack_forms.py --own-start) is a row of its own
    assert suite.planner_label("ipopt", dict(options["ipopt+slack"], after_rejection="own")) == "ipopt+slack+own-start"
    assert suite.planner_label("sqp_rti", {"after_rejection": "applied"}) == "sqp_rti"


@DYNAMIC_PLANT
def test_every_suite_variant_is_held_to_the_comfort_limits():
    entries = [e for e in suite.SUITE if e.name in ("merge", "overtake_rear", "cut_in/cv")]
    assert len(entries) == 3  # the families with reacting traffic are suite entries
    held = suite.suite_variants(entries, 1)
    free = suite.suite_variants(entries, 1, comfort=False)
    for (_, name, config, _), (_, same, bare, _) in zip(held, free):
        assert name == same
        assert config["comfort"] == {"lat_accel_max": 4.0, "steer_rate_max": 0.4, "jerk_max": 4.0}
        assert config["bounds"] == {"u_min": [-4.0, -0.5], "u_max": [2.4, 0.5]}
        assert bare["comfort"] == {"lat_accel_max": None, "steer_rate_max": None, "jerk_max": None}
        # nothing else differs: the limits are the only change
        assert {k: v for k, v in config.items() if k not in ("comfort", "bounds")} == \
            {k: v for k, v in bare.items() if k not in ("comfort", "bounds")}
    by_entry = {entry: config for entry, _, config, _ in held}
    assert by_entry["cut_in/cv"]["prediction"] == "constant_velocity"  # an entry's override still applies
    specs = suite.suite_specs(["sqp_rti"], entries=entries[:1], variants=1, steps=3, slacked=False)
    off = suite.suite_specs(["sqp_rti"], entries=entries[:1], variants=1, steps=3, slacked=False, comfort=False)
    assert specs[0].spec.key != off[0].spec.key  # one key per condition


def test_untimed_runs_stand_as_they_ran_and_their_time_cells_say_so(tmp_path, monkeypatch):
    """`run_suite(timed=False)` (--untimed) keeps a run timed under load and its time cell
    says how many runs were timed alone; the default reruns it alone and the cell is plain."""
    import os

    from enkmp.store import ResultsStore

    entries = [e for e in suite.SUITE if e.name == "cut_in"]
    kwargs = dict(variants=1, seeds=2, horizons=(5,), ensembles=(10,), steps=3, progress=False, certify=False,
                  plant="bicycle")
    monkeypatch.setattr(os, "getloadavg", lambda: (3.0, 3.0, 3.0))  # a busy machine
    with ResultsStore(tmp_path / "r.db") as store:
        runs = suite.run_suite(["random_shooting"], entries, store=store, timed=False, **kwargs)
        assert len(runs) == 2 and {r["load_before"] for r in store.runs()} == {3.0}
        rows = suite.suite_rows(*suite.suite_records(runs, store))
        assert {r["timed_alone"] for r in rows} == {0}
        assert all(c.split(" | ")[10].endswith("(0 of 2 runs timed alone)")
                   for c in suite.markdown(rows).splitlines()[2:])
        monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))  # idle now
        assert suite.run_suite(["random_shooting"], entries, store=store, timed=False, **kwargs) == runs
        assert {r["load_before"] for r in store.runs()} == {3.0}  # untimed: nothing reruns
        assert suite.run_suite(["random_shooting"], entries, store=store, **kwargs) == runs
        assert {r["load_before"] for r in store.runs()} == {0.5}
        rows = suite.suite_rows(*suite.suite_records(runs, store))
        assert {r["timed_alone"] for r in rows} == {2} and "timed alone" not in suite.markdown(rows)


def test_stratified_bootstrap_resamples_within_each_stratum():
    # one stratum all 0, the other all 1: within-stratum draws always give 0.5, pooled ones would not
    assert suite.stratified_bootstrap_mean([0, 0, 1, 1], ["A", "A", "B", "B"]) == (0.5, 0.5)
    assert bootstrap_interval([0, 0, 1, 1], np.mean) != (0.5, 0.5)
    values = [0.2, 1.0, -0.5, 0.7, 0.1]
    assert suite.stratified_bootstrap_mean(values, [1] * 5, seed=4) == bootstrap_interval(values, np.mean, seed=4)
    with pytest.raises(ValueError, match="strata"):
        suite.stratified_bootstrap_mean([1.0, 2.0], [1])


def _rec(entry, variant, label, safe, rejected=0, certified=True):
    return dict(entry=entry, variant=variant, label=label, horizon=40, safe=safe, clean=int(rejected == 0),
                rejected=rejected, certified=certified)


def test_paired_differences_take_the_variant_as_the_unit():
    """p over 3 seeds per variant, q once; d per variant = p's mean over its seeds - q's; an
    uncertified variant is left out; "all" pools the entries; below MIN_BOOTSTRAP_RUNS variants
    no interval, and the sign-flip test cannot separate two variants."""
    records = [_rec("e", "e~0", "p", s) for s in (1, 0, 0)] + [_rec("e", "e~0", "q", 1)]
    records += [_rec("e", "e~1", "p", s, rejected=2) for s in (1, 1, 1)] + [_rec("e", "e~1", "q", 0)]
    records += [_rec("e", "e~2", "p", 0, certified=False), _rec("e", "e~2", "q", 1, certified=False)]
    records += [_rec("f", "f~0", "p", 1, rejected=3), _rec("f", "f~0", "q", 1), _rec("f", "f~1", "p", 1, rejected=3),
                _rec("f", "f~1", "q", 1)]
    rows = {r["entry"]: r for r in suite.paired_differences(records, seed=2)}
    assert list(rows) == ["e", "f", "all"] and {(r["a"], r["b"]) for r in rows.values()} == {("p", "q")}
    e = rows["e"]
    assert e["variants"] == 2 and e["safe"] == pytest.approx(np.mean([1 / 3 - 1, 1 - 0]))  # e~2 has no certificate
    assert e["rejected"] == pytest.approx(1.0) and e["clean"] == pytest.approx(-0.5)
    assert e["safe_lo"] is None and e["safe_hi"] is None  # 2 variants: no interval
    f = rows["f"]  # p rejects 3 plans a run on both variants, q none: the most two variants can show
    assert (f["rejected"], f["rejected_p"], f["rejected_p_holm"]) == (3.0, 0.5, 0.5)
    assert rows["all"]["variants"] == 4
    table = suite.paired_markdown([e, f]).splitlines()
    assert table[3] == "| f | p | q | 40 | 2 | +0.00 (1) | -1.00 (0.5) | +3.00 (0.5) | --- |"


def test_twelve_variants_that_agree_separate_two_planners_and_two_do_not():
    """Twelve variants on which p is unsafe and q safe: exact sign-flip p = 2 / 2^12, below
    0.05 after Holm over the three pairs; the same on two variants gives p = 0.5. The
    interval is the stratified bootstrap over the variants."""
    records = []
    for i in range(12):
        records += [_rec("e", f"e~{i}", "p", 0), _rec("e", f"e~{i}", "q", 1), _rec("e", f"e~{i}", "r", i % 2)]
    rows = {(r["a"], r["b"]): r for r in suite.paired_differences(records) if r["entry"] == "e"}
    pq = rows[("p", "q")]
    assert pq["safe"] == -1.0 and pq["safe_p"] == pytest.approx(2 / 2 ** 12) and (pq["safe_lo"], pq["safe_hi"]) == (-1.0, -1.0)
    ps = [rows[k]["safe_p"] for k in (("p", "q"), ("p", "r"), ("q", "r"))]
    assert [rows[k]["safe_p_holm"] for k in (("p", "q"), ("p", "r"), ("q", "r"))] == pytest.approx(suite.holm(ps))
    assert pq["safe_p_holm"] == pytest.approx(3 * 2 / 2 ** 12)
    assert suite.paired_markdown([pq]).splitlines()[2].endswith("| safe |")
    assert rows[("p", "r")]["safe_p_holm"] > 0.05  # half the variants: r is unsafe on six, like p
    two = [r for r in records if r["variant"] in ("e~0", "e~1")]
    assert suite.paired_differences(two)[0]["safe_p"] == 0.5


def test_sign_flip_p_and_holm_by_hand():
    assert suite.sign_flip_p([1.0, 1.0]) == 0.5 and suite.sign_flip_p([0.0, 0.0]) == 1.0
    assert suite.sign_flip_p([1.0, -1.0, 0.5]) == 1.0  # every sign vector's |sum| reaches 0.5
    # [2, 1]: |sums| 3, 1, 1, 3 -> p(|S| >= 3) = 1/2; [3, 1, 1]: |sums| 5,3,3,1 twice -> p(>= 5) = 2/8
    assert suite.sign_flip_p([2.0, 1.0]) == 0.5 and suite.sign_flip_p([3.0, 1.0, 1.0]) == 0.25
    # above EXACT_FLIPS, random flips: close to the exact 2 / 2^20, never below 1 / (1 + draws)
    assert suite.sign_flip_p([1.0] * 20, seed=1) == pytest.approx(1 / (1 + suite.FLIP_DRAWS))
    assert suite.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])


def test_the_cli_suite_writes_its_table_and_the_paired_differences(tmp_path, capsys, monkeypatch):
    from enkmp_cli import main

    monkeypatch.setattr(suite, "suite_tuned", lambda planner: {})  # the rows without a shipped suite-tuned one

    out = tmp_path / "out"
    assert main(["compare", "--suite", "--families", "cut_in", "--variants", "2", "--planners", "random_shooting,mppi",
                 "--horizons", "5", "--ensembles", "10", "--steps", "3", "--plant", "bicycle", "--no-certify",
                 "--untimed", "--quiet", "--db", str(tmp_path / "r.db"), "--out", str(out)]) == 0
    assert "suite_pairs.md" in capsys.readouterr().out
    pairs = (out / "suite_pairs.md").read_text().splitlines()
    assert [line.split(" | ")[:5] for line in pairs[2:]] == [["| cut_in", "random_shooting[N=10]", "mppi[N=10]", "5", "2"],
                                                             ["| all", "random_shooting[N=10]", "mppi[N=10]", "5", "2"]]
    assert (out / "suite.md").read_text().count("\n") == 2 + 4

    # a run that raised is counted apart in the closing line, not among the judged ones
    from enkmp.store import ResultsStore

    with ResultsStore(tmp_path / "r.db") as store:
        config = next(r["config"] for r in store.runs() if r["config"]["planner"] == "mppi")
        store.put(config, None, "Traceback ...\nValueError: not finite", replace=True)
    with pytest.warns(UserWarning, match="raised"):
        assert main(["compare", "--suite", "--families", "cut_in", "--variants", "2", "--planners",
                     "random_shooting,mppi", "--horizons", "5", "--ensembles", "10", "--steps", "3", "--plant",
                     "bicycle", "--no-certify", "--untimed", "--quiet", "--db", str(tmp_path / "r.db"),
                     "--out", str(out)]) == 0
    assert "4 runs: " in (said := capsys.readouterr().out) and "; 1 of them raised" in said


def _without_times(table: str) -> list[list[str]]:
    rows = [[c.strip() for c in line.split("|")] for line in table.splitlines()]
    at = rows[0].index("time/step median / p95 (ms)")
    return [r[:at] + r[at + 1:] for r in rows]


def test_suite_report_makes_the_tables_of_two_batches_as_one_run_would(tmp_path, capsys, monkeypatch):
    """Two batches (cut_in, then parked, each its own store and --out) read back by `enkmp
    suite-report` give the table and the pairs that one run of both families gives, but for
    the time cells (records hold no per-step times): "---" there. A run in both files, a
    record without a field and a file that is no list are refused with exit 2, naming them."""
    import json

    from enkmp_cli import main

    monkeypatch.setattr(suite, "suite_tuned", lambda planner: {})  # the rows without a shipped suite-tuned one
    common = ["--variants", "2", "--planners", "random_shooting,mppi", "--horizons", "5", "--ensembles", "10",
              "--steps", "3", "--plant", "bicycle", "--no-certify", "--untimed", "--quiet"]
    for name, families in (("both", "cut_in,parked"), ("a", "cut_in"), ("b", "parked")):
        assert main(["compare", "--suite", "--families", families, *common, "--db", str(tmp_path / f"{name}.db"),
                     "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    files = [str(tmp_path / n / "records.json") for n in ("a", "b")]
    assert main(["suite-report", *files, "--out", str(tmp_path / "report")]) == 0
    printed = capsys.readouterr().out
    from enkmp.provenance import code_digest

    codes = {r["code"] for r in json.loads((tmp_path / "both" / "records.json").read_text())}
    assert codes == {code_digest()} and f"{code_digest()[:12]} (8 runs)" in printed  # the source's digest, each run's
    one, merged = (tmp_path / "both" / "suite.md").read_text(), (tmp_path / "report" / "suite.md").read_text()
    assert _without_times(merged) == _without_times(one) and len(_without_times(one)) == 2 + 3 * 2
    times = [line.split(" | ")[10] for line in merged.splitlines()[2:]]
    assert set(times) == {"---"} and "---" not in {line.split(" | ")[10] for line in one.splitlines()[2:]}
    assert (tmp_path / "report" / "suite_pairs.md").read_text() == (tmp_path / "both" / "suite_pairs.md").read_text()
    assert not (tmp_path / "report" / "suite_pareto.png").exists()  # no times, no cost-against-time figure

    assert main(["suite-report", files[0], files[0], "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert "is also in" in err and files[0] in err and not (tmp_path / "r2").exists()
    broken = json.loads(Path(files[1]).read_text())
    del broken[1]["safe"]
    (tmp_path / "broken.json").write_text(json.dumps(broken))
    assert main(["suite-report", str(tmp_path / "broken.json"), "--out", str(tmp_path / "r3")]) == 2
    assert "record 1 has no 'safe'" in capsys.readouterr().err
    (tmp_path / "dict.json").write_text("{}")
    assert main(["suite-report", str(tmp_path / "dict.json")]) == 2
    assert "a JSON list of suite records expected" in capsys.readouterr().err


def _full(entry, variant, planner, cost, certified, seed=0, safe=1, certifies=False, random=False, conditions="c"):
    rec = dict(entry=entry, variant=variant, planner=planner, label=planner, horizon=40, seed=seed, total_cost=cost,
               safe=safe, clean=1, rejected=0, ratio=None, certified=certified, certifies=certifies,
               certificate_seed=seed if random else 0, conditions=conditions)
    return dict(rec, **{name: 0.0 for name in suite.DRIVING})


def test_batches_merge_ratios_and_certificates_across_files(tmp_path):
    """A batch without Ipopt and without certificates (a row run on its own, --no-certify)
    gets its cost ratios from the Ipopt runs of another batch on the same variants (equal
    seeds on a random variant), and each variant's certificate is the union of the batches'
    (True from either, or from a run that certifies its variant itself, wins over False and
    None). A variant run under other conditions in two files is refused."""
    import json

    a = [_full("e", "e~0", "ipopt", 10.0, True, certifies=True), _full("e", "e~0", "p", 20.0, True),
         _full("e", "e~1", "ipopt", 8.0, False), _full("e", "e~1", "p", 4.0, False, safe=0),
         _full("e", "e~r", "ipopt", 5.0, True, random=True)]
    b = ([_full("e", "e~0", "q", 30.0, None, seed=s) for s in (0, 1)] + [_full("e", "e~1", "q", 12.0, None, certifies=True)]
         + [_full("e", "e~r", "q", 10.0, None, seed=s, random=True) for s in (0, 1)])
    for name, recs in (("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps(recs))
    merged = suite.load_records([tmp_path / "a.json", tmp_path / "b.json"])
    by = {(r["variant"], r["label"], r["seed"]): r for r in merged}
    assert [by[("e~0", "q", s)]["ratio"] for s in (0, 1)] == [3.0, 3.0]  # Ipopt's one run serves every seed
    assert by[("e~1", "q", 0)]["ratio"] == 1.5 and by[("e~0", "p", 0)]["ratio"] == 2.0
    # a random variant: seed 1 has no Ipopt run of its own seed, and seed 0's is another noise draw
    assert (by[("e~r", "q", 0)]["ratio"], by[("e~r", "q", 1)]["ratio"]) == (2.0, None)
    assert {by[k]["certified"] for k in by if k[0] == "e~0"} == {True}  # b's unchecked runs: a's certificate
    assert {by[k]["certified"] for k in by if k[0] == "e~1"} == {True}  # q's safe run certifies what a's did not
    alone = suite.load_records([tmp_path / "b.json"])  # one file: its records as they are
    assert [r["ratio"] for r in alone] == [None] * 5 and alone[0]["certified"] is None
    # a variant no file checked (--no-certify everywhere) stays unchecked, whatever its runs certify
    (tmp_path / "d.json").write_text(json.dumps([_full("e", "e~9", "s", 9.0, None, certifies=True)]))
    assert {r["certified"] for r in suite.load_records([tmp_path / "b.json", tmp_path / "d.json"])
            if r["variant"] == "e~9"} == {None}
    (tmp_path / "c.json").write_text(json.dumps([_full("e", "e~1", "s", 9.0, None, conditions="other")]))
    with pytest.raises(suite.RecordsError, match="ran variant e~1 under other conditions"):
        suite.load_records([tmp_path / "a.json", tmp_path / "c.json"])


def test_a_rows_label_runs_that_form_alone(tmp_path, capsys):
    """--planners takes a row's label: enks+iterative runs the iterative scheme and not
    Algorithm 1; a label that is no row of the planner exits 2 naming its rows."""
    from enkmp_cli import main

    entries = [e for e in suite.SUITE if e.name == "cut_in"]
    runs = suite.suite_specs(["enks+iterative", "ipopt+slack"], entries, variants=1, plant="bicycle")
    assert [(r.spec.planner, r.spec.options.get("scheme"), r.spec.options.get("slack")) for r in runs] == [
        ("enks", "iterative", None), ("ipopt", None, suite.SLACK_WEIGHT)]
    assert len(suite.suite_specs(["enks"], entries, variants=1, plant="bicycle")) == len(suite.forms("enks"))
    assert main(["compare", "--suite", "--families", "cut_in", "--planners", "enks+bogus", "--quiet",
                 "--db", str(tmp_path / "r.db"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "'enks+bogus' is no row of enks" in err and "enks+iterative" in err and not (tmp_path / "o").exists()


def test_over_all_an_entry_that_reruns_a_familys_variants_is_not_counted_apart():
    """cut_in/cv re-runs cut_in's variants under another prediction: over "all", each base
    variant is one unit, its difference the mean of its entries' (here +1 and 0: +0.5), so
    the variants column counts 3, not 6, and the test sees 3 differences."""
    records = []
    for i in range(3):
        records += [_rec("cut_in", f"cut_in~eval.0.{i}", "p", 1), _rec("cut_in", f"cut_in~eval.0.{i}", "q", 0)]
        records += [_rec("cut_in/cv", f"cut_in~eval.0.{i}/cv", "p", 1), _rec("cut_in/cv", f"cut_in~eval.0.{i}/cv", "q", 1)]
    rows = {r["entry"]: r for r in suite.paired_differences(records)}
    assert (rows["cut_in"]["variants"], rows["cut_in/cv"]["variants"], rows["all"]["variants"]) == (3, 3, 3)
    assert rows["all"]["safe"] == 0.5 and rows["all"]["safe_p"] == suite.sign_flip_p([0.5, 0.5, 0.5]) == 0.25


def test_an_entry_and_its_cv_twin_share_one_oracle_run_and_a_disturbed_one_does_not():
    """cut_in/cv re-runs cut_in's variants with another prediction, which the oracle replaces
    by the true futures: one oracle run (one key) certifies both. overtake/disturbed adds
    process noise: its oracle is its own, per seed."""
    named = {e.name: e for e in suite.SUITE}
    runs = suite.suite_specs(["sqp_rti"], [named["cut_in"], named["cut_in/cv"]], variants=2, seeds=1, steps=3,
                             slacked=False, plant="bicycle")
    oracles = suite.certificate_runs(runs)
    assert len(oracles) == 4 and len({o.spec.key for o in oracles}) == 2
    assert {o.spec.scenario_name for o in oracles} == {"cut_in~eval.0.0", "cut_in~eval.0.1"}
    runs = suite.suite_specs(["sqp_rti"], [named["overtake"], named["overtake/disturbed"]], variants=1, seeds=2,
                             steps=3, slacked=False, plant="bicycle")
    assert len({o.spec.key for o in suite.certificate_runs(runs)}) == 3  # overtake once, disturbed per seed


def test_a_run_that_raised_is_named_and_left_out_of_the_tables(tmp_path):
    """A run whose episode raised (an error row: no verdict) is named in a warning and left
    out of the records, so the tables count only runs that were judged."""
    from enkmp.store import ResultsStore

    entries = [e for e in suite.SUITE if e.name == "cut_in"]
    with ResultsStore(tmp_path / "r.db") as store:
        runs = suite.run_suite(["random_shooting"], entries, variants=2, seeds=1, horizons=(5,), ensembles=(10,),
                               store=store, steps=3, progress=False, plant="bicycle", certify=False)
        store.put(runs[0].spec.config(), None, "Traceback ...\nValueError: the plant's state is not finite", replace=True)
        with pytest.warns(UserWarning, match=r"cut_in~eval\.0\.0 / random_shooting seed 0 raised.*not finite"):
            records, times = suite.suite_records(runs, store, certify=False)
        steps = len(store.series(runs[1].spec.key)["solve_time"])
    # the raised run was the first: the records and their times are the second run's, aligned
    assert [r["variant"] for r in records] == [runs[1].variant] and list(times) == [0] and len(times[0]) == steps
