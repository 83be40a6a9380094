"""Scenarios: a road, an ego vehicle, obstacle vehicles and the NMPC settings, read from TOML.

`SCHEMA` says every field, `parse` checks a mapping against it (a bad field raises
`ScenarioError` naming it) and `read_toml` reads a built-in name (`scenarios/data/<name>.toml`)
or a TOML file. A `Scenario` builds one `solvers.Problem` per step. Loading by name or path,
CommonRoad files included, and drawing a family's variants are `scenarios.loader`'s (`load`,
`variants`), which sits above this module and `scenarios.commonroad`.
"""
from __future__ import annotations

import copy
import math
import re
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from solvers import Problem

from .bicycle import BicycleModel
from .constraints import CollisionConstraint, LateralAccelerationConstraint, RoadBoundaryConstraint, superellipse_axes
from .errors import ScenarioError
from .geometry import rectangle_gap
from .nn_model import NNModel, weights_path
from .road import Road
from .traffic import BEHAVIOURS, IDM_DEFAULTS, LANE_CHANGES, MOBIL_DEFAULTS, PREDICTIONS, Traffic, Vehicle
from .vehicle_catalog import vehicle_parameters

BUILTIN = ("overtake", "s_bend", "oncoming", "cut_in", "parked", "merge", "overtake_rear")
REQUIRED = object()  # a field without a default: a scenario must say it

def _num(lo=-math.inf, hi=math.inf, lo_open=False, integer=False):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            return "must be an integer" if integer else "must be a number"
        if not math.isfinite(v):
            return "must be finite"
        if (v <= lo if lo_open else v < lo) or v > hi:
            left = "(" if lo_open else "["
            return f"must be in {left}{lo}, {hi}]"
        return None
    return check


def _vec(n, lo=-math.inf, hi=math.inf):
    item = _num(lo, hi)

    def check(v):
        if not isinstance(v, list) or len(v) != n:
            return f"must be a list of {n} numbers"
        for i, x in enumerate(v):
            err = item(x)
            if err:
                return f"entry {i} {err}"
        return None
    return check


def _choice(*options):
    def check(v):
        return None if v in options else f"must be one of {', '.join(map(repr, options))}"
    return check


def _optional(check):
    def optional(v):
        return None if v is None else check(v)
    return optional


def _text(v):
    return None if isinstance(v, str) else "must be a string"


def _segments(v):
    if not isinstance(v, list) or not v:
        return "must be a non-empty list of [length_m, radius_m] pairs"
    for i, seg in enumerate(v):
        if not isinstance(seg, list) or len(seg) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in seg):
            return f"entry {i} must be [length_m, radius_m]"
        length, radius = seg
        if not (math.isfinite(length) and length > 0):
            return f"entry {i}: length {length} must be > 0"
        if not math.isfinite(radius) or (radius != 0 and abs(radius) < 10):
            return f"entry {i}: radius {radius} must be 0 (straight) or at least 10 m in magnitude"
    return None


def _ranges(v):
    if not isinstance(v, dict):
        return 'must be a table of "dotted.field.path" = [low, high]'
    for path, pair in v.items():
        if (not isinstance(pair, list) or len(pair) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pair)
                or pair[0] > pair[1]):
            return f"entry {path!r} must be [low, high] with low <= high"
    return None


REACH_SLACK = 5.0  # m: added to the ego's reach when obstacles out of reach drop out (`Scenario.within_reach`)
BOUND_REACH = 2.0  # m beyond half the ego's length: how far past the ego's span a corridor's edge binds a step

