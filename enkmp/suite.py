"""The scenario suite: every planner on evaluation variants of every family, and the statistics.

`run_suite` draws K evaluation variants of each suite entry (`SUITE`: the five scripted
families, `cut_in` and `oncoming` once more with constant-velocity prediction, `overtake` with
plant disturbances, and the two families with reacting traffic, `merge` and `overtake_rear`),
puts the scripted ones on the dynamic plant (`DYNAMIC`; `plant="bicycle"` keeps the kinematic
one), holds every variant to the `COMFORT` limits (lateral acceleration, steering rate, jerk,
acceleration bounds in nuPlan's spirit; `comfort=False` leaves them out), builds one `enkmp.sweep.RunSpec` per planner x form (`forms`: ipopt and
sqp_rti hard and L1-slacked) x H x N x variant x seed
and runs them with `enkmp.sweep.run_sweep` (so nothing already in the store runs again).
`suite_rows` turns the stored runs into the statistics, per entry and over all:

- two verdicts per run, reported apart (`verdicts`), each as a rate with its 95 % Wilson
  score interval (Wilson, JASA 1927; Brown, Cai and DasGupta, Stat. Sci. 2001): *safe*, no
  collision, margin violation or off-road step (what the plant did), and *clean*, no rejected
  plan (what the planner did: a step whose plan the closed loop did not apply and replaced
  by a fallback); and the joint rate *safe and clean* (both in one run) with its own Wilson
  interval, which the two rates cannot give (it depends on how the two go together over the
  runs). Beside them the mean rejected plans per run, with a seeded 95 % percentile-bootstrap
  interval of the mean from `MIN_BOOTSTRAP_RUNS` (10) runs on; a group with fewer shows the
  mean and the total ("0.50 (1 in 2)"), since a bootstrap of two or three runs resamples
  almost nothing. One fallback step in 150 makes a run not clean, not unsafe;
- the paired cost ratio to the reference planner (Ipopt) at the same H on the same variant
  and seed: the median ratio and a seeded 95 % percentile-bootstrap interval of that median
  (Efron and Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13);
- time per planning step, median and 95th percentile over all steps of all runs;
- the medians of the driving metrics (`enkmp.metrics.driving_metrics`: progress, time to
  collision ahead and behind, the idm traffic's hardest braking, comfort), computed here from
  the stored states (and realized obstacle states) so that runs stored before a metric was
  added get it too.

The default size (`DEFAULT_VARIANTS` = 2 variants x `DEFAULT_SEEDS` = 1 seed x 8 entries x
`DEFAULT_STEPS` = 150 steps = 2,400 planning steps per planner) is sized from the measured
one-process speeds (Ipopt ~0.55 s per step at H = 40, particle N = 200 ~80 ms, EnKS ~20 ms,
MPPI ~15 ms, random shooting ~10 ms, ~4 ms of problem building per step): about 28 minutes
with one worker on a 2-core machine, nearly all of it Ipopt's (measured before the slacked forms:
Ipopt's second form about doubles it, and on the kinematic plant). On the dynamic plant's
seven-state network Ipopt's step is about twice as long (197 against 98 ms median on overtake),
and the certificates add one oracle run per variant (Ipopt at H = 60).

Tuning never sees these variants: they are the "eval" split of `scenarios.variants`
(variant seeds 0..999), the tuner draws the "tune" split (1000..1999).
"""
from __future__ import annotations

import collections
import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
REFERENCE = "ipopt"
DEFAULT_VARIANTS, DEFAULT_SEEDS, DEFAULT_STEPS = 2, 1, 150
DRIVING = ("progress_ratio", "min_ttc_s", "min_rear_ttc_s", "traffic_max_decel", "max_abs_lon_jerk",
           "max_abs_lat_accel", "uncomfortable_steps")
MIN_BOOTSTRAP_RUNS = 10  # fewer runs in a group: the rejected plans show as mean and total, without an interval


@dataclass(frozen=True)
class SuiteEntry:
    """One row group of the suite: a family (a built-in scenario with a [family] table),
    drawn K times, with `overrides` (dotted path -> value) applied to every variant."""

    name: str
    family: str
    overrides: dict = field(default_factory=dict)


DISTURBED = {"disturbance.process_noise_std": [0.02, 0.02, 0.002, 0.02], "disturbance.wheelbase_factor": 1.15,
             "disturbance.tyre_limit": 3.0}
CV = {"prediction": "constant_velocity"}
# A real-time budget for the one planner whose step has no fixed cost: with constant-velocity
# prediction Ipopt took up to 35 s (500 iterations) per 0.1 s step in oncoming/cv, hours per
# suite. Capped at 1 s of CPU (ten sampling periods) it returns its current iterate, which the
# closed loop judges like every plan (status recorded, not used).
SUITE_OPTIONS = {"ipopt": {"max_cpu_time": 1.0}}
# The gradient planners run in both forms practitioners use: hard state constraints (their
# default) and L1-slacked ones (`slack`, acados' exact penalty) at the weight docs/planners.md
# suggests; the slacked form's rows read "<planner>+slack". Their cost ratio, like every row's,
# is to hard Ipopt's (scripts/slack_forms.py pairs each form with its own hard form).
SLACKED = ("ipopt", "sqp_rti")
SLACK_WEIGHT = 1e4
# Variants the suite runs beside a planner's default, on every entry, each its own row
# "<planner>+<value>,...": enks's iterative ensemble smoother (issue 23) beside Algorithm 1,
# so the suite shows it where the local methods fail. It costs about 3x Algorithm 1 per step.
VARIANTS = {"enks": ({"scheme": "iterative"},)}
SUITE = (
    SuiteEntry("overtake", "overtake"),
    SuiteEntry("s_bend", "s_bend"),
    SuiteEntry("oncoming", "oncoming"),
    SuiteEntry("oncoming/cv", "oncoming", CV),
    SuiteEntry("cut_in", "cut_in"),
    SuiteEntry("cut_in/cv", "cut_in", CV),
    SuiteEntry("parked", "parked"),
    SuiteEntry("overtake/disturbed", "overtake", DISTURBED),
    SuiteEntry("merge", "merge"),  # a follower that reacts (idm) to the ego merging in front of it
    SuiteEntry("overtake_rear", "overtake_rear"),  # an idm car closing in the passing lane
    SuiteEntry("commonroad", "commonroad"),  # recorded traffic: the shipped CommonRoad files (RECORDED)
)
# The family name of the recorded CommonRoad files shipped in scenarios/data/commonroad: its
# variants are those files (the first K, sorted by name), each with its own settings and
# episode length (to its goal's last time step), without the COMFORT limits: a file's config
# is what its import gives (a sweep reloads the file and checks that it is unchanged).
RECORDED = "commonroad"
# Comfort and actuator limits in nuPlan's spirit on every suite variant ([comfort],
# docs/scenarios.md): nuPlan's ego_is_comfortable bounds are |a_lat| <= 4.89 m/s^2,
# a in [-4.05, 2.40] m/s^2, |lon jerk| <= 4.13 m/s^3; the steering rate is the BMW 320i's
# (commonroad-vehicle-models parameter set 2, +-0.4 rad/s). `comfort=False` runs without them.
COMFORT = {"comfort.lat_accel_max": 4.0, "comfort.steer_rate_max": 0.4, "comfort.jerk_max": 4.0,
           "bounds.u_min": [-4.0, -0.5], "bounds.u_max": [2.4, 0.5]}
