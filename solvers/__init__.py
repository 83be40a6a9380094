"""Planners for NMPC problems, behind one contract (`solvers.base`) and one registry.

    planner = solvers.make("random_shooting", ensemble=200)
    planner.reset(seed=0)
    plan = planner.plan(problem)

`make` imports a planner's module only when it is asked for, so a heavy optional
dependency (CasADi, torch) is needed only by the planner that uses it.

Tuned defaults: `make` starts from the constructor's defaults overridden by the committed
file ``solvers/tuned/<name>.json`` (written by ``enkmp tune``) where there is one (or by a
variant's record ``<name>_<variant>.json`` when the options select that variant: `tuned`), so the
CLI, sweeps, asv and the figures all run every planner with its tuned settings. A planner
class constructed directly keeps its code defaults; its stable name then spells out
every option that differs from the tuned ones, so two configurations never share a name.
"""
from __future__ import annotations

import contextvars
import functools
import importlib
import inspect
import json
from pathlib import Path

from .base import Constraint, Model, Plan, Planner, Problem, depends_on_input, limit_rates, shift

__all__ = ["Constraint", "Model", "Plan", "Planner", "Problem", "shift", "depends_on_input", "limit_rates", "make", "available",
           "register", "planner_id", "stable_name", "options_of", "option_names", "takes", "stochastic", "key_options", "defaults", "code_defaults", "tuned"]

# name -> "module:Class". A planner that does not work yet is not listed here.
_REGISTRY: dict[str, str] = {
    "enks": "solvers.enks:EnKS",
    "ieks": "solvers.ieks:IEKS",
    "ipopt": "solvers.ipopt:Ipopt",
    "mppi": "solvers.mppi:MPPI",
    "particle": "solvers.particle:ParticlePlanner",
    "random_shooting": "solvers.random_shooting:RandomShooting",
    "sqp_rti": "solvers.sqp_rti:SQPRTI",
}


def register(name: str, target: str | type) -> None:
    """Add a planner under `name`: a class, or "module:Class" imported on first use."""
    _REGISTRY[name] = target


def available() -> list[str]:
    """Names `make` accepts."""
    return sorted(_REGISTRY)


def _resolve(name: str) -> type:
    if name not in _REGISTRY:
        raise ValueError(f"planner: unknown name {name!r}; available: {', '.join(available())}")
    target = _REGISTRY[name]
    if isinstance(target, str):
        module, cls = target.split(":")
        target = getattr(importlib.import_module(module), cls)
    return target


TUNED_DIR = Path(__file__).parent / "tuned"
# The horizon `make` builds a planner for, so that `stable_name` measures its options against
# that H's tuned set: one name per option set at each H (unset: the record's main set).
_NAMING_HORIZON: contextvars.ContextVar = contextvars.ContextVar("naming_horizon", default=None)


@functools.lru_cache(maxsize=None)
def _tuned_file(name: str) -> dict:
    path = TUNED_DIR / f"{name}.json"
    if not path.is_file():
        return {}
    return _read_record(path)