# table -> field -> (default, check); a check returns an error text, or None when the value is fine.
SCHEMA = {
    "": {
        "name": (REQUIRED, _text),
        "description": ("", _text),
        "dt": (0.1, _num(0, 1, lo_open=True)),
        "steps": (500, _num(1, 1_000_000, integer=True)),
        "horizon": (40, _num(1, 1000, integer=True)),
        # the simulated car: the kinematic bicycle, or commonroad-vehicle-models' single-track
        # model with tyres behind a rate-limited steering actuator (scenarios.single_track;
        # needs vehicle = "commonroad:N", whose parameter set it uses)
        "plant": ("bicycle", _choice("bicycle", "single_track")),
        "model": ("nn", _text),
        "vehicle": ("", _text),  # "commonroad:N": the ego's length, width, lf, lr from commonroad-vehicle-models
        "prediction": ("exact", _choice(*PREDICTIONS)),
    },
    "road": {
        "lane_width": (3.7, _num(1.5, 10)),
        "lanes": (2, _num(1, 8, integer=True)),
        "start": ([0.0, 0.0], _vec(2)),
        "heading": (0.0, _num(-2 * math.pi, 2 * math.pi)),
        "segments": (REQUIRED, _segments),
    },
    "ego": {
        "length": (4.5, _num(0.5, 30, lo_open=True)),
        "width": (1.8, _num(0.3, 5, lo_open=True)),
        "lf": (1.35, _num(0.1, 10)),
        "lr": (1.35, _num(0.1, 10)),
        "s": (0.0, _num(0)),
        "lane": (0, _num(0, integer=True)),
        "speed": (12.0, _num(0, 60)),
        "reference_speed": (14.0, _num(0, 60)),
    },
    "obstacles": {
        "s": (0.0, _num(0)),
        "lane": (0, _num(0, integer=True)),
        "speed": (8.0, _num(0, 60)),
        "length": (4.5, _num(0.5, 30, lo_open=True)),
        "width": (1.8, _num(0.3, 5, lo_open=True)),
        "behaviour": ("lane_keep", _choice(*BEHAVIOURS)),
        "target_lane": (0, _num(0, integer=True)),
        "start_time": (0.0, _num(0)),
        "duration": (3.5, _num(0.5, 30)),
        "offset": (0.0, _num(-5, 5)),
        # the IDM's parameters (behaviour = "idm" only; scenarios.traffic, docs/scenarios.md)
        "desired_speed": (None, _optional(_num(0, 60, lo_open=True))),  # v0; absent: the vehicle's speed
        "time_headway": (IDM_DEFAULTS["time_headway"], _num(0, 10)),
        "min_gap": (IDM_DEFAULTS["min_gap"], _num(0, 50)),
        "max_accel": (IDM_DEFAULTS["max_accel"], _num(0, 10, lo_open=True)),
        "comfort_decel": (IDM_DEFAULTS["comfort_decel"], _num(0, 20, lo_open=True)),
        "accel_exponent": (IDM_DEFAULTS["accel_exponent"], _num(0, 20, lo_open=True)),
        "max_decel": (IDM_DEFAULTS["max_decel"], _num(0, 20, lo_open=True)),
        # lane changes of an idm vehicle by MOBIL ("mobil"; behaviour = "idm" only; scenarios.traffic)
        "lane_changes": ("none", _choice(*LANE_CHANGES)),
        "politeness": (MOBIL_DEFAULTS["politeness"], _num(0, 2)),
        "change_threshold": (MOBIL_DEFAULTS["change_threshold"], _num(0, 10)),
        "safe_decel": (MOBIL_DEFAULTS["safe_decel"], _num(0, 20, lo_open=True)),
        "change_duration": (MOBIL_DEFAULTS["change_duration"], _num(0.5, 30)),
    },
    "weights": {
        "state": ([1.0, 1.0, 5.0, 1.0], _vec(4, 0)),
        "input": ([1.0, 20.0], _vec(2, 0)),
    },
    "bounds": {
        "u_min": ([-5.0, -0.5], _vec(2)),
        "u_max": ([3.0, 0.5], _vec(2)),
    },
    "safety": {
        "d_min": (1.0, _num(0, 20)),
    },
    # comfort and actuator limits every planner is held to (absent: none); docs/scenarios.md
    "comfort": {
        "lat_accel_max": (None, _optional(_num(0, 30, lo_open=True))),  # |v psi'| (m/s^2) of the kinematic bicycle with the ego's lf, lr
        "steer_rate_max": (None, _optional(_num(0, 10, lo_open=True))),  # |delta'| (rad/s): |delta_t - delta_{t-1}| <= it dt
        "jerk_max": (None, _optional(_num(0, 100, lo_open=True))),  # |a'| (m/s^3): |a_t - a_{t-1}| <= it dt
    },
    "lane_change": {
        "home_lane": (0, _num(0, integer=True)),
        "passing_lane": (1, _num(0, integer=True)),
        "ahead": (40.0, _num(0, 1000)),
        "behind": (12.0, _num(0, 1000)),
        "follow_headway": (1.5, _num(0, 10)),
        "oncoming_clearance": (20.0, _num(0, 1000)),
    },
    "disturbance": {
        "process_noise_std": ([0.0, 0.0, 0.0, 0.0], _vec(4, 0, 10)),
        "wheelbase_factor": (1.0, _num(0.5, 2)),
        "tyre_limit": (0.0, _num(0, 50)),
    },
    "family": {
        "ranges": ({}, _ranges),
    },
}


def _fill(table: dict, schema: dict, where: str, source: str) -> dict:
    out = {}
    for key in table:
        if key not in schema:
            raise ScenarioError(f"scenario {source}: field {where}{key} is unknown; known fields here: {', '.join(schema)}")
    for key, (default, check) in schema.items():
        if default is REQUIRED and key not in table:
            out[key] = REQUIRED  # reported by `parse` once every given value has been checked
            continue
        value = table.get(key, copy.deepcopy(default))
        if isinstance(value, int) and not isinstance(value, bool) and (default is None or isinstance(default, float)):
            value = float(value)
        err = check(value)
        if err:
            raise ScenarioError(f"scenario {source}: field {where}{key} = {value!r} {err}")
        out[key] = value
    return out


def parse(raw: dict, source: str = "<dict>") -> dict:
    """Validate a scenario mapping (as read from TOML) and fill in defaults."""
    tables = [k for k in SCHEMA if k]
    top = {k: v for k, v in raw.items() if k not in tables}
    cfg = _fill(top, SCHEMA[""], "", source)
    for name in tables:
        if name == "obstacles":
            continue
        value = raw.get(name, {})
        if not isinstance(value, dict):
            raise ScenarioError(f"scenario {source}: field {name} must be a table")
        cfg[name] = _fill(value, SCHEMA[name], f"{name}.", source)
    obstacles = raw.get("obstacles", [])
    if not isinstance(obstacles, list) or not all(isinstance(o, dict) for o in obstacles):
        raise ScenarioError(f"scenario {source}: field obstacles must be an array of tables ([[obstacles]])")
    cfg["obstacles"] = [_fill(o, SCHEMA["obstacles"], f"obstacles[{i}].", source) for i, o in enumerate(obstacles)]
    if cfg["vehicle"]:  # the named car's dimensions replace the ego table's
        cfg["ego"].update(vehicle_parameters(cfg["vehicle"], source))
    for table, fields in [("", cfg)] + [(f"{name}.", cfg[name]) for name in tables if name != "obstacles"]:
        for key, value in fields.items():
            if value is REQUIRED:
                raise ScenarioError(f"scenario {source}: field {table}{key} is required (a scenario must name itself "
                                    "and its road)")
    only = {"target_lane": "lane_change", "start_time": "lane_change", "duration": "lane_change", "offset": "parked",
            **{key: "idm" for key in ("desired_speed", *IDM_DEFAULTS, "lane_changes", *MOBIL_DEFAULTS)}}
    for i, (o, given) in enumerate(zip(cfg["obstacles"], obstacles)):
        for key, behaviour in only.items():  # a field the behaviour ignores would mislead: refuse it
            if key in given and o["behaviour"] != behaviour and given[key] != SCHEMA["obstacles"][key][0]:
                raise ScenarioError(f"scenario {source}: field obstacles[{i}].{key} = {given[key]!r} is only for "
                                    f"behaviour = {behaviour!r} (this one is {o['behaviour']!r})")
        if o["behaviour"] == "parked":
            if given.get("speed", 0) != 0:
                raise ScenarioError(f"scenario {source}: field obstacles[{i}].speed = {given['speed']!r} must be 0 "
                                    "(or absent) for a parked vehicle")
            o["speed"] = 0.0
    _cross_checks(cfg, source)
    return cfg