# The plant the scripted families drive (issue 21): by default the dynamic one, commonroad-
# vehicle-models' single-track model of the BMW 320i (parameter set 2: its size and axles)
# behind its steering actuator, planned on the network trained on it (`nn_single_track`,
# seven states); "bicycle" keeps each family file's kinematic bicycle and the paper's network
# (the suite before issue 21). The recorded files keep what their import gives.
PLANTS = ("single_track", "bicycle")
DYNAMIC = {"plant": "single_track", "vehicle": "commonroad:2", "model": "nn_single_track"}
# the kinematic plant's stand-ins for tyres and geometry, which the dynamic plant has itself
# (and refuses): an entry's overrides drop them on it (overtake/disturbed keeps its process noise)
KINEMATIC_ONLY = ("disturbance.wheelbase_factor", "disturbance.tyre_limit")
# Feasibility certificates (issue 21): a variant is certified when some run on it is safe and
# within its comfort limits on the plant: a safe trajectory within the limits exists from its
# start, because the plant drove it. The runs that can certify are every planner's own (any
# safe one proves it) and an oracle's: Ipopt with up to CERTIFY_OPTIONS' CPU time per step
# instead of the suite's 1 s real-time cap, over a long horizon (CERTIFY_HORIZON), told the
# other vehicles' true futures (prediction "exact"), on the same plant, limits, steps and seed.
# Only in the /cv entries is the oracle told more than the planners; elsewhere its advantage is
# the horizon and the CPU time. Sufficient, not necessary: a variant no run got through safely
# may still have a way through; it is reported apart ("not certified"), not counted against any
# planner (every planner failed it). Vehicles that react to the ego (idm) have no future known
# before the ego's; the oracle predicts them along their lanes at their speed and they react to
# it as to every planner. A recorded file's config is its import's (its prediction already exact).
CERTIFIER, CERTIFY_HORIZON = "ipopt", 60
CERTIFY_OPTIONS = {"max_cpu_time": 10.0}
CERTIFY_TOLERANCE = 1.1  # a certifying run's lateral acceleration and jerk on the plant may exceed the limits by 10 % (the plant is not the model)


# --- statistics --------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion, successes out of n:
    (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), p = successes / n."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: need 0 <= successes <= n and n >= 1, got {successes} of {n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(values, statistic=np.median, seed: int = 0, resamples: int = 2000,
                       level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap interval of `statistic` (a reduction along axis 1, np.median or
    np.mean) of `values` (n,): `resamples` resamples of size n drawn with replacement by
    ``numpy.random.default_rng(seed).integers(0, n, (resamples, n))``, the (1 - level)/2 and
    (1 + level)/2 quantiles of their statistics."""
    values = np.asarray(values, dtype=float)
    if values.ndim != 1 or len(values) == 0:
        raise ValueError(f"bootstrap interval: values must be a non-empty 1-D array, got shape {values.shape}")
    rng = np.random.default_rng(seed)
    stats = statistic(values[rng.integers(0, len(values), (resamples, len(values)))], axis=1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def bootstrap_median_interval(values, seed: int = 0, resamples: int = 2000, level: float = 0.95) -> tuple[float, float]:
    """`bootstrap_interval` of the median."""
    return bootstrap_interval(values, np.median, seed, resamples, level)


def paired_ratios(runs: list[dict], reference: str = REFERENCE) -> list[float | None]:
    """For each run (a dict with planner, horizon, variant, seed, total_cost), its cost over the
    cost of the `reference` planner's run at the same horizon, variant and seed, or its seed-0
    run where it ran only that one (a deterministic reference on a scenario without random
    disturbances: one run for every seed; on a random scenario it runs every seed, and the
    pairs are of equal seeds); None if neither run is there."""
    ref = {(r["horizon"], r["variant"], r["seed"]): r["total_cost"] for r in runs if r["planner"] == reference}
    out = []
    for r in runs:
        # a random variant (its certificate per seed, `certificate_key`) pairs equal seeds only
        fallback = None if r.get("certificate_seed", 0) else ref.get((r["horizon"], r["variant"], 0))
        c = ref.get((r["horizon"], r["variant"], r["seed"]), fallback)
        out.append(None if c is None or c <= 0 else r["total_cost"] / c)
    return out


def stratified_bootstrap_mean(values, strata, seed: int = 0, resamples: int = 2000,
                              level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of `values` (n,) resampled within each
    stratum (`strata` (n,), labels): per resample each stratum's values are drawn with
    replacement, as many as it has, by one ``default_rng(seed)`` in the strata's order of
    first appearance. With one stratum this is `bootstrap_interval` of the mean, draw for draw."""
    values, strata = np.asarray(values, dtype=float), np.asarray(strata)
    if values.ndim != 1 or len(values) == 0 or strata.shape != values.shape:
        raise ValueError(f"stratified bootstrap: values and strata must be equal non-empty 1-D arrays, got "
                         f"{values.shape} and {strata.shape}")
    rng = np.random.default_rng(seed)
    total = np.zeros(resamples)
    for label in dict.fromkeys(strata.tolist()):
        part = values[strata == label]
        total += part[rng.integers(0, len(part), (resamples, len(part)))].sum(axis=1)
    lo, hi = np.quantile(total / len(values), [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


PAIRED = ("safe", "clean", "rejected")  # what `paired_differences` compares
EXACT_FLIPS = 16  # up to this many nonzero differences the sign-flip test enumerates every sign vector
FLIP_DRAWS = 20000  # above it, this many random sign vectors (seeded)
SEPARATED = 0.05  # the family-wise level of "separated" (Holm within each entry and verdict)


def sign_flip_p(d, seed: int = 0, draws: int = FLIP_DRAWS) -> float:
    """Two-sided p-value of the paired sign-flip (permutation) test, d the per-variant
    differences: under the null that each d is symmetric about 0 and independent (the two
    planners exchangeable on each variant), each d's sign is a fair coin, and p is the share of sign vectors whose |sum|
    reaches the observed one. Exact over all 2^n vectors of the nonzero d for n <=
    EXACT_FLIPS, else over `draws` seeded random ones ((1 + hits) / (1 + draws)). With n
    nonzero differences p is at least 2 / 2^n: two variants can never separate two planners."""
    d = np.asarray(d, dtype=float)
    d = d[d != 0]
    if len(d) == 0:
        return 1.0
    observed = abs(d.sum()) - 1e-12 * np.abs(d).sum()  # ties count as reaching it
    if len(d) <= EXACT_FLIPS:
        signs = 1 - 2 * ((np.arange(2 ** len(d))[:, None] >> np.arange(len(d))) & 1)
        return float(np.mean(np.abs(signs @ d) >= observed))
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=(draws, len(d)))
    return float((1 + np.sum(np.abs(signs @ d) >= observed)) / (1 + draws))


def holm(p_values) -> list[float]:
    """Holm's step-down adjusted p-values (Holm 1979), in the input's order: the family-wise
    error rate is at most the level at which an adjusted p is called significant."""
    p = np.asarray(p_values, dtype=float)
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate(p[order] * (len(p) - np.arange(len(p)))))
    out = np.empty_like(p)
    out[order] = adjusted
    return out.tolist()


