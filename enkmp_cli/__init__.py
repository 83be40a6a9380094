"""The `enkmp` command line: the top layer, above the figures (`paper_figures`), the benchmarks
and the harness (`enkmp`), which it may all import and none of which imports it.

    enkmp run --planner enks --steps 100      # the console script: enkmp_cli:main
    python -m enkmp_cli run ...               # the same (python -m enkmp too)

`enkmp_cli.app`: the parser, `main` and the commands run, sweep, tune, compare, figures,
train-model; `enkmp_cli.suite`: `compare --suite`; `enkmp_cli.commonroad`: export-commonroad
and verify (the commonroad extra); `enkmp_cli.common`: what they share (UsageError, the
argument types, the writable-output check).
"""
from .app import build_parser, main

__all__ = ["build_parser", "main"]
