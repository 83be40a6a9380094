"""Table I of the paper: total cost and average computation time per planning step, with
their change relative to the gradient solver, for H in {40, 60} and N in {50, 100, 200}.

What differs: the gradient solver is our Ipopt (CasADi, exact Hessian), not MATLAB's MPC
toolbox, so it does not fail at H = 60 and its row there has numbers; the weights, road and
traffic are ours (see the README), so compare ratios, not absolute costs; our extra planners
(SQP-RTI, the Gauss-Newton smoother IEKS on the paper's virtual system, MPPI, particle,
random shooting) are extra rows; "EnKS" is `enks`, the paper's Algorithm 1 with its tuned
settings. Written as Markdown and LaTeX.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import solvers
from enkmp.suite import bootstrap_interval
from enkmp.sweep import seeds_to_run

from paper_figures.common import (EXTRA_PLANNERS, LEADING_PLANNERS, PAPER_ENSEMBLES, PAPER_HORIZONS, conditions,
                                  ensure, label, parser, spec)


def specs(steps: int, horizons=PAPER_HORIZONS, ensembles=PAPER_ENSEMBLES, planners=LEADING_PLANNERS + EXTRA_PLANNERS,
          seeds=(0,)):
    """Every row's runs: each planner at each H (and N, if it takes one), over every seed
    in `seeds` if its plans depend on the seed (`solvers.stochastic`) or the scenario draws
    from it (`scenarios.is_random`), else once (the first seed)."""
    out = []
    for H in horizons:
        for planner in planners:
            for N in (ensembles if solvers.takes(planner, "ensemble") else [None]):
                run = spec(planner, H, N, steps)
                for seed in seeds_to_run(planner, run.scenario, seeds):
                    out.append(spec(planner, H, N, steps, seed=seed))
    return out


def _interval(values, seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi): the mean over seeds and its 95 % percentile-bootstrap interval (lo = hi
    = the mean for one value)."""
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), float(values.mean()), float(values.mean())
    lo, hi = bootstrap_interval(values, np.mean, seed=seed)
    return float(values.mean()), lo, hi


def rows(records: list[dict], timed: list[dict] | None = None) -> list[dict]:
    """One row per planner x H x N: over its seeds, the mean and 95 % bootstrap interval of the
    total cost, of the paired cost change against Ipopt at that H (per seed: Ipopt's run of
    that seed, or its one run where it ran once, being deterministic on a scenario without
    random disturbances) and of the rejected plans
    (failures); collisions and margin violations summed over the seeds. Times come from
    `timed` (the runs timed alone: the first seed's, or every seed's; default: every record's
    first seed): the mean step (the paper's figure; with several timed seeds in a cell, their
    mean and 95 % bootstrap interval), the median and 95th percentile of the warm steps and the
    cold step (means over the cell's timed runs)."""
    groups: dict = {}
    for r in records:
        groups.setdefault((r["horizon"], r["planner"]), []).append(r)
    timing: dict = {}
    for r in (timed if timed is not None else []):
        timing.setdefault((r["horizon"], r["planner"]), []).append(r)
    base = {H: sorted(rs, key=lambda r: r["seed"]) for (H, planner), rs in groups.items()
            if rs[0]["config"]["planner"] == "ipopt"}
    table, made = [], conditions(records, timed) if records else ""
    for (H, planner), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        refs = base.get(H)
        ref = None if refs is None else refs[0]
        t = _times(timing.get((H, planner), [rs[0]]))
        t_ref = None if ref is None else _times(timing.get((H, ref["planner"]), [ref]))
        is_ref = ref is not None and planner == ref["planner"]
        change = None
        if ref is not None and not is_ref:
            # paired: Ipopt's run of the same seed, or its one run (deterministic, a seed-free scenario)
            by_seed = {r["seed"]: r["total_cost"] for r in refs}
            pairs = [(r["total_cost"], by_seed.get(r["seed"], ref["total_cost"])) for r in rs]
            if all(c > 0 for _, c in pairs):
                change = _interval([100 * (c / c_ref - 1) for c, c_ref in pairs])
        table.append({
            "horizon": H, "method": label(rs[0]), "ensemble": rs[0]["ensemble"], "seeds": len(rs), "stochastic": solvers.stochastic(rs[0]["config"]["planner"]),
            "total_cost": _interval([r["total_cost"] for r in rs]), "cost_change": change,
            "failures": _interval([r["failures"] for r in rs]),
            "collisions": sum(r["collisions"] for r in rs), "margin_violations": sum(r["margin_violations"] for r in rs),
            "time_s": t["mean_solve_time_s"], "time_interval": t["interval"],
            "warm_median_s": t.get("warm_median_solve_time_s"),
            "warm_p95_s": t.get("warm_p95_solve_time_s"), "cold_s": t.get("cold_solve_time_s"),
            "time_change": None if t_ref is None or is_ref else 100 * (t["mean_solve_time_s"] / t_ref["mean_solve_time_s"] - 1),
            "du_a": float(np.mean([r["mean_abs_du_0"] for r in rs])),
            "du_delta": float(np.mean([r["mean_abs_du_1"] for r in rs])),
            "conditions": made,
        })
    return table