def base_variant(variant: str) -> str:
    """The family draw a suite variant is made from: its name without an entry's suffix
    ("cut_in~eval.0.3/cv" -> "cut_in~eval.0.3")."""
    return variant.split("/")[0]


def paired_differences(records: list[dict], seed: int = 0, resamples: int = 2000) -> list[dict]:
    """Planner against planner on the same variants, for each entry and over all ("all"):
    for each pair of labels (a, b) at one horizon (a the one whose records come first) and each
    verdict v in `PAIRED`, over the variants both ran, d = (a's mean v over its runs there) -
    (b's). Over "all" the unit is the base variant (`base_variant`): the entries that re-run
    a family's variants under other conditions (cut_in/cv, oncoming/cv, overtake/disturbed)
    are averaged with it, d per base variant, since they are not independent draws. The row
    has the mean of d over the units, a 95 % bootstrap interval that resamples them (within
    each family for "all", `stratified_bootstrap_mean`; descriptive, and only with at least
    MIN_BOOTSTRAP_RUNS units in every family), the sign-flip test's p-value (`sign_flip_p`)
    and its Holm adjustment over the pairs of the same entry and verdict (``v_p_holm``: the
    family of tests is one entry's and one verdict's pairs, not the whole table); a pair is
    separated on v when that is below SEPARATED. The variant is the unit: seeds on one variant
    are not independent draws of the family, so run-level intervals (Wilson over runs) are too
    narrow to rank two planners by. Runs on a variant without a certificate (``certified``
    False) are left out, as in the table's "all": the estimand is the mean difference over
    the certified variants both planners ran, each variant weighted equally (so "all" weights
    each entry by its number of such variants)."""
    kept = [r for r in records if r.get("certified") is not False]
    per: dict = {}
    for r in kept:
        per.setdefault((r["label"], r["horizon"], r["entry"], r["variant"]), []).append(r)
    configs = list(dict.fromkeys((r["label"], r["horizon"]) for r in kept))
    entries = list(dict.fromkeys(r["entry"] for r in kept)) + ["all"]
    out = []
    for entry in entries:
        for i, (a, H) in enumerate(configs):
            for b, H_b in configs[i + 1:]:
                if H_b != H:
                    continue
                cells = sorted({(e, v) for (lab, h, e, v) in per if lab == a and h == H and entry in ("all", e)}
                               & {(e, v) for (lab, h, e, v) in per if lab == b and h == H and entry in ("all", e)})
                if not cells:
                    continue
                # one unit per base variant: an entry that re-runs another's variants (cut_in/cv
                # of cut_in's, overtake/disturbed of overtake's) is the same draw of the family,
                # so over "all" its difference is averaged with the base's, not counted apart
                units: dict = {}
                for e, v in cells:
                    units.setdefault(base_variant(v), []).append((e, v))
                strata = [e.split("/")[0] for e, _ in (members[0] for members in units.values())]
                per_stratum = min(strata.count(x) for x in set(strata))
                row = {"entry": entry, "a": a, "b": b, "horizon": H, "variants": len(units)}
                for verdict in PAIRED:
                    d = [np.mean([np.mean([r[verdict] for r in per[(a, H, e, v)]])
                                  - np.mean([r[verdict] for r in per[(b, H, e, v)]]) for e, v in members])
                         for members in units.values()]
                    lo = hi = None
                    if per_stratum >= MIN_BOOTSTRAP_RUNS:
                        lo, hi = stratified_bootstrap_mean(d, strata, seed, resamples)
                    row.update({verdict: float(np.mean(d)), f"{verdict}_lo": lo, f"{verdict}_hi": hi,
                                f"{verdict}_p": sign_flip_p(d, seed)})
                out.append(row)
    for entry in entries:  # Holm over the pairs of one entry, per verdict
        rows = [r for r in out if r["entry"] == entry]
        for verdict in PAIRED:
            for r, p in zip(rows, holm([r[f"{verdict}_p"] for r in rows])):
                r[f"{verdict}_p_holm"] = p
    return out