def _cross_checks(cfg: dict, source: str) -> None:
    def fail(field, value, why):
        raise ScenarioError(f"scenario {source}: field {field} = {value!r} {why}")

    if cfg["plant"] == "single_track":
        if not cfg["vehicle"]:
            fail("plant", "single_track", "needs vehicle = \"commonroad:N\" (the parameter set it simulates, e.g. 2, "
                                          "the BMW 320i)")
        d = cfg["disturbance"]
        if d["wheelbase_factor"] != 1.0 or d["tyre_limit"] > 0:  # the kinematic plant's stand-ins for what this one models
            fail("disturbance.wheelbase_factor" if d["wheelbase_factor"] != 1.0 else "disturbance.tyre_limit",
                 d["wheelbase_factor"] if d["wheelbase_factor"] != 1.0 else d["tyre_limit"],
                 "is for plant = \"bicycle\": the single-track plant has its own geometry and tyres")
    lanes = cfg["road"]["lanes"]
    for field, value in [("ego.lane", cfg["ego"]["lane"]), ("lane_change.home_lane", cfg["lane_change"]["home_lane"]),
                         ("lane_change.passing_lane", cfg["lane_change"]["passing_lane"])] + [
            (f"obstacles[{i}].lane", o["lane"]) for i, o in enumerate(cfg["obstacles"])] + [
            (f"obstacles[{i}].target_lane", o["target_lane"]) for i, o in enumerate(cfg["obstacles"])]:
        if value >= lanes:
            fail(field, value, f"must be below road.lanes = {lanes}")
    idm = [i for i, o in enumerate(cfg["obstacles"]) if o["behaviour"] == "idm"]
    if idm and cfg["prediction"] == "exact":
        fail("prediction", "exact", f"cannot be used with obstacles[{idm[0]}].behaviour = 'idm': an idm vehicle reacts "
             "to the ego, so its future is not known to the planner; use 'constant_velocity' or "
             "'lane_constant_velocity' (which predict from its realized state)")
    for i in idm:
        o = cfg["obstacles"][i]
        if o["desired_speed"] is None and o["speed"] <= 0:
            fail(f"obstacles[{i}].speed", o["speed"], "must be > 0 for an idm vehicle without a desired_speed "
                 "(its desired speed v0 is its speed then)")
    half_lane = cfg["road"]["lane_width"] / 2
    for i, o in enumerate(cfg["obstacles"]):
        if o["behaviour"] == "lane_change" and o["target_lane"] == o["lane"]:
            fail(f"obstacles[{i}].target_lane", o["target_lane"], f"must differ from obstacles[{i}].lane for a lane change")
        if abs(o["offset"]) > half_lane:
            fail(f"obstacles[{i}].offset", o["offset"], f"must keep the vehicle's centre in its lane: |offset| <= {half_lane:g} m")
    for path in cfg["family"]["ranges"]:
        try:
            value = get_path(cfg, path)
        except KeyError:
            fail("family.ranges", path, "names no scenario field")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("family.ranges", path, f"names a field that is not a number ({value!r})")
    if cfg["ego"]["width"] >= cfg["road"]["lane_width"]:
        fail("ego.width", cfg["ego"]["width"], f"must be narrower than road.lane_width = {cfg['road']['lane_width']}")
    u_min, u_max = cfg["bounds"]["u_min"], cfg["bounds"]["u_max"]
    for i in range(2):
        if u_min[i] > u_max[i]:
            fail(f"bounds.u_min[{i}]", u_min[i], f"must not exceed bounds.u_max[{i}] = {u_max[i]}")
    if u_min[0] >= 0:
        fail("bounds.u_min[0]", u_min[0], "must be negative: the vehicle has to be able to brake")
    if u_min[1] > 0 or u_max[1] < 0:
        # the episode starts with the wheel straight (Scenario.u_initial), which its first steps' rate rows link to
        fail("bounds.u_min[1]" if u_min[1] > 0 else "bounds.u_max[1]", u_min[1] if u_min[1] > 0 else u_max[1],
             "must let the steering be 0 (the wheel straight, as every episode starts)")
    if u_max[0] < 0:
        fail("bounds.u_max[0]", u_max[0], "must be at least 0: the episode starts with no acceleration")
    road_length = sum(seg[0] for seg in cfg["road"]["segments"])
    need = cfg["ego"]["s"] + cfg["ego"]["reference_speed"] * cfg["dt"] * (cfg["steps"] + cfg["horizon"])
    if road_length < need:
        fail("road.segments", f"{road_length:g} m long", f"must be at least {need:g} m: ego.s + reference_speed * dt * (steps + horizon)")


