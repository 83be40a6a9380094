"""Named vehicles: a scenario's ``vehicle = "commonroad:N"`` as the ego's length, width, lf and lr.

The parameters come from commonroad-vehicle-models (the commonroad extra), imported only when a
scenario names a vehicle. `scenarios.scenario.parse` fills the ego table from here;
`scenarios.commonroad` re-exports `vehicle_parameters` for the CommonRoad round trip.
"""
from __future__ import annotations

from .errors import ScenarioError


def vehicle_parameters(spec: str, source: str = "<dict>") -> dict:
    """{"length", "width", "lf", "lr"} (m) of the CommonRoad vehicle named "commonroad:N"
    (commonroad-vehicle-models: 1 Ford Escort, 2 BMW 320i, 3 VW Vanagon, 4 truck); lf, lr are
    its parameters a, b (centre of gravity to front and rear axle)."""
    import importlib

    prefix, _, number = spec.partition(":")
    if prefix != "commonroad" or number not in ("1", "2", "3", "4"):
        raise ScenarioError(f"scenario {source}: field vehicle = {spec!r} must be \"commonroad:N\" with N in 1..4")
    try:
        module = importlib.import_module(f"vehiclemodels.parameters_vehicle{number}")
    except ImportError:
        raise ScenarioError(f"scenario {source}: field vehicle = {spec!r} needs the commonroad extra: "
                            "pip install -e '.[commonroad]'") from None
    p = getattr(module, f"parameters_vehicle{number}")()
    return {"length": float(p.l), "width": float(p.w), "lf": float(p.a), "lr": float(p.b)}