def _read_record(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
        options = dict(record["options"])
        fixed = dict(record.get("fixed_options", {}))
        by_horizon = {int(H): dict(o) for H, o in record.get("by_horizon", {}).items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"tuned settings {path}: not an `enkmp tune` record ({exc})") from None
    return {"options": options, "fixed": fixed, "by_horizon": by_horizon, "record": record}


@functools.lru_cache(maxsize=None)
def _variant_files(name: str) -> tuple:
    """The records ``solvers/tuned/<name>_<variant>.json`` of planner `name` that say which
    options they were tuned under (``fixed_options``), e.g. Algorithm 1's for enks."""
    found = []
    for path in sorted(TUNED_DIR.glob(f"{name}_*.json")):
        entry = _read_record(path)
        if entry["record"].get("planner") == name and entry["fixed"]:
            found.append(entry)
    return tuple(found)


def _record_for(name: str, options: dict | None) -> dict:
    """The tuned record (`_read_record`'s entry) that applies to a configuration setting
    `options`, or {}."""
    if name not in _REGISTRY:
        return {}
    effective = dict(_defaults(_resolve(name)), **(options or {}))
    for entry in (*_variant_files(name), _tuned_file(name)):
        if entry and all(k in effective and effective[k] == v for k, v in entry["fixed"].items()):
            return entry
    return {}


def tuned(name: str, options: dict | None = None, horizon: int | None = None) -> dict:
    """The tuned options of planner `name` for a configuration that sets `options`: those of
    the record whose ``fixed_options`` (the variant its search ran, e.g. ``passes=2``) the
    configuration has, its code defaults filled in: a variant record
    ``solvers/tuned/<name>_<variant>.json`` first, then ``solvers/tuned/<name>.json``; {} if
    none matches. So
    a variant runs with the settings tuned for it, never with another variant's (and a
    record stops applying if the code's default variant changes under it).

    A record tuned per horizon (``by_horizon``: the re-score chose different settings at
    different H, `enkmp.tune`) gives the settings of `horizon` where it has them, else its
    ``options`` (the choice over every horizon)."""
    entry = _record_for(name, options)
    if not entry:
        return {}
    if horizon is not None and int(horizon) in entry["by_horizon"]:
        return dict(entry["by_horizon"][int(horizon)])
    return dict(entry["options"])


def make(name: str, horizon: int | None = None, **options) -> Planner:
    """A new planner `name` configured by keyword `options` (the same names across
    planners), every other option at its tuned default (`defaults`) for `horizon` (the H it
    will plan over, where its record was tuned per horizon; None: the record's choice over
    every horizon)."""
    cls = _resolve(name)
    params = inspect.signature(cls).parameters
    for key in options:
        if key not in params:
            known = ", ".join(p for p in params if p != "self")
            raise ValueError(f"planner {name}: unknown option {key!r}; options are: {known}")
    token = _NAMING_HORIZON.set(horizon)
    try:
        return cls(**dict(tuned(name, options, horizon), **options))
    finally:
        _NAMING_HORIZON.reset(token)


def code_defaults(name: str) -> dict:
    """The constructor's own defaults of planner `name`, before tuning."""
    return _defaults(_resolve(name))


def defaults(name: str, horizon: int | None = None) -> dict:
    """The options `make(name, horizon)` runs with: the constructor's defaults, tuned ones
    applied (the default variant's; `options_of` for a variant's)."""
    return options_of(name, horizon=horizon)


def stochastic(name: str) -> bool:
    """Whether planner `name`'s plans depend on the seed of ``reset`` (its class says so with
    ``stochastic``; a class that does not say is taken as stochastic, so it is run over
    seeds). A deterministic planner (ipopt, sqp_rti, ieks) runs once for every seed."""
    return bool(getattr(_resolve(name), "stochastic", True))


def key_options(name: str, options: dict) -> dict:
    """`options` (every option, as `options_of` gives them) in the one spelling a results
    store keys on: the planner class's ``key_options`` where it has one (equal values spelled
    two ways made one; an option that cannot change the result, such as a log switch,
    dropped), else `options` unchanged."""
    canonical = getattr(_resolve(name), "key_options", None)
    return dict(options) if canonical is None else canonical(dict(options))


def option_names(name: str) -> list[str]:
    """The keyword options planner `name` takes (its constructor's parameters)."""
    return [k for k in inspect.signature(_resolve(name)).parameters if k != "self"]


def takes(name: str, option: str) -> bool:
    """Whether planner `name` takes `option`: e.g. ``takes("ipopt", "ensemble")`` is False.
    The one answer the CLI, sweeps, benchmarks and figures use, so a new planner needs no
    edits elsewhere."""
    return option in option_names(name)


def _defaults(cls: type) -> dict:
    """The keyword defaults of a planner class's constructor."""
    return {k: p.default for k, p in inspect.signature(cls).parameters.items() if p.default is not inspect.Parameter.empty}


def stable_name(base: str, cls: type, always: tuple[str, ...] = (), **values) -> str:
    """`planner_id` over the `always` keys of `values` and every other one that differs from
    the default of `cls`'s constructor (its tuned default, when `base` is its registry name,
    for the horizon `make` builds it for): defaults are read from the signature and the tuned
    file, never copied. So at one H, one option set has one name."""
    reference = _defaults(cls)
    if base in _REGISTRY and _resolve(base) is cls:
        # the tuned set of the H `make` builds for (a record tuned per horizon has one per H)
        reference.update(tuned(base, values, _NAMING_HORIZON.get()))
    shown = {k: v for k, v in values.items() if k in always or k not in reference or v != reference[k]}
    return planner_id(base, shown, always)


def planner_id(base: str, options: dict, always: tuple[str, ...] = ()) -> str:
    """A stable id such as ``enks[ensemble=200]``: `always` keys, then the others, sorted."""
    keys = [k for k in always if k in options] + sorted(k for k in options if k not in always)
    if not keys:
        return base
    return base + "[" + ",".join(f"{k}={options[k]}" for k in keys) + "]"


def options_of(name: str, horizon: int | None = None, **options) -> dict:
    """Every constructor option of planner `name` with the value it takes given `options`
    at `horizon` (the defaults filled in, tuned ones for that H): what a results store must
    key on, so that changing a default never reuses an old result."""
    return {**_defaults(_resolve(name)), **tuned(name, options, horizon), **options}