def is_random(config: dict) -> bool:
    """Whether a validated scenario config draws random numbers in its episodes (plant
    process noise, seeded by the run's seed through `Scenario.reset`): then a deterministic
    planner's runs differ between seeds too, and a comparison pairs runs of equal seeds."""
    noise = config.get("disturbance", {}).get("process_noise_std", [0.0])
    return any(float(v) > 0 for v in noise)


def get_path(config: dict, path: str):
    """The value at a dotted path ("obstacles.0.s", "road.segments.1.1"); KeyError if none."""
    node = config
    try:
        for part in path.split("."):
            node = node[int(part)] if isinstance(node, list) else node[part]
    except (KeyError, IndexError, ValueError, TypeError):
        raise KeyError(path) from None
    return node


def set_path(config: dict, path: str, value) -> None:
    parts = path.rsplit(".", 1)
    parent = get_path(config, parts[0]) if len(parts) == 2 else config
    last = parts[-1]
    if isinstance(parent, list):
        parent[int(last)] = value
    else:
        parent[last] = value


def read_toml(name_or_path) -> tuple[dict, str]:
    """The raw mapping and the source path of a built-in scenario (`BUILTIN`) or a TOML file."""
    if isinstance(name_or_path, str) and name_or_path in BUILTIN:
        path = Path(str(resources.files("scenarios") / "data" / f"{name_or_path}.toml"))
    else:
        path = Path(name_or_path)
        if not path.is_file():
            builtin = ", ".join(BUILTIN)
            raise ScenarioError(f"scenario {name_or_path}: no such built-in scenario ({builtin}) or file")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh), str(path)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"scenario {path}: not valid TOML ({exc})") from None


def _planning_model(cfg: dict, source: str, plant: BicycleModel):
    spec = cfg["model"]
    if spec == "bicycle":
        return plant
    try:
        model = NNModel.load(weights_path(spec, source))
    except (FileNotFoundError, OSError, KeyError, ValueError) as exc:
        raise ScenarioError(f"scenario {source}: field model = {spec!r}: cannot load NN weights ({exc})") from None
    # a state longer than [px, py, psi, v] is the single-track plant's (its wheel angle, yaw
    # rate and slip angle, scenarios.single_track.MODEL_ORDER): only that plant has them
    if model.nx not in (4, 7):
        raise ScenarioError(f"scenario {source}: field model = {spec!r}: a network of {model.nx} states; the scenarios "
                            "take 4 ([px, py, psi, v]) or 7 (the single-track plant's)")
    if model.nx == 7 and cfg["plant"] != "single_track":
        raise ScenarioError(f"scenario {source}: field model = {spec!r} has the single-track plant's state (7 entries: "
                            f"wheel angle, yaw rate, slip); plant = {cfg['plant']!r} has no such state: use "
                            "plant = \"single_track\"")
    trained_on = re.search(r"parameter set (\d+)", str(model.meta.get("meta_plant", "")))
    if model.nx == 7 and trained_on and cfg["vehicle"] != f"commonroad:{trained_on[1]}":
        raise ScenarioError(f"scenario {source}: field vehicle = {cfg['vehicle']!r}: model = {spec!r} was trained on "
                            f"commonroad-vehicle-models parameter set {trained_on[1]}; use vehicle = "
                            f"\"commonroad:{trained_on[1]}\" or a network trained on this vehicle (enkmp train-model --vehicle)")
    if abs(model.dt - cfg["dt"]) > 1e-12:
        raise ScenarioError(f"scenario {source}: field dt = {cfg['dt']} differs from the NN model's dt = {model.dt}")
    checks = [("bounds.u_min[0]", cfg["bounds"]["u_min"][0], "a"), ("bounds.u_max[0]", cfg["bounds"]["u_max"][0], "a"),
              ("bounds.u_min[1]", cfg["bounds"]["u_min"][1], "delta"), ("bounds.u_max[1]", cfg["bounds"]["u_max"][1], "delta"),
              ("ego.reference_speed", cfg["ego"]["reference_speed"], "v"), ("ego.speed", cfg["ego"]["speed"], "v")]
    for field, value, key in checks:
        lo, hi = model.ranges[key]
        if not lo <= value <= hi:
            raise ScenarioError(f"scenario {source}: field {field} = {value} is outside the NN model's training range "
                                f"[{lo}, {hi}] for {key}; use model = \"bicycle\" or retrain (enkmp train-model)")
    return model