def paired_markdown(rows: list[dict]) -> str:
    """`paired_differences` as a table; "separated" names the verdicts whose Holm-adjusted
    sign-flip p-value is below SEPARATED."""
    head = (["family", "a", "b", "H", "variants"]
            + [f"{v}: a - b, mean [95 % bootstrap over variants, descriptive] (Holm p)" for v in PAIRED]
            + [f"separated (sign-flip test, Holm over this family's pairs per verdict, {SEPARATED:g})"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [(f"{r[v]:+.2f}" + ("" if r[f"{v}_lo"] is None else f" [{r[f'{v}_lo']:+.2f}, {r[f'{v}_hi']:+.2f}]")
                  + f" ({r[f'{v}_p_holm']:.3g})") for v in PAIRED]
        apart = [v for v in PAIRED if r[f"{v}_p_holm"] < SEPARATED]
        lines.append("| " + " | ".join([r["entry"], r["a"], r["b"], str(r["horizon"]), str(r["variants"])] + cells
                                       + [", ".join(apart) or "---"]) + " |")
    return "\n".join(lines) + "\n"


GOAL_VERDICTS = ("goal", "cr_success")  # on CommonRoad files (`goal_verdicts`)


def goal_verdicts(row: dict) -> dict:
    """A run's verdicts by CommonRoad's rules, as `enkmp.metrics.summarize` stored them for a
    scenario imported from a CommonRoad file: ``goal`` (its ``goal_reached``: the planning
    problem's goal reached within its time window) and ``cr_success`` (its ``success`` there:
    the goal reached, no collision, no off-road step); elsewhere (no goal test stored) both
    None. A suite run's key holds the code version, so its row is always of today's schema."""
    if row.get("goal_reached") is None:
        return {"goal": None, "cr_success": None}
    return {"goal": int(row["goal_reached"]), "cr_success": int(row["success"])}


def verdicts(row: dict) -> dict:
    """A run's two verdicts from its stored counts (collisions, margin_violations, off_road,
    failures): ``safe`` (1 when no collision, margin violation or off-road step), ``clean``
    (1 when no rejected plan, failures == 0) and ``rejected`` (the rejected plans, failures)."""
    safe = int(row["collisions"] == 0 and row["margin_violations"] == 0 and row["off_road"] == 0)
    return {"safe": safe, "clean": int(row["failures"] == 0), "rejected": int(row["failures"])}


def group_statistics(runs: list[dict], solve_times: list[np.ndarray], seed: int = 0) -> dict:
    """The suite's statistics over one group of runs (dicts with safe, clean, rejected, ratio
    and the driving metrics, see `verdicts`) and their per-step solve times: for each verdict v
    in (safe, clean, safe_and_clean: both in the same run) the count ``v``, ``v_rate`` and its
    Wilson interval ``v_lo``, ``v_hi``; ``rejected_mean`` and ``rejected_total``, with the
    bootstrap interval of the mean ``rejected_lo``, ``rejected_hi`` from `MIN_BOOTSTRAP_RUNS`
    runs on (None below); ``timed_alone``: how many of the runs were timed alone (a run's
    ``timed_alone`` flag, `suite_records`; a run without one counts as alone)."""
    n = len(runs)
    out = {"runs": n, "timed_alone": sum(1 for r in runs if r.get("timed_alone", True))}
    joint = [dict(r, safe_and_clean=int(bool(r["safe"]) and bool(r["clean"]))) for r in runs]
    verdicts_here = ["safe", "clean", "safe_and_clean"]
    if runs and all(r.get("goal") is not None for r in runs):  # CommonRoad files: their goal test too
        verdicts_here += list(GOAL_VERDICTS)
    for verdict in verdicts_here:
        k = int(sum(r[verdict] for r in joint))
        lo, hi = wilson_interval(k, n)
        out.update({verdict: k, f"{verdict}_rate": k / n, f"{verdict}_lo": lo, f"{verdict}_hi": hi})
    rejected = np.array([r["rejected"] for r in runs], dtype=float)
    out["rejected_mean"], out["rejected_total"] = float(np.mean(rejected)), int(rejected.sum())
    out["rejected_lo"] = out["rejected_hi"] = None
    if n >= MIN_BOOTSTRAP_RUNS:
        out["rejected_lo"], out["rejected_hi"] = bootstrap_interval(rejected, np.mean, seed)
    ratios = np.array([r["ratio"] for r in runs if r.get("ratio") is not None], dtype=float)
    times = np.concatenate(solve_times) if solve_times else np.zeros(0)
    out.update({"ratio_median": float(np.median(ratios)) if len(ratios) else None,
                "ratio_lo": None, "ratio_hi": None,
                "time_median_s": float(np.median(times)) if len(times) else None,
                "time_p95_s": float(np.percentile(times, 95)) if len(times) else None})
    if len(ratios):
        out["ratio_lo"], out["ratio_hi"] = bootstrap_median_interval(ratios, seed)
    for name in DRIVING:
        vals = [math.inf if r.get(name) is None else r[name] for r in runs]
        out[name] = float(np.median(vals)) if vals else None
    return out


# --- running -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SuiteRun:
    """One run of the suite: which entry and variant it belongs to, and its spec."""

    entry: str
    variant: str
    spec: object  # enkmp.sweep.RunSpec


def suite_variants(entries=SUITE, variants: int = DEFAULT_VARIANTS, comfort: bool = True,
                   plant: str = "single_track", split: str = "eval") -> list[tuple[str, str, dict, str]]:
    """[(entry, variant name, config, source)]: K variants of each entry (of the "eval" split;
    `suite_training` draws the "tune" split), on `plant` (`PLANTS`: the scripted families'
    `DYNAMIC` settings, or the files' own), with the `COMFORT` limits (when `comfort`) and then
    the entry's overrides applied."""
    import scenarios
    from scenarios.scenario import set_path

    if plant not in PLANTS:
        raise ValueError(f"suite plant = {plant!r}: must be one of {', '.join(PLANTS)}")
    out = []
    for entry in entries:
        if entry.family == RECORDED:
            for path in recorded_files()[:variants]:
                sc = scenarios.load(str(path))
                out.append((entry.name, sc.name, sc.config, str(path)))
            continue
        for name, config, source in scenarios.variants(entry.family, variants, seed=0, split=split):
            if plant == "single_track":
                for path, value in DYNAMIC.items():
                    set_path(config, path, value)
                config = scenarios.parse(config, f"{source} (suite dynamic plant)")
            if comfort:
                for path, value in COMFORT.items():
                    set_path(config, path, value)
                config = scenarios.parse(config, f"{source} (suite comfort limits)")
            overrides = {k: v for k, v in entry.overrides.items() if not (plant == "single_track" and k in KINEMATIC_ONLY)}
            if overrides:
                for path, value in overrides.items():
                    set_path(config, path, value)
                name = f"{name}/{entry.name.rsplit('/', 1)[-1]}"  # "cut_in~eval.0.1/cv"
                config["name"] = name
                config = scenarios.parse(config, f"{source} ({entry.name})")
            out.append((entry.name, name, config, source))
    return out


# Tuning under the suite's conditions (`enkmp tune --conditions suite`, `enkmp.tune`): the
# training variants are the "tune" split of the scripted families, taken in this order one
# family at a time (variant i from family i mod 7), on the dynamic plant with the COMFORT limits,
# so a search over K variants and a re-score over the next R see different families while
# K + R <= 7 (beyond, the cycle wraps; and overtake_rear is overtake with a car closing behind).
TUNE_FAMILIES = ("overtake", "cut_in", "merge", "oncoming", "s_bend", "parked", "overtake_rear")


def suite_training(count: int) -> list[tuple[str, dict, str]]:
    """The first `count` training variants under the suite's conditions: variant i is the
    (i // 7)-th "tune" draw of family ``TUNE_FAMILIES[i % 7]``, on the dynamic plant with the
    `COMFORT` limits, as `suite_variants` makes the eval split. (name, config, source)
    triples, as `enkmp.tune.training_scenarios` gives."""
    out = []
    for i in range(count):
        family = TUNE_FAMILIES[i % len(TUNE_FAMILIES)]
        _, name, config, source = suite_variants((SuiteEntry(family, family),), i // len(TUNE_FAMILIES) + 1,
                                                 split="tune")[-1]
        out.append((name, config, source))
    return out


def suite_tuned_path(planner: str):
    """Where `enkmp tune --conditions suite` writes `planner`'s record and `suite_tuned` reads it."""
    import solvers

    return solvers.TUNED_DIR / "suite" / f"{planner}.json"


def suite_tuned(planner: str) -> dict:
    """The options `planner` was tuned to under the suite's conditions
    (``solvers/tuned/suite/<planner>.json``, `enkmp tune --conditions suite`), or {} when it
    has no such record. The suite runs them as a row of their own, "<planner>+suite-tuned",
    at every H and N it runs (the record's ``budget`` says where it was tuned; its overall
    choice, not a ``by_horizon`` set)."""
    path = suite_tuned_path(planner)
    if not path.exists():
        return {}
    # `forms` and `planner_label` ask once per run and record: parse the file once per version of it
    return dict(_record_options(str(path), path.stat().st_mtime_ns))


@functools.lru_cache(maxsize=None)
def _record_options(path: str, mtime_ns: int) -> tuple:
    import json

    with open(path) as fh:
        return tuple(json.load(fh)["options"].items())


def recorded_files() -> list:
    """The shipped recorded CommonRoad files (scenarios/data/commonroad/*.xml), sorted by name."""
    from importlib import resources

    folder = resources.files("scenarios") / "data" / "commonroad"
    return sorted((p for p in folder.iterdir() if p.name.endswith(".xml")), key=lambda p: p.name)


def forms(planner: str, slacked: bool = True) -> list[dict]:
    """The option sets a planner runs with in the suite: its `SUITE_OPTIONS`, for the
    planners in `SLACKED` (when `slacked`) the same with ``slack = SLACK_WEIGHT``, and its
    `VARIANTS`."""
    base = dict(SUITE_OPTIONS.get(planner, {}))
    tuned = suite_tuned(planner)
    return ([base] + ([dict(base, slack=SLACK_WEIGHT)] if slacked and planner in SLACKED else [])
            + [dict(base, **variant) for variant in VARIANTS.get(planner, ())]
            + ([dict(base, **tuned)] if tuned else []))


def planner_label(planner: str, options: dict) -> str:
    """The planner's name in the suite's rows: ``ipopt``, ``ipopt+slack`` for its slacked form,
    ``+own-start`` after it for ``after_rejection="own"`` (`scripts/slack_forms.py --own-start`),
    ``enks+iterative`` for enks's iterative scheme (with its other non-default options after
    it, ``enks+iterative,relaxation=0.3``, so two variants never share a row)."""
    tuned = suite_tuned(planner)
    if tuned and options == dict(SUITE_OPTIONS.get(planner, {}), **tuned):
        return planner + "+suite-tuned"  # exactly the record's settings (`suite_tuned`): a row of their own
    label = planner + ("+slack" if options.get("slack", 0) > 0 else "")
    if options.get("after_rejection") == "own":  # ipopt/sqp_rti continuing their own rejected solution
        label += "+own-start"
    if options.get("scheme") == "iterative":
        import solvers

        defaults = solvers.key_options(planner, solvers.options_of(planner, scheme="iterative"))
        given = solvers.key_options(planner, dict(options))
        extras = [f"{k}={v}" for k, v in sorted(given.items())
                  if k not in ("scheme", "ensemble") and k in defaults and v != defaults[k]]
        label += "+iterative" + "".join("," + e for e in extras)
    return label


def certificate_runs(runs: list[SuiteRun], horizon: int = CERTIFY_HORIZON) -> list[SuiteRun]:
    """The oracle's runs (`CERTIFIER`, see CERTIFY_HORIZON) that certify the variants of
    `runs`: one per variant, and per seed where the variant draws from its seed (process
    noise), with the variant's steps. Named by the base variant (`base_variant`), so that an
    entry and its twin under another prediction (cut_in, cut_in/cv) share one oracle run;
    a twin with other conditions (overtake/disturbed's noise) keeps its own."""
    import copy

    from .sweep import RunSpec

    out, seen = [], set()
    for run in runs:
        spec = run.spec
        key = certificate_key(run)
        if key in seen:
            continue
        seen.add(key)
        config = copy.deepcopy(spec.scenario)
        if "name" in config:
            config["name"] = base_variant(config["name"])
        if "commonroad" not in config:
            reactive = any(o["behaviour"] == "idm" for o in config["obstacles"])
            config["prediction"] = "lane_constant_velocity" if reactive else "exact"
        # named by the base variant: an entry's /cv twin has the same true futures, and so the
        # same oracle run (its config differs only in the prediction, which the oracle sets)
        out.append(SuiteRun(run.entry, run.variant, RunSpec(base_variant(spec.scenario_name), config, spec.source, CERTIFIER,
                                                            dict(CERTIFY_OPTIONS), int(horizon), None, key[1],
                                                            spec.steps)))
    return out


def certified(row: dict, config: dict) -> bool:
    """Whether a run (its stored row, or a suite record) certifies its variant: safe
    (`verdicts`) and within the comfort limits the variant has on the plant, to
    CERTIFY_TOLERANCE: the lateral acceleration and the longitudinal jerk (from the plant's
    states; the steering rate the actuator and the plan judge hold). On a plant with process
    noise on the speed the states' jerk is the noise's, so there the jerk is judged through the
    commands instead: the judge's rate rows hold every applied plan to it, so a run certifies
    when it used no brake fallback (the lateral acceleration is judged on the plant as ever)."""
    comfort = dict(config.get("comfort") or {})
    noise = (config.get("disturbance") or {}).get("process_noise_std", [])
    if len(noise) > 3 and noise[3] > 0:
        # noise on the speed makes the plant's jerk the noise's (overtake/disturbed: 8.0-10.4
        # m/s^3 in every Ipopt run; the noise alone gives about 8), which no trajectory keeps
        # within the limit. The jerk the car was commanded is held to it by the judge's rate
        # rows on every applied plan, but not by the brake fallback (which may break it): so
        # there the jerk counts through the commands, a run with no brake fallback. The lateral
        # acceleration is still judged on the plant (the noise adds under 1.2 m/s^2 to it).
        comfort.pop("jerk_max", None)
        if row.get("fallback_brake"):
            return False
    within = all(comfort.get(limit) is None or (row.get(metric) or 0.0) <= CERTIFY_TOLERANCE * comfort[limit]
                 for limit, metric in (("lat_accel_max", "max_abs_lat_accel"), ("jerk_max", "max_abs_lon_jerk")))
    return bool(verdicts(row)["safe"]) and within


def conditions_digest(spec) -> str:
    """sha256 of what a variant is run under: its validated config (plant, model name, comfort
    limits, prediction, traffic, ...) and the episode's steps; not the weights file's contents
    nor the code (each record's ``code`` names that). Two batches' records of one variant pair
    and certify each other only when theirs are equal (`load_records`)."""
    import hashlib
    import json

    text = json.dumps({"scenario": spec.scenario, "steps": spec.steps}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def certificate_key(run: SuiteRun) -> tuple:
    """(variant, seed) of the certificate a run's variant needs: per seed where the variant
    draws from its seed (process noise), else seed 0's for all."""
    import scenarios

    return run.variant, run.spec.seed if scenarios.is_random(run.spec.scenario) else 0


def certificates(runs: list[SuiteRun], store, horizon: int = CERTIFY_HORIZON) -> dict:
    """{(variant, seed): True / False / None}: True where the oracle's run of
    `certificate_runs(runs)` or one of `runs` itself (each in `store`) certifies the variant
    (`certified`), False where the oracle ran and none does, None where the oracle has not
    run (or failed with an error) and none does: not checked."""
    by_key = {r["key"]: r for r in store.runs()}
    out = {}
    for run in certificate_runs(runs, horizon):
        row = by_key.get(run.spec.key)
        out[(run.variant, run.spec.seed)] = None if row is None else certified(row, run.spec.scenario)
    for run in runs:  # any safe run within the limits proves a way through
        row = by_key.get(run.spec.key)
        if row is not None and certified(row, run.spec.scenario):
            out[certificate_key(run)] = True
    return out


def suite_specs(planners, entries=SUITE, variants: int = DEFAULT_VARIANTS, seeds: int = DEFAULT_SEEDS,
                horizons=(40,), ensembles=(200,), steps: int | None = DEFAULT_STEPS, slacked: bool = True,
                comfort: bool = True, plant: str = "single_track") -> list[SuiteRun]:
    """One `SuiteRun` per planner x form (`forms`) x H x N (for planners that take an ensemble)
    x variant (`suite_variants`, with the `COMFORT` limits when `comfort`) x seed (seed 0
    alone for a deterministic planner, `solvers.stochastic`, on a scenario without random
    disturbances, `scenarios.is_random`)."""
    import solvers

    from .sweep import RunSpec, seeds_to_run

    runs = []
    for entry, name, config, source in suite_variants(entries, variants, comfort, plant):
        taken = []  # (planner, options) already run on this variant: `--planners enks,enks+suite-tuned` runs it once
        for wanted in planners:
            # a planner's name runs all its forms; a row's label ("enks+suite-tuned") that one form
            planner = wanted.partition("+")[0]
            for options in forms(planner, slacked):
                if (wanted != planner and planner_label(planner, options) != wanted) or (planner, options) in taken:
                    continue
                taken.append((planner, options))
                for H in horizons:
                    for N in (ensembles if solvers.takes(planner, "ensemble") else [None]):
                        for seed in seeds_to_run(planner, config, range(seeds)):
                            # a recorded file runs its own episode (to its goal, within its lanelets)
                            n_steps = None if "commonroad" in config else steps
                            runs.append(SuiteRun(entry, name, RunSpec(name, config, source, planner, dict(options),
                                                                      int(H), None if N is None else int(N), seed,
                                                                      n_steps)))
    return runs


def run_suite(planners, entries=SUITE, variants: int = DEFAULT_VARIANTS, seeds: int = DEFAULT_SEEDS,
              horizons=(40,), ensembles=(200,), store=None, workers: int = 1, steps: int | None = DEFAULT_STEPS,
              progress: bool = True, slacked: bool = True, comfort: bool = True,
              plant: str = "single_track", certify: bool = True, timed: bool = True) -> list[SuiteRun]:
    """Run (through `store`, skipping what is there) every planner on K eval variants of every
    entry with `seeds` seeds; returns the `SuiteRun`s. H and N are given by `horizons` and
    `ensembles`; `steps` per run (None: each family file's own); `comfort`: the `COMFORT`
    limits on every variant; `plant`: the scripted families' (`PLANTS`); `certify`: run the
    oracle of every variant too (`certificate_runs`; its runs are not in the returned list);
    `timed`: rerun alone every run that was timed beside others (`enkmp.store.timed_alone`),
    so that the time column holds times taken alone; without it the runs stand as they ran
    (with `workers` > 1: about 1/workers of the wall time) and the time cells say how many
    of their runs were timed alone. Verdicts, costs and metrics do not read the clock, except
    through Ipopt's CPU cap (`SUITE_OPTIONS`: runs sharing the cores' caches get fewer
    iterations per CPU second)."""
    from .sweep import run_sweep

    runs = suite_specs(planners, entries, variants, seeds, horizons, ensembles, steps, slacked, comfort, plant)
    if certify:  # untimed: only whether the oracle got through counts
        run_sweep([r.spec for r in certificate_runs(runs)], store, workers=workers, progress=progress)
    run_sweep([r.spec for r in runs], store, workers=workers, progress=progress)
    if timed:  # the suite reports times: any run timed beside others is rerun alone before it counts
        run_sweep([r.spec for r in runs], store, workers=1, progress=progress, alone=True)
    return runs


def _label(planner: str, ensemble) -> str:
    return planner if ensemble is None else f"{planner}[N={ensemble}]"


def suite_records(runs: list[SuiteRun], store, certify: bool = True) -> tuple[list[dict], dict]:
    """Each run's record (entry, variant, planner label, horizon, seed, total_cost, the
    `verdicts` safe, clean and rejected, driving metrics, ratio, and ``certified``: its
    variant's certificate, `certificates`: True / False, or None where it was not checked,
    always None without `certify`) and its per-step solve times {index: (T,)}."""
    import scenarios

    from .metrics import driving_metrics
    from .store import timed_alone

    certs = certificates(runs, store) if certify else {}
    stored = store.runs(errors=True)  # read once: the judged runs and those that raised
    by_key = {r["key"]: r for r in stored if r["error"] is None}
    raised = {r["key"]: (r["error"].strip() or "no message") for r in stored if r["error"] is not None}
    scenes: dict[str, object] = {}
    records, times = [], {}
    for run in runs:
        if run.spec.key in raised:  # a run that raised has no verdict: named, not counted
            warnings.warn(f"suite: run {run.variant} / {planner_label(run.spec.planner, run.spec.options)} "
                          f"seed {run.spec.seed} raised, left out of the tables: "
                          f"{raised[run.spec.key].splitlines()[-1]}", stacklevel=2)
    runs = [run for run in runs if run.spec.key not in raised]
    for i, run in enumerate(runs):
        row = by_key.get(run.spec.key)
        if row is None:
            raise KeyError(f"suite: run {run.variant} / {run.spec.planner} is not in the store")
        series = store.series(row["key"])
        if run.variant not in scenes:
            scenes[run.variant] = (scenarios.load(run.spec.source) if "commonroad" in run.spec.scenario else
                                   scenarios.Scenario(scenarios.parse(run.spec.scenario, run.spec.source), run.spec.source))
        planner = planner_label(run.spec.planner, run.spec.options)
        rec = {"entry": run.entry, "variant": run.variant, "planner": planner,
               "label": _label(planner, run.spec.ensemble), "horizon": run.spec.horizon,
               "seed": run.spec.seed, "total_cost": row["total_cost"], "timed_alone": timed_alone(row),
               "code": row["config"]["code"], "machine": row["machine"], **verdicts(row)}
        rec.update(goal_verdicts(row))
        cert = certificate_key(run)
        rec["certificate_seed"], rec["certified"] = cert[1], certs.get(cert)
        # whether this run itself certifies its variant (read by `merge_batches`, with or without `certify`),
        # and what the variant was run under (its config and steps: the plant, limits, prediction, ...)
        rec["certifies"], rec["conditions"] = certified(row, run.spec.scenario), conditions_digest(run.spec)
        rec.update(driving_metrics(series["states"], scenes[run.variant], series.get("obstacles")))
        records.append(rec)
        times[i] = np.asarray(series["solve_time"], dtype=float)
    for rec, ratio in zip(records, paired_ratios(records)):
        rec["ratio"] = ratio
    return records, times


# What a suite record must hold to make the tables again (`load_records`); ``code`` (the run's
# code digest) and ``machine`` are provenance, absent from records written before they were kept.
RECORD_FIELDS = ("entry", "variant", "planner", "label", "horizon", "seed", "total_cost", "safe", "clean", "rejected",
                 "ratio", "certified", "certificate_seed", *DRIVING)


class RecordsError(ValueError):
    """A records file that cannot be read as suite records; the message names the file and the field."""


def load_records(paths) -> list[dict]:
    """The suite records (`suite_records`, as `enkmp compare --suite` writes them to
    records.json) of one or more files, in order, for tables over runs made in several
    batches: each file a JSON list of records with every `RECORD_FIELDS` field. A run (entry,
    variant, label, H, seed) found twice is refused, naming both files: two batches that ran it
    twice (at two code versions, say) would count it twice."""
    import json

    records, seen, conditions = [], {}, {}
    for path in paths:
        try:
            with open(path) as fh:
                data = json.load(fh)
        except (OSError, ValueError) as exc:
            raise RecordsError(f"records {path}: cannot read it as JSON ({exc})") from None
        if not isinstance(data, list):
            raise RecordsError(f"records {path}: a JSON list of suite records expected, got {type(data).__name__}")
        for i, rec in enumerate(data):
            if not isinstance(rec, dict):
                raise RecordsError(f"records {path}: item {i} is a {type(rec).__name__}, not a record")
            missing = [f for f in RECORD_FIELDS if f not in rec]
            if missing:
                raise RecordsError(f"records {path}: record {i} has no {missing[0]!r}")
            run = (rec["entry"], rec["variant"], rec["label"], rec["horizon"], rec["seed"])
            if run in seen:
                raise RecordsError(f"records {path}: record {i} ({' / '.join(map(str, run))}) is also in {seen[run]}")
            seen[run] = path
            if rec.get("conditions") is not None:  # records written before it was kept have none
                first = conditions.setdefault(rec["variant"], (rec["conditions"], path))
                if first[0] != rec["conditions"]:
                    raise RecordsError(f"records {path}: record {i} ran variant {rec['variant']} under other conditions "
                                       f"(plant, limits, prediction or steps) than in {first[1]}: their costs do not "
                                       f"pair and their certificates do not carry over")
            records.append(dict(rec))
    return merge_batches(records) if len(paths) > 1 else records


def merge_batches(records: list[dict]) -> list[dict]:
    """Records of several batches as one run's would be: each run's cost ratio paired again
    with the reference's run on its variant from any batch (`paired_ratios`; a batch run
    without Ipopt has none of its own), and each variant's certificate the union of the
    batches' (``certified`` True where any batch's run or oracle certified it, or where a
    run's own record says it certifies it, ``certifies``, as a batch run without `certify`
    still records, on a variant some batch checked; else False where one checked it; else
    None), since a safe run within the
    limits certifies its variant whoever drove it. Records of one variant from two batches
    have the same ``conditions`` (`load_records` refuses them otherwise). Within one batch both
    are what `suite_records` gave."""
    flags: dict = {}
    checked = {(r["variant"], r["certificate_seed"]) for r in records if r["certified"] is not None}
    for r in records:
        key = (r["variant"], r["certificate_seed"])
        # a run that certifies its variant itself, where some batch checked the variant (where none
        # did, --no-certify everywhere, the variant stays unchecked, as in one run without certificates)
        flag = True if r.get("certifies") and key in checked else r["certified"]
        if flag is True or (flag is False and flags.get(key) is not True):
            flags[key] = flag
        else:
            flags.setdefault(key, flag)
    out = [dict(r, certified=flags[(r["variant"], r["certificate_seed"])]) for r in records]
    for r, ratio in zip(out, paired_ratios(out)):
        r["ratio"] = ratio
    return out


def record_versions(records: list[dict]) -> dict:
    """{code digest: runs} over `records` ("unknown" for records written without one)."""
    return dict(collections.Counter(rec.get("code") or "unknown" for rec in records))


UNCERTIFIED = " (not certified)"  # the suffix of an entry's rows over its variants without a certificate


def suite_rows(records: list[dict], times: dict, seed: int = 0) -> list[dict]:
    """The table: one row per (entry, planner label, H), entries in suite order, then "all".
    Runs on a variant that no run got through safely (``certified`` False, `certificates`) are
    grouped apart, in rows of the entry "<entry> (not certified)", and left out of "all";
    runs whose variant was not checked (None) count as before. Each row says how many of
    its entry's variants were certified (``certified``: "k of K", "k of K (m not checked)",
    "---" where none was checked)."""
    groups = [(r["entry"] + UNCERTIFIED) if r.get("certified") is False else r["entry"] for r in records]
    entries = []
    for entry in dict.fromkeys(r["entry"] for r in records):
        entries += [g for g in (entry, entry + UNCERTIFIED) if g in groups]
    entries.append("all")
    configs = list(dict.fromkeys((r["label"], r["horizon"]) for r in records))
    cells = {entry: _certified_cell(records, entry.removesuffix(UNCERTIFIED)) for entry in entries}
    rows = []
    for entry in entries:
        for label, H in configs:
            idx = [i for i, r in enumerate(records) if r["label"] == label and r["horizon"] == H
                   and ((entry == "all" and r.get("certified") is not False) or groups[i] == entry)]
            if not idx:
                continue
            # records read back from a file (`load_records`) carry no per-step times
            stats = group_statistics([records[i] for i in idx], [times[i] for i in idx if i in times], seed)
            rows.append({"entry": entry, "planner": label, "horizon": H, **stats,
                         "certified": cells[entry]})
    return rows


def _certified_cell(records: list[dict], entry: str) -> str:
    """ "k of K": of the K checked variants (per seed where a variant draws from it) of `entry`
    (or of every entry, "all"), k have a certificate; "---" where none was checked."""
    flags = {(r["entry"], r["variant"], r.get("certificate_seed")): r.get("certified")
             for r in records if entry in ("all", r["entry"])}
    checked = [f for f in flags.values() if f is not None]
    if not checked:
        return "---"
    unchecked = len(flags) - len(checked)
    return f"{sum(checked)} of {len(checked)}" + (f" ({unchecked} not checked)" if unchecked else "")


# --- tables ------------------------------------------------------------------------------------
def _fmt(value, spec: str, none: str = "---") -> str:
    if value is None:
        return none
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    return format(value, spec)


def _rejected_cell(r: dict) -> str:
    """The mean rejected plans per run with its bootstrap interval, or, in a group too small
    for one (`MIN_BOOTSTRAP_RUNS`), with the total: "0.50 (1 in 2)"."""
    if r["rejected_lo"] is None:
        return f"{r['rejected_mean']:.2f} ({r['rejected_total']} in {r['runs']})"
    return f"{r['rejected_mean']:.2f} [{r['rejected_lo']:.2f}, {r['rejected_hi']:.2f}]"


def _time_cell(r: dict) -> str:
    """Median / p95 time per step in ms, and, when some of the row's runs were timed beside
    others (`run_suite` without `timed`), how many were timed alone; "---" for rows made from
    records without times (`load_records`)."""
    if r["time_median_s"] is None:
        return "---"
    cell = (f"{_fmt(r['time_median_s'] and r['time_median_s'] * 1e3, '.1f')} / "
            f"{_fmt(r['time_p95_s'] and r['time_p95_s'] * 1e3, '.1f')}")
    alone = r.get("timed_alone", r["runs"])
    return cell if alone >= r["runs"] else f"{cell} ({alone} of {r['runs']} runs timed alone)"


def _cells(r: dict) -> list[str]:
    ratio = "1 (ref.)" if r["planner"] == REFERENCE else (
        "---" if r["ratio_median"] is None else f"{r['ratio_median']:.3f} [{r['ratio_lo']:.3f}, {r['ratio_hi']:.3f}]")
    rate = lambda v: f"{r[f'{v}_rate']:.2f} [{r[f'{v}_lo']:.2f}, {r[f'{v}_hi']:.2f}]"  # noqa: E731
    return [r["entry"], r["planner"], str(r["horizon"]), str(r["runs"]), r.get("certified", "---"), rate("safe"), rate("clean"),
            rate("safe_and_clean"), _rejected_cell(r), ratio,
            _time_cell(r),
            _fmt(r["progress_ratio"], ".3f"), _fmt(r["min_ttc_s"], ".2f"), _fmt(r["min_rear_ttc_s"], ".2f"),
            _fmt(r["traffic_max_decel"], ".2f"), _fmt(r["max_abs_lon_jerk"], ".2f"),
            _fmt(r["max_abs_lat_accel"], ".2f"), _fmt(r["uncomfortable_steps"], ".0f")]


HEADER = ["family", "planner", "H", "runs", "certified variants", "safe [95 % Wilson]", "clean [95 % Wilson]",
          "safe and clean [95 % Wilson]",
          f"rejected plans per run, mean [95 % bootstrap] (under {MIN_BOOTSTRAP_RUNS} runs: (total in runs))",
          "cost ratio to Ipopt, median [95 % bootstrap]", "time/step median / p95 (ms)", "progress ratio",
          "min TTC (s)", "min rear TTC (s)", "traffic max decel. (m/s^2)", "max |lon. jerk| (m/s^3)",
          "max |lat. acc.| (m/s^2)", "uncomfortable steps"]


GOAL_HEADER = ["goal reached [95 % Wilson]", "CommonRoad success [95 % Wilson]"]


def _header_and_cells(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """The table's header and cells: with the goal columns (`GOAL_VERDICTS`, after safe and
    clean) when some row has them (runs on CommonRoad files), "---" in the rows without."""
    cells = [_cells(r) for r in rows]
    if not any("goal_rate" in r for r in rows):
        return HEADER, cells
    at = HEADER.index("safe and clean [95 % Wilson]") + 1
    goal = [[(f"{r[f'{v}_rate']:.2f} [{r[f'{v}_lo']:.2f}, {r[f'{v}_hi']:.2f}]" if f"{v}_rate" in r else "---")
             for v in GOAL_VERDICTS] for r in rows]
    return HEADER[:at] + GOAL_HEADER + HEADER[at:], [c[:at] + g + c[at:] for c, g in zip(cells, goal)]


def markdown(rows: list[dict]) -> str:
    header, cells = _header_and_cells(rows)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c) + " |" for c in cells]
    return "\n".join(lines) + "\n"


def latex(rows: list[dict]) -> str:
    def tex(text: str) -> str:
        return text.replace("_", r"\_").replace("%", r"\%").replace("|", "$|$").replace("^2", "$^2$").replace("^3", "$^3$")

    header, cells = _header_and_cells(rows)
    lines = [r"\begin{tabular}{" + "l" * 3 + "r" * (len(header) - 3) + "}", r"\toprule",
             " & ".join(tex(h) for h in header) + r" \\", r"\midrule"]
    previous = None
    for r, row_cells in zip(rows, cells):
        if previous is not None and r["entry"] != previous:
            lines.append(r"\midrule")
        previous = r["entry"]
        lines.append(" & ".join(tex(c) for c in row_cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"
