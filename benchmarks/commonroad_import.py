"""How long importing each shipped recorded CommonRoad file takes (issue 22: under 2 s).

Each file is loaded `--repeat` times in this process (after one untimed load of any file,
so that module imports are not counted: a fresh process first pays about 1 s to import
commonroad-io, torch and CasADi, whatever it loads); the median and the largest time are
printed per file, with the road the import built (the corridor's lanes and length) and the
load average before and after (a figure taken beside other work says so). Run:

    python -m benchmarks.commonroad_import [--repeat 3] [FILE ...]

With no FILE it times every file in scenarios/data/commonroad.
"""
from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import numpy as np

from enkmp.provenance import machine
from enkmp.threads import pin

SHIPPED = Path(__file__).resolve().parent.parent / "scenarios" / "data" / "commonroad"
TARGET_S = 2.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="CommonRoad XML files (default: the shipped ones)")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    pin(1)
    import scenarios
    from scenarios.commonroad import CommonRoadWarning

    files = [Path(f) for f in args.files] or sorted(SHIPPED.glob("*.xml"))
    warnings.simplefilter("ignore", CommonRoadWarning)
    load_before = os.getloadavg()[0]
    scenarios.load(str(files[0]))  # untimed: module imports and caches
    print(f"# {machine()}, 1 thread; load average {load_before:.2f} before")
    print(f"{'file':<28} {'median s':>9} {'max s':>7} {'road':>9} {'lanes':>5} {'length m':>9} {'obstacles':>9}")
    worst = 0.0
    for f in files:
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            sc = scenarios.load(str(f))
            times.append(time.perf_counter() - start)
        worst = max(worst, max(times))
        print(f"{f.stem:<28} {np.median(times):>9.3f} {max(times):>7.3f} {sc.config['commonroad']['road']:>9} "
              f"{sc.road.lanes:>5} {sc.road.length:>9.1f} {len(sc.vehicles):>9}")
    print(f"# slowest import {worst:.3f} s (target < {TARGET_S} s): {'met' if worst < TARGET_S else 'MISSED'}; "
          f"load average {os.getloadavg()[0]:.2f} after")
    return 0 if worst < TARGET_S else 1  # a missed target fails the command (CI, scripts)


if __name__ == "__main__":
    raise SystemExit(main())