class Scenario:
    """What to plan: builds the NMPC `Problem` at every step and simulates the plant.

    x0:         (nx,) initial ego state [px, py, psi, v] (nx = 4), or with the single-track
                network (`model = "nn_single_track"`, nx = 7) [px, py, psi, v, delta, psi',
                beta], the plant's wheel angle, yaw rate and slip angle after them (at rest).
    steps:      episode length; dt the sampling period (s); horizon the default H.
    source:     path of the TOML file it was read from.
    model:      the planner's prediction model (the NN model unless the file says otherwise).
    plant:      the simulated vehicle: the kinematic bicycle, lf and lr scaled by
                ``disturbance.wheelbase_factor``, or with ``plant = "single_track"`` the
                dynamic single-track model (`scenarios.single_track.SingleTrackPlant`).
    traffic:    the other vehicles (`scenarios.traffic.Traffic`): their true motion (closed
                forms in time, and the realized states of idm vehicles in the current run).
    prediction: what the planner is told about it ("exact", "constant_velocity" or
                "lane_constant_velocity"; `scenarios.traffic`).
    config:     the validated fields, defaults filled in (what makes two scenarios equal).
    vehicle_lengths, vehicle_widths: (M,) the obstacle vehicles' footprints (m).

    ``reset(seed)`` starts an episode: it seeds the plant's process noise
    (``disturbance.process_noise_std``) and returns the traffic to the file's initial state; a
    closed loop calls it before the first step, so that a run is a function of its seed also
    when one Scenario object serves many runs. ``advance(k, x)`` moves the traffic from step k
    to k + 1 with the ego at x (its state at step k); only idm vehicles (`reactive`) need it,
    scripted ones are closed forms in time.
    """

    def __init__(self, config: dict, source: str = "<dict>", road: Road | None = None):
        self.config = config
        self.source = source
        self.name = config["name"]
        self.dt, self.steps, self.horizon = config["dt"], config["steps"], config["horizon"]
        r, e, d = config["road"], config["ego"], config["disturbance"]
        # road: a road built elsewhere on the same centre line (a CommonRoad file's corridor)
        self.road = road if road is not None else Road(tuple(tuple(s) for s in r["segments"]), r["lane_width"],
                                                       r["lanes"], tuple(r["start"]), r["heading"])
        self.model = _planning_model(config, source, BicycleModel(lf=e["lf"], lr=e["lr"], dt=self.dt))
        # the state every planner, the closed loop and the plant share: [px, py, psi, v], and
        # for the single-track network the plant's wheel angle, yaw rate and slip after them
        self.nx = int(self.model.nx)
        if config["plant"] == "single_track":
            from .single_track import SingleTrackPlant

            self.plant = SingleTrackPlant(vehicle=int(config["vehicle"].partition(":")[2]), dt=self.dt,
                                          full=self.nx == 7)
        else:
            self.plant = BicycleModel(lf=e["lf"] * d["wheelbase_factor"], lr=e["lr"] * d["wheelbase_factor"], dt=self.dt)
        self.noise_std = np.array(d["process_noise_std"], dtype=float)
        self.tyre_limit = d["tyre_limit"]
        self.prediction = config["prediction"]
        if self.prediction == "lane_constant_velocity" and config.get("commonroad"):
            # A CommonRoad file's obstacles follow recorded tracks that may leave the route the
            # road was fitted to (other lanelets, or far away before and after their track):
            # moving them along this road's lanes would put them where they are not.
            raise ScenarioError(f"scenario {source}: field prediction = 'lane_constant_velocity' needs vehicles that "
                                "drive along the road's lanes, which a CommonRoad file's obstacles need not; "
                                "use 'exact' or 'constant_velocity'")
        self.ego_length, self.ego_width = e["length"], e["width"]
        self._axles = (e["lf"], e["lr"])  # the nominal geometry the lateral-acceleration limit reads
        self.reference_speed = e["reference_speed"]
        self.vehicles = tuple(Vehicle(**o) for o in config["obstacles"])
        self.traffic = Traffic(self.vehicles, self.road, self.dt)
        w = config["weights"]
        # the reference weighs the pose and the speed; a longer state's extra entries are not measured
        self.state_weight = np.diag(np.concatenate([w["state"], np.zeros(self.nx - 4)]))
        self.input_weight = np.diag(w["input"])
        self.u_min, self.u_max = np.array(config["bounds"]["u_min"]), np.array(config["bounds"]["u_max"])
        self.d_min = config["safety"]["d_min"]
        comfort = config.get("comfort") or {}
        self.lat_accel_max = comfort.get("lat_accel_max")
        rates = [comfort.get("jerk_max"), comfort.get("steer_rate_max")]
        # per step, for Problem.du_max: None when both rates are free
        self.du_max = None if rates == [None, None] else np.array([np.inf if r is None else r * self.dt for r in rates])
        # the control in force before step 0: no acceleration, the wheel straight
        self.u_initial = np.zeros(2)
        self.lane_change = config["lane_change"]
        p, th = self.road.point(e["s"], self.road.lane_offset(e["lane"], e["s"]))
        self.x0 = self.at_rest([p[0], p[1], th, e["speed"]])
        self.x0.setflags(write=False)
        self._axes = np.array([superellipse_axes((self.ego_length + v.length) / 2, (self.ego_width + v.width) / 2, self.d_min)
                               for v in self.vehicles]).reshape(-1, 2)
        self.vehicle_lengths = np.array([v.length for v in self.vehicles], dtype=float)
        self.vehicle_widths = np.array([v.width for v in self.vehicles], dtype=float)
        # the largest |e| of the ego's centre on a road of equal lanes (a corridor's varies: bounds)
        self.e_max = None if self.road.corridor is not None else self.road.half_width - self.ego_width / 2
        self.reset(0)

    def __repr__(self):
        return f"Scenario({self.name!r}, source={self.source!r})"

    def at_rest(self, pose_speed) -> np.ndarray:
        """The scenario's state (nx,) of a pose and speed [px, py, psi, v]: a longer state's
        extra entries (the single-track network's wheel angle, yaw rate, slip) at rest."""
        return np.concatenate([np.asarray(pose_speed, dtype=float), np.zeros(self.nx - 4)])

    def reset(self, seed: int) -> None:
        """A new episode: the plant's process noise restarts from `seed` and the traffic from
        the file's initial state (step 0)."""
        self._rng = np.random.default_rng(seed)
        self.traffic.reset()
        if hasattr(self.plant, "reset"):  # the single-track plant's hidden states: at rest
            self.plant.reset()

    @property
    def reactive(self) -> bool:
        """Whether some obstacle vehicle reacts to the ego (behaviour "idm"): then its states
        exist only for the steps a run has driven (`advance`), and whatever reads them after a
        run reads the run's record (`enkmp.closed_loop.Episode.obstacles`)."""
        return bool(getattr(self.traffic, "reactive", False))

    def advance(self, k: int, x) -> None:
        """The traffic moves from step k to k + 1, the idm vehicles reacting to the ego at x
        (4,), its state at step k (every vehicle steps from the same instant). A no-op for
        scripted traffic."""
        self.traffic.advance(k, x, self.ego_length, self.ego_width)

    def replay_traffic(self, states) -> None:
        """Bring the traffic to where a run left it: reset, then advance through the ego's
        recorded states x_0..x_{T-1} of states (T+1, 4), so that the traffic is at step T with
        steps 0..T known (the same numbers the run saw: the traffic is deterministic)."""
        self.traffic.reset()
        for k, x in enumerate(np.asarray(states, dtype=float)[:-1]):
            self.advance(k, x)

    # --- traffic --------------------------------------------------------------------------
    def obstacle_arc(self, k) -> np.ndarray:
        """(..., M) true arc length of every obstacle vehicle at step k (scalar or array)."""
        return self.traffic.road_coordinates(k)[0]

    def obstacles_at(self, k) -> np.ndarray:
        """(..., M, 4) true obstacle vehicle states [px, py, psi, v] at step k (scalar or array;
        with idm vehicles only the whole steps this run has reached, `advance`)."""
        return self.traffic.states(k)

    def predicted_obstacles(self, k: int, horizon: int) -> np.ndarray:
        """(H+1, M, 4) what the planner is told about steps k..k+H (`prediction`)."""
        return self.traffic.predicted_states(k, np.arange(horizon + 1), self.prediction)

    def _predicted_road(self, k: int, H: int):
        """The prediction in road coordinates: s, n (H+1, M) and the along-road speed now (M,)."""
        t = np.arange(H + 1)
        if self.prediction == "exact":
            s, n, ds, _ = self.traffic.road_coordinates(k + t)
            return s, n, ds[0]
        if self.prediction == "lane_constant_velocity":
            return self.traffic.lane_prediction(k, t)  # road coordinates already: no projection
        states = self.predicted_obstacles(k, H)
        s, n = self.road.project(states[..., :2])
        _, th, _ = self.road.frame(s[0])
        return s, n, states[0, :, 3] * np.cos(states[0, :, 2] - th)

    def occupies(self, n, lane, s=None) -> np.ndarray:
        """Whether vehicles at lateral offsets n (..., M) reach into `lane` at all (at arc
        lengths s (..., M), which a corridor road's moving lanes need)."""
        return np.abs(n - self.road.lane_offset(lane, s)) < (self.road.lane_width + self.vehicle_widths) / 2

    # --- the NMPC instance ----------------------------------------------------------------
    def reference_at(self, k: int, x: np.ndarray, horizon: int | None = None) -> np.ndarray:
        """(H+1, nx) reference states from a simple stand-in for the paper's "higher
        decision-making module", working on the predicted traffic (what the planner knows):

        - waypoints from the ego's own arc length onwards at the reference speed, in the home
          lane, or in the passing lane wherever a vehicle reaching into the home lane is
          predicted within [-behind, +ahead] m of the waypoint (the paper's overtake);
        - the pass is accepted only when the passing lane is free for it: no same-direction
          vehicle in the passing lane within [-behind, +ahead] of a passing waypoint, and every
          oncoming vehicle still at least ``oncoming_clearance`` m ahead of the ego when the
          pass completes (the ego's waypoint ``behind`` m past the slow vehicle, at constant
          speeds). A pass already under way (the ego nearer the passing lane) goes on;
        - otherwise the ego follows: home lane, waypoints no closer to the slowest-to-pass
          vehicle ahead than (lengths / 2 + d_min + follow_headway * its speed), at its speed.
        """
        H = self.horizon if horizon is None else horizon
        s_ego, n_ego = self.road.project(np.asarray(x[:2], dtype=float))
        t = np.arange(H + 1)
        speed = self.reference_speed_at(k, s_ego, float(x[3]), H)
        s_ref = s_ego + speed * self.dt * t
        v_ref = np.full(H + 1, speed)
        lc = self.lane_change
        home, passing = lc["home_lane"], lc["passing_lane"]
        lane = np.full(H + 1, home)
        if self.vehicles:
            s, n, ds = self._predicted_road(k, H)
            forward = ds >= 0
            rel = s - s_ref[:, None]  # (H+1, M)
            window = (rel <= lc["ahead"]) & (rel >= -lc["behind"])
            blockers = self.occupies(n, home, s) & forward & window  # (H+1, M)
            near = blockers.any(axis=1)
            if near.any() and not self._pass_is_free(s_ego, n_ego, s, n, ds, near, window, blockers, speed):
                lead = self._lead(s_ego, s, blockers)
                if lead is not None:
                    gap = (self.ego_length + self.vehicle_lengths[lead]) / 2 + self.d_min + lc["follow_headway"] * max(ds[lead], 0.0)
                    follow = s[:, lead] - gap
                    v_ref = np.where(follow < s_ref, max(ds[lead], 0.0), v_ref)
                    s_ref = np.minimum(s_ref, follow)
                near = np.zeros_like(near)
            lane = np.where(near, passing, lane)
        p, th = self.road.point(s_ref, self.lane_offsets(lane, s_ref))
        th = x[2] + (th - x[2] + np.pi) % (2 * np.pi) - np.pi  # the heading branch nearest the ego's
        # a longer state's extra entries: 0 (straight driving), weighted 0 (`state_weight`)
        return np.column_stack([p, th, v_ref, np.zeros((H + 1, self.nx - 4))])

    def lane_offsets(self, lane, s_ref) -> np.ndarray:
        """The reference waypoints' lateral offsets: the centres of their lanes at s_ref."""
        return self.road.lane_offset(lane, s_ref)

    def reference_speed_at(self, k: int, s_ego: float, v_ego: float, horizon: int | None = None) -> float:
        """The reference speed at step k with the ego at arc length s_ego and speed v_ego, for
        a reference over `horizon` steps (default the scenario's): ``ego.reference_speed``
        (an imported CommonRoad file aims at its goal instead, `CommonRoadScenario`)."""
        return self.reference_speed

    def _pass_is_free(self, s_ego, n_ego, s, n, ds, near, window, blockers, speed) -> bool:
        lc = self.lane_change
        off = self.road.lane_offset
        if abs(n_ego - off(lc["passing_lane"], s_ego)) < abs(n_ego - off(lc["home_lane"], s_ego)):
            return True  # committed: the pass is under way
        in_passing = self.occupies(n, lc["passing_lane"], s)
        forward = ds >= 0
        if np.any(in_passing & forward & window & near[:, None]):
            return False
        oncoming = in_passing[0] & ~forward & (s[0] > s_ego - self.ego_length)
        if not oncoming.any():
            return True
        ahead = blockers.any(axis=0) & (s[0] >= s_ego - lc["behind"])
        closing = speed - ds[ahead]
        if np.any(closing <= 0):
            return False
        t_pass = np.max((s[0, ahead] - s_ego + lc["behind"]) / closing) if ahead.any() else 0.0
        meet = s[0, oncoming] + ds[oncoming] * t_pass - (s_ego + speed * t_pass)
        return bool(np.all(meet >= lc["oncoming_clearance"]))

    @staticmethod
    def _lead(s_ego, s, blockers):
        """The nearest blocking vehicle ahead of the ego now, or None."""
        candidates = np.flatnonzero(blockers.any(axis=0) & (s[0] > s_ego))
        return None if not len(candidates) else int(candidates[np.argmin(s[0, candidates])])

    def constraints_at(self, k: int, reference: np.ndarray, x=None) -> tuple:
        """The collision (eq. 3) and road-boundary (eq. 4) constraints over the horizon; the
        collision constraint is placed at the predicted poses (`prediction`). x: the ego's state
        now (default: the reference's first state), which a corridor's bounds follow."""
        H = reference.shape[0] - 1
        x = reference[0] if x is None else np.asarray(x, dtype=float)
        s_ref, _ = self.road.project(reference[:, :2])
        if self.road.corridor is None:
            road = RoadBoundaryConstraint(self.road.anchor(s_ref), self.e_max, nx=self.nx)
        else:
            # the corridor's innermost edges, held over the step, over where the ego may be then:
            # from its waypoint to where it gets at its present speed (they part in follow mode
            # and when the ego lags its reference), grown by half its length and BOUND_REACH.
            # Recorded edges step where a lane joins or ends, which a slope (a first-order
            # expansion) would carry metres past the step.
            s_ego, _ = self.road.project(np.asarray(x[:2], dtype=float))
            drift = s_ego + max(float(x[3]), 0.0) * self.dt * np.arange(H + 1)
            reach = self.ego_length / 2 + BOUND_REACH
            right, left = self.road.bounds_within(np.minimum(s_ref, drift) - reach, np.maximum(s_ref, drift) + reach)
            half = self.ego_width / 2
            road = RoadBoundaryConstraint(self.road.anchor(s_ref), left - half, right + half, nx=self.nx)
        comfort = () if self.lat_accel_max is None else (
            LateralAccelerationConstraint(H, *self._axles, self.lat_accel_max, nx=self.nx),)
        if not self.vehicles:
            return (road,) + comfort
        poses = self.predicted_obstacles(k, H)[..., :3]
        return (CollisionConstraint(poses, self._axes, self.within_reach(x, poses), nx=self.nx), road) + comfort

    def within_reach(self, x, poses, axes=None) -> np.ndarray:
        """(H+1, M) which predicted obstacle poses (H+1, M, 3) (superellipse axes (M, 2), default
        the scenario's vehicles') the ego, from state x, could
        come near at each step under any plan within the input bounds: its travel by step t is
        at most v t dt + a_max (t dt)^2 / 2 in any direction, and vehicle i's constraint can
        only be violated within the radius sqrt(A_i^2 + B_i^2) of its pose (its superellipse
        lies in the box [-A_i, A_i] x [-B_i, B_i]). For the kinematic bicycle (the plant, and
        `model = "bicycle"`) a pair left out cannot be violated by any such plan; the NN model
        tracks it within its training range, and REACH_SLACK on top covers its error there (a
        test rolls bang-bang plans out on both). Vehicles absent at a step (before or after a
        recorded trajectory) are out at that step."""
        T = self.dt * np.arange(poses.shape[0])
        a = float(max(abs(self.u_max[0]), abs(self.u_min[0])))
        travel = abs(float(x[3])) * T + 0.5 * a * T * T  # |v(t)| <= |v0| + a t, reversing too
        distance = np.linalg.norm(poses[..., :2] - np.asarray(x[:2], dtype=float), axis=-1)
        axes = self._axes if axes is None else np.asarray(axes, dtype=float)
        return distance <= travel[:, None] + np.hypot(axes[:, 0], axes[:, 1]) + REACH_SLACK

    def problem_at(self, k: int, x, horizon: int | None = None, warm_start=None, u_prev=None) -> Problem:
        """The NMPC instance (paper eq. 7) at step k from ego state x (nx,). `u_prev`: the
        control applied at step k - 1 (default: `u_initial`, the one in force before the
        episode), which the rate limits of [comfort] bind u_0 to."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.nx,) or not np.all(np.isfinite(x)):
            raise ValueError(f"Scenario.problem_at: x must be a finite ({self.nx},) state, got {x!r}")
        if horizon is not None and (not isinstance(horizon, (int, np.integer)) or horizon < 1):
            raise ValueError(f"Scenario.problem_at: horizon must be an integer >= 1, got {horizon!r}")
        reference = self.reference_at(k, x, horizon)
        return Problem(model=self.model, x0=x, reference=reference, state_weight=self.state_weight,
                       input_weight=self.input_weight, u_min=self.u_min, u_max=self.u_max,
                       constraints=self.constraints_at(k, reference, x), warm_start=warm_start,
                       u_prev=self.u_initial if u_prev is None else u_prev, du_max=self.du_max)

    # --- simulation and safety figures ----------------------------------------------------
    def plant_step(self, x, u) -> np.ndarray:
        """The true vehicle: x (nx,), u (2,) -> x_next (nx,). The planner's model approximates it.

        With ``disturbance.tyre_limit`` = a_max > 0 the tyres saturate: the steering angle is
        cut to the one whose steady yaw rate gives |v psi'| = a_max (kinematic bicycle:
        v psi' = v^2 sin(beta) / lr), so the car runs wide; ``process_noise_std`` adds
        N(0, diag(std^2)) to the next state, drawn from the generator `reset` seeded, and the
        speed is then held at zero or above (noise does not roll a stopped car backwards). The
        single-track plant carries its steering angle, yaw rate and slip from step to step
        (inside itself for a four-state model, in x for the seven-state one)."""
        x, u = np.asarray(x, dtype=float), np.array(u, dtype=float)
        if self.tyre_limit > 0 and x[3] > 0:
            lf, lr = self.plant.lf, self.plant.lr
            sin_beta = min(1.0, self.tyre_limit * lr / (x[3] * x[3]))
            delta_max = math.atan(math.tan(math.asin(sin_beta)) * (lf + lr) / lr) if sin_beta < 1 else math.pi / 2
            u[1] = np.clip(u[1], -delta_max, delta_max)
        x_next = self.plant.step(x, u)
        if np.any(self.noise_std > 0):  # on [px, py, psi, v]; a longer state's extra entries take none
            clean_v = float(x_next[3])
            x_next = x_next + np.concatenate([self._rng.normal(0.0, 1.0, 4) * self.noise_std, np.zeros(len(x_next) - 4)])
            # noise does not roll a stopped car backwards (below zero speed the single-track
            # model's slip breaks down: NaN states raised five suite runs on overtake/disturbed);
            # a plant that reverses by itself (the kinematic bicycle) still may
            x_next[3] = max(x_next[3], min(clean_v, 0.0))
            if hasattr(self.plant, "perturb"):  # the single-track plant's own state takes the noise too
                self.plant.perturb(x_next)
        return x_next

    def fallback(self, x, u_prev=None) -> np.ndarray:
        """The safe control when a planner fails: brake (no further than to a stop), and the
        wheel straight, turned no faster than [comfort]'s steering rate allows from `u_prev`
        (the control of the step before; default `u_initial`): the steering rate is the
        actuator's, while the jerk limit is comfort's, which an emergency brake may break (held
        to it, a brake that cannot release in time would reverse the car)."""
        a = max(self.u_min[0], -float(x[3]) / self.dt)
        u = np.array([min(a, 0.0), 0.0])
        if self.du_max is not None and np.isfinite(self.du_max[1]):
            u_prev = self.u_initial if u_prev is None else np.asarray(u_prev, dtype=float)
            step = self.du_max[1]
            u[1] = float(np.clip(np.clip(0.0, u_prev[1] - step, u_prev[1] + step), self.u_min[1], self.u_max[1]))
        return u

    def footprint_gaps(self, x, k) -> np.ndarray:
        """(M,) the distance (m) between the ego footprint at state x and each obstacle
        vehicle's true one at step k; 0 when they overlap (a collision)."""
        return self.gaps_to(x, self.obstacles_at(k))

    def gaps_to(self, x, obstacles) -> np.ndarray:
        """(M,) the footprint distances (m) from the ego at state x to the obstacle vehicles at
        the states obstacles (M, 4) (e.g. a step of a run's recorded `Episode.obstacles`)."""
        return np.array([rectangle_gap(x[:2], x[2], self.ego_length, self.ego_width,
                                       o[:2], o[2], v.length, v.width) for o, v in zip(obstacles, self.vehicles)])

    def road_excess(self, x) -> float:
        """How far (m) the ego's footprint sticks out beyond the road edge: its farthest
        corner's lateral offset past the corridor's edge there (`Road.bounds`), or its
        distance past the road's end (a corridor road ends at its last lanelet); 0 when on
        the road.

        Corners, not the centre: the road constraint the planners get (eq. 4) bounds the
        centre's offset by the corridor less half the car's width, which a yawed car's
        front corner can exceed; this figure counts that, as CommonRoad's drivability
        checker does (`enkmp.verify` holds the two equal)."""
        return max(0.0, self.road.excess(self.corners(x)))

    def corners(self, x) -> np.ndarray:
        """(4, 2) the corners of the ego's footprint at state x."""
        x = np.asarray(x, dtype=float)
        c, s = np.cos(x[2]), np.sin(x[2])
        half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array([self.ego_length / 2, self.ego_width / 2])
        return x[:2] + half @ np.array([[c, s], [-s, c]])