def _times(runs: list[dict]) -> dict:
    """A cell's times from its timed runs: the mean step's mean and 95 % bootstrap interval
    over them (a point for one run), the other figures their means (None where a run has none)."""
    out = {"interval": _interval([r["mean_solve_time_s"] for r in runs])}
    out["mean_solve_time_s"] = out["interval"][0]
    for key in ("warm_median_solve_time_s", "warm_p95_solve_time_s", "cold_solve_time_s"):
        values = [r.get(key) for r in runs]
        out[key] = None if any(v is None for v in values) else float(np.mean(values))
    return out


def _pct(value):
    return "---" if value is None else f"{value:+.1f}"


def _cell(stat, spec: str = ",.1f", signed: bool = False) -> str:
    """'mean [lo, hi]', or the value alone when the interval is a point (one seed)."""
    if stat is None:
        return "---"
    mean, lo, hi = stat
    fmt = ("+" if signed else "") + spec
    if lo == hi:
        return format(mean, fmt)
    return f"{format(mean, fmt)} [{format(lo, fmt)}, {format(hi, fmt)}]"


def _ms(value) -> str:
    return "---" if value is None else f"{1e3 * value:.1f}"


def markdown(table: list[dict]) -> str:
    lines = ["| H | Method | Seeds | Total cost | Relative cost change (%) | Rejected plans | Collisions | "
             "Margin violations | Mean step (s) | Relative time change (%) | Warm step median / p95 (ms) | "
             "Cold step (ms) | Mean abs. change a / delta |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        seeds = str(r["seeds"]) if r["stochastic"] else "1 (deterministic)"
        lines.append(f"| {r['horizon']} | {r['method']} | {seeds} | {_cell(r['total_cost'])} | "
                     f"{_cell(r['cost_change'], '.1f', signed=True)} | {_cell(r['failures'], '.1f')} | "
                     f"{r['collisions']} | {r['margin_violations']} | {_cell(r['time_interval'], '.4f')} | {_pct(r['time_change'])} | "
                     f"{_ms(r['warm_median_s'])} / {_ms(r['warm_p95_s'])} | {_ms(r['cold_s'])} | "
                     f"{r['du_a']:.3f} / {r['du_delta']:.4f} |")
    if table:
        lines += ["", f"_{table[0]['conditions']}_"]
    return "\n".join(lines) + "\n"


def latex(table: list[dict]) -> str:
    lines = [r"\begin{tabular}{c l r r r r}", r"\toprule",
             r"$H$ & Method & Total Cost & Average Computation Time (s) & Relative Cost Change (\%) & "
             r"Relative Computation Time Change (\%) \\", r"\midrule"]
    previous = None
    for r in table:
        if previous is not None and r["horizon"] != previous:
            lines.append(r"\cmidrule(l){1-6}")
        previous = r["horizon"]
        change = None if r["cost_change"] is None else r["cost_change"][0]
        lines.append(f"{r['horizon']} & {r['method']} & {r['total_cost'][0]:,.1f} & {r['time_s']:.4f} & "
                     f"{_pct(change)} & {_pct(r['time_change'])} \\\\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, seeds=(0,),
         time_every_seed: bool = False, **grid) -> list[Path]:
    """Run what is missing (every seed with `workers`; the runs whose times the table shows,
    the first seed's or with `time_every_seed` every seed's, rerun alone where they were not
    timed alone) and write table1.md and table1.tex."""
    every = specs(steps, seeds=tuple(seeds), **grid)
    timed = list(every) if time_every_seed else [s for s in every if s.seed == seeds[0]]
    records = ensure(store, every, workers, progress, timed=timed)
    by_key = {r["key"]: r for r in records}
    table = rows(records, [by_key[s.key] for s in timed])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1.md").write_text(markdown(table))
    (out / "table1.tex").write_text(latex(table))
    return [out / "table1.md", out / "table1.tex"]


def main(argv=None):
    from enkmp.store import ResultsStore

    args = parser(__doc__.splitlines()[0]).parse_args(argv)
    with ResultsStore(args.db) as store:
        paths = make(store, args.out, args.steps, args.workers)
    print(paths[0].read_text())


if __name__ == "__main__":
    main()
