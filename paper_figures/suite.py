"""Beyond the paper: the scenario suite's figures, drawn from `enkmp.suite.suite_rows`.

Not in the paper (it has one scenario). `suite_safe`: the rate of safe runs (no collision,
margin violation or off-road step) per family with its 95 % Wilson interval; `suite_clean`:
the rate of clean runs (no rejected plan) per family, likewise; `suite_cost_ratio`: the
median paired cost ratio to Ipopt per family with its 95 % bootstrap interval;
`suite_pareto`: over all families, median cost ratio (bootstrap interval) against time per
planning step (the bar runs from the median to the 95th percentile). One marker per planner
and H, the same in every panel.

``python -m paper_figures.suite [--db results.db] [--out DIR] [--variants K] [--seeds S]``
runs (or reads from the store) the default suite and draws these.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figures.common import pyplot, save

MARKERS = ("s", "o", "^", "D", "x", "v", "P", "*", "h")


def _configs(rows):
    return list(dict.fromkeys((r["planner"], r["horizon"]) for r in rows))


def _name(planner, H, many_h):
    return f"{planner} H={H}" if many_h else planner


def make_figures(rows: list[dict], out) -> list[Path]:
    """Write suite_safe, suite_clean, suite_cost_ratio and suite_pareto (PNG and PDF) into `out`.
    The rows over variants without a certificate ("<family> (not certified)") are left out:
    they are no family's result (the tables show them)."""
    from enkmp.suite import UNCERTIFIED

    plt = pyplot()
    rows = [r for r in rows if not r["entry"].endswith(UNCERTIFIED)]
    configs = _configs(rows)
    many_h = len({H for _, H in configs}) > 1
    entries = [e for e in dict.fromkeys(r["entry"] for r in rows)]
    x = np.arange(len(entries))
    width = 0.8 / max(len(configs), 1)
    written = []

    panels = (  # (row key: value, interval from _lo to _hi; y label; file; title)
        ("safe_rate", "safe runs: no collision, margin violation\nor off-road step (rate, 95 % Wilson interval)",
         "suite_safe", "Safe runs per family"),
        ("clean_rate", "clean runs: no rejected plan\n(rate, 95 % Wilson interval)", "suite_clean",
         "Clean runs per family"),
        ("ratio_median", "cost / Ipopt's, same variant and seed\n(median, 95 % bootstrap interval)",
         "suite_cost_ratio", "Paired cost ratio to Ipopt per family"))
    for key, ylabel, fname, title in panels:
        stem = key.rsplit("_", 1)[0]  # safe_rate -> safe_lo, safe_hi; ratio_median -> ratio_lo, ratio_hi
        rate = key.endswith("_rate")
        fig, ax = plt.subplots(figsize=(max(7.0, 1.1 * len(entries) + 2), 4.2))
        for j, (planner, H) in enumerate(configs):
            xs, ys, lo, hi = [], [], [], []
            for i, entry in enumerate(entries):
                r = next((r for r in rows if r["entry"] == entry and r["planner"] == planner and r["horizon"] == H), None)
                if r is None or r[key] is None:
                    continue
                xs.append(i - 0.4 + width * (j + 0.5))
                ys.append(r[key])
                # clipped at 0: a bootstrap interval of equal values can miss its median by rounding
                lo.append(max(0.0, r[key] - r[f"{stem}_lo"]))
                hi.append(max(0.0, r[f"{stem}_hi"] - r[key]))
            if xs:
                ax.errorbar(xs, ys, yerr=[lo, hi], fmt=MARKERS[j % len(MARKERS)], capsize=3, markersize=5,
                            label=_name(planner, H, many_h))
        ax.set_xticks(x)
        ax.set_xticklabels(entries, rotation=20, ha="right")
        for i in x[1::2]:
            ax.axvspan(i - 0.5, i + 0.5, color="0.94", zorder=0)
        ax.set_xlim(-0.5, len(entries) - 0.5)
        ax.set_ylabel(ylabel)
        if rate:
            ax.set_ylim(-0.03, 1.03)
        else:
            ax.set_yscale("log")
            ax.axhline(1.0, color="0.5", linewidth=0.8, linestyle="--")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=min(len(configs), 4), loc="upper center", bbox_to_anchor=(0.5, -0.22))
        ax.set_title(title)
        written += save(fig, out, fname)

    if not any(r["entry"] == "all" and r["time_median_s"] is not None for r in rows):
        return written  # no times (tables made from records files): no cost-against-time figure
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    shared = 0  # runs of the plotted rows timed beside others (enkmp.suite.run_suite without timed)
    for j, (planner, H) in enumerate(configs):
        r = next((r for r in rows if r["entry"] == "all" and r["planner"] == planner and r["horizon"] == H), None)
        if r is None or r["ratio_median"] is None or r["time_median_s"] is None:
            continue
        t, p95 = r["time_median_s"] * 1e3, r["time_p95_s"] * 1e3
        shared += r["runs"] - r.get("timed_alone", r["runs"])
        ax.errorbar([t], [r["ratio_median"]], xerr=[[0.0], [p95 - t]],
                    yerr=[[r["ratio_median"] - r["ratio_lo"]], [r["ratio_hi"] - r["ratio_median"]]],
                    fmt=MARKERS[j % len(MARKERS)], capsize=3, label=_name(planner, H, many_h))
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    for axis in (ax.xaxis, ax.yaxis):  # 1-2-5 labels: log minor labels collide on short ranges
        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("time per planning step (ms): median, bar to p95"
                  + (f"\n({shared} runs timed beside other runs, not alone)" if shared else ""))
    ax.set_ylabel("cost / Ipopt's over all families\n(median, 95 % bootstrap interval)")
    ax.set_title("Cost against compute over the suite: lower left is better")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    written += save(fig, out, "suite_pareto")
    return written


def main(argv=None):
    import argparse

    from enkmp import suite
    from enkmp.store import ResultsStore

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", default="results.db")
    p.add_argument("--out", default="out/figures")
    p.add_argument("--variants", type=int, default=suite.DEFAULT_VARIANTS)
    p.add_argument("--seeds", type=int, default=suite.DEFAULT_SEEDS)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--plant", choices=suite.PLANTS, default=suite.PLANTS[0])
    args = p.parse_args(argv)
    import solvers

    with ResultsStore(args.db) as store:
        runs = suite.run_suite(solvers.available(), suite.SUITE, args.variants, args.seeds, store=store,
                               workers=args.workers, plant=args.plant)
        records, times = suite.suite_records(runs, store)
    print("\n".join(map(str, make_figures(suite.suite_rows(records, times), args.out))))


if __name__ == "__main__":
    main()
