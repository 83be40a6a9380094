"""Table I's layout for every run a results store holds on one scenario: a variant's rows
beside Ipopt's, from a sweep file's store (e.g. ``sweeps/enks_iterative.toml``).

    python -m paper_figures.stored_table --db enks_iterative.db [--db more.db ...] [--scenario overtake] [--out DIR]

Rows group by H and planner configuration; the cost change is paired per seed with Ipopt's
run at the same H in the same store (none: no change column). Times are each row's first
seed's run, and the footer says whether it was timed alone. Writes table.md and table.tex
under --out when given, and prints the Markdown.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from paper_figures.table1 import latex, markdown, rows


def table(stores, scenario: str = "overtake") -> list[dict]:
    """The rows of every run the stores (one, or a list) hold on `scenario`."""
    stores = stores if isinstance(stores, (list, tuple)) else [stores]
    records = [r for store in stores for r in store.runs() if r["scenario"] == scenario]
    if not records:
        raise ValueError(f"stored_table: the store has no run on scenario {scenario!r}")
    first = {}
    for r in sorted(records, key=lambda r: r["seed"]):
        first.setdefault((r["horizon"], r["planner"]), r)
    out = rows(records, list(first.values()))
    return sorted(out, key=lambda row: (row["horizon"], row["method"] != "Optimization (Ipopt)", row["method"]))


def main(argv=None):
    from enkmp.store import ResultsStore

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", required=True, action="append", help="results store (again for more)")
    parser.add_argument("--scenario", default="overtake")
    parser.add_argument("--out", default=None, help="folder for table.md and table.tex")
    args = parser.parse_args(argv)
    for db in args.db:
        if not Path(db).is_file():
            parser.error(f"--db: no such file {db!r}")
    stores = [ResultsStore(db) for db in args.db]
    try:
        rows_ = table(stores, args.scenario)
    finally:
        for store in stores:
            store.close()
    text = markdown(rows_)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(text)
        (out / "table.tex").write_text(latex(rows_))
    print(text)


if __name__ == "__main__":
    main()
