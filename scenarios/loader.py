"""Getting a scenario: `load` by built-in name, TOML file or CommonRoad file, and `variants`,
the seeded draws from a scenario family.

This module sits above `scenarios.scenario` (the schema, TOML files, `Scenario`) and
`scenarios.commonroad` (CommonRoad files, which build on `scenario`): it is the one place that
chooses between them, so neither of the two imports the other's loader.
"""
from __future__ import annotations

import copy
import zlib

import numpy as np

from .errors import ScenarioError
from .scenario import Scenario, get_path, parse, read_toml, set_path

SPLITS = {"eval": 0, "tune": 1000}  # variant i of a split draws from its own generator, seeded [SPLITS[split] + i, seed]
MAX_VARIANTS = 1000  # so the eval seeds 0.. and the tune seeds 1000.. never overlap


def load(name_or_path) -> Scenario:
    """A built-in scenario by name (`scenarios.scenario.BUILTIN`), a TOML file or a CommonRoad .xml file
    (`scenarios.commonroad`); bad fields raise `ScenarioError`."""
    if str(name_or_path).lower().endswith(".xml"):
        from .commonroad import load_commonroad
        return load_commonroad(name_or_path)
    raw, source = read_toml(name_or_path)
    return Scenario(parse(raw, source), source)


def variants(base, count: int, seed: int = 0, split: str = "eval", ranges: dict | None = None,
             where: str = "family") -> list[tuple[str, dict, str]]:
    """`count` scenarios drawn from the randomized family of `base` (a `Scenario` or a
    built-in name / path): each field named in `ranges` (default: the file's
    ``[family].ranges``, dotted paths such as "obstacles.0.s" = [low, high]) uniform in its
    range (integers uniform over low..high), every draw validated again like a file.

    The split between tuning and evaluation is explicit: variant i of `split` draws from
    its own generator, ``numpy.random.default_rng([SPLITS[split] + i, seed, crc32(name)])``, i.e. eval
    variants use variant seeds 0..999 and tune variants 1000..1999, so the two never share
    a stream, whatever `count` and `seed` are. Returns [(name, config, source)], the name
    "<base>~<split>.<seed>.<i>".
    """
    if split not in SPLITS:
        raise ValueError(f"variants: split must be one of {', '.join(map(repr, SPLITS))}, got {split!r}")
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_VARIANTS:
        raise ValueError(f"variants: count must be an integer in [1, {MAX_VARIANTS}], got {count!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"variants: seed must be an integer >= 0, got {seed!r}")
    if not isinstance(base, Scenario):
        base = load(base)
    ranges = base.config["family"]["ranges"] if ranges is None else ranges
    out = []
    for i in range(count):
        rng = np.random.default_rng([SPLITS[split] + i, seed, zlib.crc32(base.name.encode())])
        config = copy.deepcopy(base.config)
        for path in sorted(ranges):
            low, high = ranges[path]
            try:
                old = get_path(config, path)
            except KeyError:
                raise ScenarioError(f"scenario {base.source}: field {where}.ranges: {path!r} names no scenario field") from None
            integer = isinstance(old, int) and not isinstance(old, bool)
            set_path(config, path, int(rng.integers(int(low), int(high) + 1)) if integer else float(rng.uniform(low, high)))
        name = f"{base.name}~{split}.{seed}.{i}"
        config["name"] = name
        out.append((name, parse(config, f"{base.source} ({where} {split} #{i})"), base.source))
    return out

