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

import solvers

from paper_figures.common import (EXTRA_PLANNERS, LEADING_PLANNERS, PAPER_ENSEMBLES, PAPER_HORIZONS, conditions,
                                  ensure, label, parser, spec)


def specs(steps: int, horizons=PAPER_HORIZONS, ensembles=PAPER_ENSEMBLES, planners=LEADING_PLANNERS + EXTRA_PLANNERS):
    """Every row's run: each planner at each H, and at each N if it takes one."""
    out = []
    for H in horizons:
        for planner in planners:
            for N in (ensembles if solvers.takes(planner, "ensemble") else [None]):
                out.append(spec(planner, H, N, steps))
    return out


def rows(records: list[dict]) -> list[dict]:
    """One row per run: the store's metrics, and the change against the Ipopt run at that H."""
    base = {r["horizon"]: r for r in records if r["config"]["planner"] == "ipopt" and r["failures"] == 0}
    table, made = [], conditions(records) if records else ""
    for r in records:
        ref = base.get(r["horizon"])
        is_ref = ref is not None and r["key"] == ref["key"]
        table.append({
            "horizon": r["horizon"], "method": label(r), "total_cost": r["total_cost"],
            "time_s": r["mean_solve_time_s"], "failures": r["failures"], "collisions": r["collisions"],
            "margin_violations": r["margin_violations"], "conditions": made,
            "du_a": r["mean_abs_du_0"], "du_delta": r["mean_abs_du_1"],
            "cost_change": None if ref is None or is_ref else 100 * (r["total_cost"] / ref["total_cost"] - 1),
            "time_change": None if ref is None or is_ref else 100 * (r["mean_solve_time_s"] / ref["mean_solve_time_s"] - 1),
        })
    return table


def _pct(value):
    return "---" if value is None else f"{value:+.1f}"


def markdown(table: list[dict]) -> str:
    lines = ["| H | Method | Total cost | Average computation time (s) | Relative cost change (%) | "
             "Relative computation time change (%) | Collisions | Margin violations | Failures | Mean abs. change a / delta |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['horizon']} | {r['method']} | {r['total_cost']:,.1f} | {r['time_s']:.4f} | "
                     f"{_pct(r['cost_change'])} | {_pct(r['time_change'])} | {r['collisions']} | "
                     f"{r['margin_violations']} | {r['failures']} | {r['du_a']:.3f} / {r['du_delta']:.4f} |")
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
        lines.append(f"{r['horizon']} & {r['method']} & {r['total_cost']:,.1f} & {r['time_s']:.4f} & "
                     f"{_pct(r['cost_change'])} & {_pct(r['time_change'])} \\\\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def make(store, out, steps: int = 500, workers: int = 1, progress: bool = True, **grid) -> list[Path]:
    table = rows(ensure(store, specs(steps, **grid), workers, progress))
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
