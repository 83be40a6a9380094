"""Scenarios: a road, an ego vehicle, obstacle vehicles and the NMPC settings, read from TOML.

`load("overtake")` reads the built-in file `scenarios/data/overtake.toml`; `load(path)`
reads any file with the same fields. Every field is checked at load time and a bad one
raises `ScenarioError` naming it. A `Scenario` builds one `solvers.Problem` per step.
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from solvers import Problem

from .bicycle import BicycleModel
from .constraints import CollisionConstraint, RoadBoundaryConstraint, superellipse_axes
from .geometry import rectangle_gap
from .nn_model import NNModel
from .road import Road


class ScenarioError(ValueError):
    """A scenario file or value that cannot be used; the message names the field."""


BUILTIN = ("overtake",)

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


# table -> field -> (default, check); a check returns an error text, or None when the value is fine.
SCHEMA = {
    "": {
        "name": ("unnamed", _text),
        "description": ("", _text),
        "dt": (0.1, _num(0, 1, lo_open=True)),
        "steps": (500, _num(1, 1_000_000, integer=True)),
        "horizon": (40, _num(1, 1000, integer=True)),
        "plant": ("bicycle", _choice("bicycle")),
        "model": ("nn", _text),
        "vehicle": ("", _text),  # "commonroad:N": the ego's length, width, lf, lr from commonroad-vehicle-models
    },
    "road": {
        "lane_width": (3.7, _num(1.5, 10)),
        "lanes": (2, _num(1, 8, integer=True)),
        "start": ([0.0, 0.0], _vec(2)),
        "heading": (0.0, _num(-2 * math.pi, 2 * math.pi)),
        "segments": ([[1000.0, 0.0]], _segments),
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
    "lane_change": {
        "home_lane": (0, _num(0, integer=True)),
        "passing_lane": (1, _num(0, integer=True)),
        "ahead": (40.0, _num(0, 1000)),
        "behind": (12.0, _num(0, 1000)),
    },
}


def _fill(table: dict, schema: dict, where: str, source: str) -> dict:
    out = {}
    for key in table:
        if key not in schema:
            raise ScenarioError(f"scenario {source}: field {where}{key} is unknown; known fields here: {', '.join(schema)}")
    for key, (default, check) in schema.items():
        value = table.get(key, copy.deepcopy(default))
        if isinstance(value, int) and not isinstance(value, bool) and isinstance(default, float):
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
        from .commonroad import vehicle_parameters
        cfg["ego"].update(vehicle_parameters(cfg["vehicle"], source))
    _cross_checks(cfg, source)
    return cfg


def _cross_checks(cfg: dict, source: str) -> None:
    def fail(field, value, why):
        raise ScenarioError(f"scenario {source}: field {field} = {value!r} {why}")

    lanes = cfg["road"]["lanes"]
    for field, value in [("ego.lane", cfg["ego"]["lane"]), ("lane_change.home_lane", cfg["lane_change"]["home_lane"]),
                         ("lane_change.passing_lane", cfg["lane_change"]["passing_lane"])] + [
            (f"obstacles[{i}].lane", o["lane"]) for i, o in enumerate(cfg["obstacles"])]:
        if value >= lanes:
            fail(field, value, f"must be below road.lanes = {lanes}")
    if cfg["ego"]["width"] >= cfg["road"]["lane_width"]:
        fail("ego.width", cfg["ego"]["width"], f"must be narrower than road.lane_width = {cfg['road']['lane_width']}")
    u_min, u_max = cfg["bounds"]["u_min"], cfg["bounds"]["u_max"]
    for i in range(2):
        if u_min[i] > u_max[i]:
            fail(f"bounds.u_min[{i}]", u_min[i], f"must not exceed bounds.u_max[{i}] = {u_max[i]}")
    if u_min[0] >= 0:
        fail("bounds.u_min[0]", u_min[0], "must be negative: the vehicle has to be able to brake")
    road_length = sum(seg[0] for seg in cfg["road"]["segments"])
    need = cfg["ego"]["s"] + cfg["ego"]["reference_speed"] * cfg["dt"] * (cfg["steps"] + cfg["horizon"])
    if road_length < need:
        fail("road.segments", f"{road_length:g} m long", f"must be at least {need:g} m: ego.s + reference_speed * dt * (steps + horizon)")


def _read(name_or_path) -> tuple[dict, str]:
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


def load(name_or_path) -> "Scenario":
    """A built-in scenario by name (`BUILTIN`), a TOML file or a CommonRoad .xml file
    (`scenarios.commonroad`); bad fields raise `ScenarioError`."""
    if str(name_or_path).lower().endswith(".xml"):
        from .commonroad import load_commonroad
        return load_commonroad(name_or_path)
    raw, source = _read(name_or_path)
    return Scenario(parse(raw, source), source)


def _planning_model(cfg: dict, source: str, plant: BicycleModel):
    spec = cfg["model"]
    if spec == "bicycle":
        return plant
    try:
        model = NNModel.load(None if spec == "nn" else Path(source).parent / spec)
    except (FileNotFoundError, OSError, KeyError, ValueError) as exc:
        raise ScenarioError(f"scenario {source}: field model = {spec!r}: cannot load NN weights ({exc})") from None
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


@dataclass(frozen=True)
class Vehicle:
    """An obstacle vehicle that keeps its lane at constant speed from arc length s (m)."""

    s: float
    lane: int
    speed: float
    length: float
    width: float


class Scenario:
    """What to plan: builds the NMPC `Problem` at every step and simulates the plant.

    x0:     (4,) initial ego state [px, py, psi, v].
    steps:  episode length; dt the sampling period (s); horizon the default H.
    source: path of the TOML file it was read from.
    model:  the planner's prediction model (the NN model unless the file says otherwise).
    plant:  the simulated vehicle (the kinematic bicycle).
    config: the validated fields, defaults filled in (what makes two scenarios equal).
    """

    def __init__(self, config: dict, source: str = "<dict>"):
        self.config = config
        self.source = source
        self.name = config["name"]
        self.dt, self.steps, self.horizon = config["dt"], config["steps"], config["horizon"]
        r, e = config["road"], config["ego"]
        self.road = Road(tuple(tuple(s) for s in r["segments"]), r["lane_width"], r["lanes"], tuple(r["start"]), r["heading"])
        self.plant = BicycleModel(lf=e["lf"], lr=e["lr"], dt=self.dt)
        self.model = _planning_model(config, source, self.plant)
        self.ego_length, self.ego_width = e["length"], e["width"]
        self.reference_speed = e["reference_speed"]
        self.vehicles = tuple(Vehicle(**o) for o in config["obstacles"])
        w = config["weights"]
        self.state_weight, self.input_weight = np.diag(w["state"]), np.diag(w["input"])
        self.u_min, self.u_max = np.array(config["bounds"]["u_min"]), np.array(config["bounds"]["u_max"])
        self.d_min = config["safety"]["d_min"]
        self.lane_change = config["lane_change"]
        p, th = self.road.point(e["s"], self.road.lane_offset(e["lane"]))
        self.x0 = np.array([p[0], p[1], th, e["speed"]])
        self.x0.setflags(write=False)
        self._axes = np.array([superellipse_axes((self.ego_length + v.length) / 2, (self.ego_width + v.width) / 2, self.d_min)
                               for v in self.vehicles]).reshape(-1, 2)
        self.e_max = self.road.half_width - self.ego_width / 2

    def __repr__(self):
        return f"Scenario({self.name!r}, source={self.source!r})"

    # --- traffic --------------------------------------------------------------------------
    def obstacle_arc(self, k) -> np.ndarray:
        """(..., M) arc length of every obstacle vehicle at step k (scalar or array)."""
        k = np.asarray(k, dtype=float)[..., None]
        return np.array([v.s for v in self.vehicles]) + np.array([v.speed for v in self.vehicles]) * self.dt * k

    def obstacles_at(self, k) -> np.ndarray:
        """(..., M, 4) obstacle vehicle states [px, py, psi, v] at step k (scalar or array)."""
        s = self.obstacle_arc(k)
        lanes = np.array([v.lane for v in self.vehicles])
        p, th = self.road.point(s, self.road.lane_offset(np.broadcast_to(lanes, s.shape)))
        v = np.broadcast_to(np.array([v.speed for v in self.vehicles], dtype=float), s.shape)
        return np.concatenate([p, th[..., None], v[..., None]], axis=-1)

    # --- the NMPC instance ----------------------------------------------------------------
    def reference_at(self, k: int, x: np.ndarray, horizon: int | None = None) -> np.ndarray:
        """(H+1, 4) reference states: waypoints from the ego's own arc length onwards at the
        reference speed, in the home lane, or in the passing lane wherever a vehicle in the
        home lane is predicted within [-behind, +ahead] m of the waypoint (a simple stand-in
        for the paper's higher decision-making module)."""
        H = self.horizon if horizon is None else horizon
        s_ego, _ = self.road.project(np.asarray(x[:2], dtype=float))
        t = np.arange(H + 1)
        s_ref = s_ego + self.reference_speed * self.dt * t
        lc = self.lane_change
        lane = np.full(H + 1, lc["home_lane"])
        if self.vehicles:
            home = np.array([v.lane == lc["home_lane"] for v in self.vehicles])
            rel = self.obstacle_arc(k + t) - s_ref[:, None]  # (H+1, M)
            near = home & (rel <= lc["ahead"]) & (rel >= -lc["behind"])
            lane = np.where(near.any(axis=1), lc["passing_lane"], lane)
        p, th = self.road.point(s_ref, self.road.lane_offset(lane))
        th = x[2] + (th - x[2] + np.pi) % (2 * np.pi) - np.pi  # the heading branch nearest the ego's
        return np.column_stack([p, th, np.full(H + 1, self.reference_speed)])

    def constraints_at(self, k: int, reference: np.ndarray) -> tuple:
        """The collision (eq. 3) and road-boundary (eq. 4) constraints over the horizon."""
        H = reference.shape[0] - 1
        s_ref, _ = self.road.project(reference[:, :2])
        road = RoadBoundaryConstraint(self.road.anchor(s_ref), self.e_max)
        if not self.vehicles:
            return (road,)
        poses = self.obstacles_at(k + np.arange(H + 1))[..., :3]
        return (CollisionConstraint(poses, self._axes), road)

    def problem_at(self, k: int, x, horizon: int | None = None, warm_start=None) -> Problem:
        """The NMPC instance (paper eq. 7) at step k from ego state x (4,)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (4,) or not np.all(np.isfinite(x)):
            raise ValueError(f"Scenario.problem_at: x must be a finite (4,) state, got {x!r}")
        if horizon is not None and (not isinstance(horizon, (int, np.integer)) or horizon < 1):
            raise ValueError(f"Scenario.problem_at: horizon must be an integer >= 1, got {horizon!r}")
        reference = self.reference_at(k, x, horizon)
        return Problem(model=self.model, x0=x, reference=reference, state_weight=self.state_weight,
                       input_weight=self.input_weight, u_min=self.u_min, u_max=self.u_max,
                       constraints=self.constraints_at(k, reference), warm_start=warm_start)

    # --- simulation and safety figures ----------------------------------------------------
    def plant_step(self, x, u) -> np.ndarray:
        """The true vehicle: x (4,), u (2,) -> x_next (4,). The planner's model approximates it."""
        return self.plant.step(np.asarray(x, dtype=float), np.asarray(u, dtype=float))

    def fallback(self, x) -> np.ndarray:
        """The safe control when a planner fails: brake (no further than to a stop), wheel straight."""
        a = max(self.u_min[0], -float(x[3]) / self.dt)
        return np.array([min(a, 0.0), 0.0])

    def footprint_gaps(self, x, k) -> np.ndarray:
        """(M,) the distance (m) between the ego footprint at state x and each obstacle
        vehicle's at step k; 0 when they overlap (a collision)."""
        obs = self.obstacles_at(k)
        return np.array([rectangle_gap(x[:2], x[2], self.ego_length, self.ego_width,
                                       o[:2], o[2], v.length, v.width) for o, v in zip(obs, self.vehicles)])

    def road_excess(self, x) -> float:
        """How far (m) the ego's side sticks out beyond the road edge; 0 when on the road."""
        _, e = self.road.project(np.asarray(x[:2], dtype=float))
        return max(0.0, abs(float(e)) - self.e_max)
