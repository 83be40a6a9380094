"""CommonRoad scenarios in and out (the optional extra ``pip install -e '.[commonroad]'``).

Export (`to_commonroad`, `write_commonroad`, `write_solution`): an enkmp scenario becomes a
CommonRoad scenario: one lanelet per lane and road segment, plus a `LEAD_IN` (10 m) section
before s = 0 under the ego's rear (adjacent lanes linked in the same direction, successors and
predecessors along the road), every obstacle vehicle a
`DynamicObstacle` whose trajectory is `scenario.obstacles_at(k)` for k = 0..steps + horizon
(so that a re-import predicts exactly what the original did; for idm vehicles, which react to
the ego, a driven run's realized states k = 0..T instead, and without a run the export is
refused; such an export's sidecar says ``prediction = "constant_velocity"`` where the run had
"lane_constant_velocity", which the import refuses, and its tracks end at T: a re-import
runs the run's T steps (the sidecar's `steps`), and past T its obstacles are absent, so
``prediction = "exact"`` would show an empty road over the last H steps), and a planning problem with the
ego's initial state and a goal region over the last 20 m of the road. Arcs are sampled so that
the chord sagitta stays below `CHORD_TOL` (0.1 mm); coordinates are written with 10 decimals.
An export's benchmark ID is the made-up ``ZAM_enkmp-1`` (`EXPORT_MAP`), its planning problem PROBLEM_ID.

Solutions (`solution_for`, `solution_of`, `write_solution`): a driven episode as a KS trajectory
of the CommonRoad vehicle type the ego was (`vehicle_type_of`: its length, width, lf and lr; an
ego that is none of the four types is refused). A run on an imported file names that file's
benchmark ID and planning problem and lies on its time steps (from the planning problem's initial
time step, one state per file step; the file's dt must be a whole multiple of the run's); any
other run names the export's made-up IDs.

Import (`load_commonroad`, reached through ``scenarios.load("file.xml")``): a road-following
scenario, on one of two roads (both `scenarios.road.Road`, ``config["commonroad"]["road"]``):

- "fitted": where the route runs along successors (back to where the ego's lane begins) with
  the same number of equally wide adjacent same-direction lanes in every section (at least
  two), the centre line (the middle of the road) is fitted by straights and arcs that join
  with a continuous heading (`fit_pieces`: breakpoints from Douglas-Peucker on heading against
  arc length, then least squares on the exact lateral offsets of `scenarios.road`), every
  lanelet bound within FIT_TOL (5 cm) of where the fitted road puts it. enkmp's own exports
  re-import so, exactly.
- "corridor": every other road-following file, recorded maps included: `lanelet_route` (the
  shortest route over the lanelet graph to the goal's lanelets, its longitudinal chain the
  frame), `corridor_road` (the frame by `scenarios.road.arc_spline`; the corridor of the chain
  lanelets and their same-direction neighbours, edges and lane centres measured from their
  bounds; lanes of any width and number, on-ramps, merges), the frame continued straight past
  the last lanelet by what the reference needs (past the corridor is off the road). Where
  the start's lane leaves the route's road (an off-ramp), the frame follows the goal's lane.
  A lane that splits beside the route in a way no lane numbering holds is road but no lane
  (warned). Refused with a `ScenarioError` naming the reason: successors that diverge (an
  intersection), such a split on the route, a bend under 10 m radius, a gap in the lanelets.

The goal (`_goal_target`): on a corridor its lane is the home lane and the reference speed
brings the ego to its position within its time window, recomputed every step from where the
ego is, its velocity interval among the speeds that arrive in time (`CommonRoadScenario.reference_speed_at`);
its last time step is the episode's end (within the corridor's room at the
reference speed), unless a sidecar sets them. Static obstacles (centred rectangles) stand still all episode; obstacles of other shapes
or with set-based predictions are refused. When the recorded start breaks the default safety
margin (`_start_margin`), d_min is half of what the start keeps, with a warning.

Time: enkmp's step k (k * dt after the start, dt the sidecar's or SCHEMA's 0.1 s, whatever
the file's) is the file's time step t0 + k * dt / dt_file, t0 the planning problem's initial time
step (a highD file starts at 116): file time step j is enkmp step (j - t0) * dt_file / dt. States
before t0 are not read (an obstacle gone by t0 is left out).

Dynamic obstacles become the vehicles the planner is given, exactly: their states are
interpolated linearly in time (at the file's time steps they are exact) and an obstacle is
absent before its first and after its last state (parked far away: no constraint, no gap).
Constant-velocity extrapolation past the end of a trajectory is not implemented yet. The
lane-change rule of `Scenario.reference_at` reads each obstacle's lane at its first state.

What the file holds and the scenario cannot honour (`unhonoured`: other planning problems,
traffic lights and signs, stop lines, solid markings between the route's lanes, obstacles that are
not road vehicles, environment and phantom obstacles, lanelets off the route, a margin taken
from the start) is named in a `CommonRoadWarning` each and listed in
``config["commonroad"]["warnings"]``.

The NMPC settings (dt, steps, horizon, weights, bounds, d_min, reference speed, lane-change
thresholds, the ego's size and axle distances or ``vehicle = "commonroad:N"``) are the defaults of
`scenarios.scenario.SCHEMA`, overridden by an optional sidecar TOML next to the file
(``file.enkmp.toml``: any SCHEMA field except road, obstacles and the ego's s, lane and speed,
which come from the file). Unless the sidecar sets it, `steps` is the goal's end (else the SCHEMA
default), or fewer where the road is too short (above).

An imported file exports (`to_commonroad`) as itself: its own lanelets, obstacles and problems.
"""
from __future__ import annotations

import copy
import hashlib
import math
import os
import tempfile
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .constraints import superellipse_axes
from .errors import ScenarioError
from .geometry import rectangle_gap
from .nn_model import DEFAULT_RANGES
from .road import Corridor, Road, arc_spline
from .scenario import SCHEMA, Scenario, parse
from .traffic import Traffic
from .vehicle_catalog import vehicle_parameters

FIT_TOL = 0.05        # m: the largest deviation of a lanelet bound from the fitted road
CHORD_TOL = 1e-4      # m: the largest sagitta of an exported arc's polyline
LEAD_IN = 10.0       # m: exported road before s = 0, under the ego's rear at the start
GOAL_LENGTH = 20.0    # m: an export's goal region covers at least the road's last GOAL_LENGTH metres
GOAL_FRACTION = 0.9   # an export's goal begins where the ego gets by the episode's end at this share of the reference speed
DECIMALS = 10         # written per coordinate (CommonRoad truncates, it does not round)
ABSENT = 1e6          # m: where an obstacle sits outside its trajectory's time span
LANELET_ID, OBSTACLE_ID, PROBLEM_ID = 1, 10_000, 90_000
EXPORT_MAP = "enkmp"  # an export's made-up benchmark ID: ZAM_enkmp-1
SIDECAR_SUFFIX = ".enkmp.toml"
VEHICLE_TOL = 1e-6    # m: the ego's size and axle distances must match a CommonRoad vehicle type's within this
LANE_CHANGE_COST = 50.0  # m: what a lane change costs the route search, in metres of driving
FORK_ANGLE = math.radians(20)  # successors diverging more than this are an intersection or fork
START_MARGIN = 0.5    # of the largest margin the start keeps: a recorded file's d_min when that is below the default
SCHEMA_SPEED_MAX = 60.0  # m/s: the largest reference speed SCHEMA accepts
# the part of a goal's time window at each end that the reference speed does not aim at: arriving in
# the inner half leaves room for the planner's tracking error (`CommonRoadScenario.reference_speed_at`)
ARRIVAL_MARGIN = 0.25
GOAL_APPROACH = 20.0  # m over which the reference moves over to the goal's lateral offset (`lane_offsets`)
END_ROOM = 5.0  # m: what a time-only goal's speed leaves between the ego's front and the last lanelet's end
STANDING = 1e9       # steps: how long a static obstacle's "track" lasts (for ever)
STEP_TOL = 1e-6       # time steps: how close to a whole file time step an enkmp step must fall to be on it


class CommonRoadWarning(UserWarning):
    """An imported CommonRoad file holds something the enkmp scenario does not honour."""


def require():
    """Import the commonroad-io modules this file needs, or say which extra installs them."""
    try:
        import commonroad  # noqa: F401
        import shapely  # noqa: F401
    except ImportError:
        raise ScenarioError("CommonRoad support needs the commonroad extra: pip install -e '.[commonroad]'") from None


# --- export ------------------------------------------------------------------------------------
def _samples(length: float, radius: float) -> np.ndarray:
    """Arc lengths along one segment: both ends, spaced so an arc's chords stay within CHORD_TOL."""
    spacing = 10.0 if radius == 0 else min(10.0, math.sqrt(8 * abs(radius) * CHORD_TOL))
    return np.linspace(0.0, length, max(2, math.ceil(length / spacing) + 1))


def lanelet_id(segment: int, lane: int, lanes: int) -> int:
    return LANELET_ID + segment * lanes + lane


def lanelets_of(road: Road) -> list:
    """The road as CommonRoad lanelets: one per lane (0 rightmost) and road section. The first
    section is a LEAD_IN m lead-in before s = 0 (the first segment continued backwards, as
    `Road.frame` continues it), so that a car starting at s = 0 stands on a lanelet."""
    from commonroad.common.common_lanelet import LaneletType
    from commonroad.scenario.lanelet import Lanelet

    sections = [(-LEAD_IN, LEAD_IN, road.segments[0][1])]
    s0 = 0.0
    for length, radius in road.segments:
        sections.append((s0, length, radius))
        s0 += length
    out, n = [], road.lanes
    for j, (start, length, radius) in enumerate(sections):
        s = start + _samples(length, radius)
        for i in range(n):
            c = float(road.lane_offset(i))
            bound = lambda off: road.point(s, np.full_like(s, off))[0]  # noqa: E731
            out.append(Lanelet(
                left_vertices=bound(c + road.lane_width / 2), center_vertices=bound(c),
                right_vertices=bound(c - road.lane_width / 2), lanelet_id=lanelet_id(j, i, n),
                predecessor=[lanelet_id(j - 1, i, n)] if j > 0 else [],
                successor=[lanelet_id(j + 1, i, n)] if j + 1 < len(sections) else [],
                adjacent_left=lanelet_id(j, i + 1, n) if i + 1 < n else None,
                adjacent_left_same_direction=True if i + 1 < n else None,
                adjacent_right=lanelet_id(j, i - 1, n) if i > 0 else None,
                adjacent_right_same_direction=True if i > 0 else None, lanelet_type={LaneletType.COUNTRY}))
    return out


def _initial_state(x, time_step: int = 0):
    from commonroad.scenario.state import InitialState

    return InitialState(time_step=time_step, position=np.array([x[0], x[1]], dtype=float), orientation=float(x[2]),
                        velocity=float(x[3]), acceleration=0.0, yaw_rate=0.0, slip_angle=0.0)


def to_commonroad(scenario, steps: int | None = None, obstacles=None):
    """(commonroad Scenario, PlanningProblemSet) for an enkmp scenario; obstacle trajectories
    cover k = 0..steps + horizon (steps: the scenario's by default).

    obstacles: (K+1, M, 4) realized obstacle states of a run (`Episode.obstacles`) to write
    instead of the scenario's closed form; their trajectories then cover k = 0..K (the run, not
    its last horizon). A scenario with idm vehicles has no trajectory but a run's (they reacted
    to the ego), so it is refused without them."""
    require()
    source = getattr(scenario, "commonroad", None)
    if source is not None:
        # an imported file exports as itself: its lanelets, obstacles and planning problems,
        # which enkmp's fitted road or corridor only approximates
        if obstacles is not None:
            raise ScenarioError(f"scenario {scenario.source}: an imported CommonRoad file exports as the file itself; "
                                "its obstacles follow their recorded tracks, not a run's")
        return copy.deepcopy(source[0]), copy.deepcopy(source[1])
    if obstacles is None and getattr(scenario, "reactive", False):
        idm = next(i for i, v in enumerate(scenario.vehicles) if getattr(v, "behaviour", "") == "idm")
        raise ScenarioError(f"scenario {scenario.source}: field obstacles[{idm}].behaviour = 'idm': the vehicle reacts "
                            "to the ego, so its trajectory exists only for a driven run: export a stored run's (enkmp "
                            "export-commonroad SCENARIO OUT --db FILE --run KEY), or pass its Episode.obstacles")
    import shapely
    from commonroad.common.util import Interval
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.geometry.occupancy.polygon_occupancy import PolygonOccupancy
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.scenario import Scenario as CRScenario, ScenarioID
    from commonroad.scenario.state import CustomState
    from commonroad.scenario.trajectory import Trajectory

    steps = scenario.steps if steps is None else steps
    if obstacles is None:
        K = steps + scenario.horizon
        track = scenario.obstacles_at(np.arange(K + 1))  # (K+1, M, 4)
    else:
        track = np.asarray(obstacles, dtype=float)
        if track.ndim != 3 or track.shape[1:] != (len(scenario.vehicles), 4) or len(track) < 2:
            raise ScenarioError(f"scenario {scenario.source}: obstacles must be (K+1, {len(scenario.vehicles)}, 4) "
                                f"with K >= 1, got shape {track.shape}")
        K = len(track) - 1
    cr = CRScenario(dt=scenario.dt, scenario_id=ScenarioID(map_name=EXPORT_MAP))
    for lanelet in lanelets_of(scenario.road):
        cr.lanelet_network.add_lanelet(lanelet)
    for m, vehicle in enumerate(scenario.vehicles):
        states = [CustomState(time_step=k, position=track[k, m, :2].copy(), orientation=float(track[k, m, 2]),
                              velocity=float(track[k, m, 3])) for k in range(1, K + 1)]
        shape = RectObstacleShape(width=float(vehicle.width), length=float(vehicle.length))
        cr.add_objects(DynamicObstacle(OBSTACLE_ID + m, ObstacleType.CAR, shape, _initial_state(track[0, m]),
                                       TrajectoryPrediction(Trajectory(1, states), shape)))
    # The goal: the road from where the ego, at GOAL_FRACTION of the reference speed, gets by the
    # episode's last step, to the road's end, at any step of the episode (a polygon along the
    # centre line: arcs included). A TOML road runs the horizon's length past what the
    # reference covers, so a goal at its end (before) was out of every episode's reach.
    road = scenario.road
    s_goal = min(scenario.config["ego"]["s"] + GOAL_FRACTION * scenario.reference_speed * scenario.dt * steps,
                 road.length - GOAL_LENGTH)
    along = np.linspace(s_goal, road.length, max(2, int(math.ceil((road.length - s_goal) / 2.0)) + 1))
    left, _ = road.point(along, road.half_width)
    right, _ = road.point(along, -road.half_width)
    goal = CustomState(time_step=Interval(0, steps), position=PolygonOccupancy(
        shapely.Polygon(np.concatenate([right, left[::-1]]))))
    problem = PlanningProblem(PROBLEM_ID, _initial_state(scenario.x0), GoalRegion([goal]))
    return cr, PlanningProblemSet([problem])


def _atomic(path: Path, write) -> None:
    """Call write(tmp) and rename the temporary file into place: all of it, or nothing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.")
    tmp = os.path.join(folder, path.name)  # not there yet: writers that ask before replacing stay quiet
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        os.rmdir(folder)


def write_commonroad(scenario, path, steps: int | None = None, obstacles=None):
    """Write `to_commonroad(scenario, steps, obstacles)` as CommonRoad XML to `path`, atomically; returns it."""
    require()
    from commonroad.common.file_writer import CommonRoadFileWriter
    from commonroad.common.util import FileFormat
    from commonroad.common.writer.file_writer_interface import OverwriteExistingFile

    cr, problems = to_commonroad(scenario, steps, obstacles)
    writer = CommonRoadFileWriter(cr, problems, author="enkmp", affiliation="enkmp",
                                  source=f"enkmp export of {scenario.name} ({scenario.source})", tags=set(),
                                  decimal_precision=DECIMALS, file_format=FileFormat.XML)
    _atomic(Path(path), lambda tmp: writer.write_to_file(tmp, OverwriteExistingFile.ALWAYS))
    return cr, problems


SETTINGS = {"": ("name", "description", "dt", "steps", "horizon", "plant", "model", "vehicle", "prediction"),
            "ego": ("length", "width", "lf", "lr", "reference_speed"), "weights": None, "bounds": None,
            "safety": None, "lane_change": None, "disturbance": None}  # no [family]: its ranges name TOML fields


def _toml_value(value) -> str:
    """A value in TOML's syntax (JSON's, but for tables: { "key" = value, ... })."""
    import json

    if isinstance(value, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value)


def sidecar_text(scenario, steps: int | None = None) -> str:
    """The scenario's NMPC settings as sidecar TOML (see the module docstring): what a
    CommonRoad file cannot carry, so that an export loads back as the same scenario
    (with `steps`, the episode length the export's trajectories were written for)."""
    cfg = scenario.config
    lines = ["# enkmp settings for the CommonRoad file beside this one (written by enkmp export-commonroad)"]
    for table, fields in SETTINGS.items():
        if table and table not in cfg:
            continue
        values = cfg if not table else cfg[table]
        names = fields if fields is not None else tuple(values)
        if table == "ego" and cfg.get("vehicle"):
            names = ("reference_speed",)  # the named vehicle sets the rest
        if table:
            lines.append(f"\n[{table}]")
        for name in names:
            if name not in values:
                continue
            value = values[name]
            if table == "" and name == "steps" and steps is not None:
                value = int(steps)
            if table == "" and name == "model" and value not in ("nn", "bicycle"):
                value = str((Path(scenario.source).parent / value).resolve())
            if table == "" and name == "prediction" and value == "lane_constant_velocity" and scenario.reactive:
                # An idm scenario's export holds the run's recorded tracks, which the import takes as
                # recorded tracks: it refuses the lane prediction for them (they need not follow the
                # fitted road), and "exact" would tell the planner the recorded future, which reacted to
                # another ego. The straight-line constant-velocity prediction from each vehicle's state
                # at step k is what is left, so the re-import runs (with another prediction than the run's).
                lines.append('# the run predicted "lane_constant_velocity", which a CommonRoad import refuses for '
                             "recorded tracks; this is its nearest accepted prediction")
                value = "constant_velocity"
            lines.append(f"{name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def write_sidecar(scenario, path, steps: int | None = None) -> Path:
    """Write `sidecar_text(scenario, steps)` next to the CommonRoad file `path`, atomically; returns its path."""
    side = sidecar_of(path)
    _atomic(side, lambda tmp: Path(tmp).write_text(sidecar_text(scenario, steps)))
    return side


def vehicle_type_of(scenario) -> int:
    """The CommonRoad vehicle type (1..4, commonroad-vehicle-models) the ego drove as: the one whose
    length, width, a and b equal the ego's length, width and the plant's lf and lr within
    VEHICLE_TOL. A solution names its vehicle type, and names none the ego was not: an ego that is
    no CommonRoad vehicle is refused with a ScenarioError naming its figures."""
    mine = {"length": float(scenario.ego_length), "width": float(scenario.ego_width),
            "lf": float(scenario.plant.lf), "lr": float(scenario.plant.lr)}
    for n in (1, 2, 3, 4):
        theirs = vehicle_parameters(f"commonroad:{n}", scenario.source)
        if all(abs(mine[k] - theirs[k]) <= VEHICLE_TOL for k in mine):
            return n
    figures = ", ".join(f"{k} {v:g} m" for k, v in mine.items())
    raise ScenarioError(f"scenario {scenario.source}: a CommonRoad solution names the vehicle type the ego drove as, "
                        f"and this ego ({figures}) is none of CommonRoad's types 1..4 (type 2, the BMW 320i, is "
                        "4.508 x 1.61 m): drive as one with vehicle = \"commonroad:N\" in the scenario or its sidecar "
                        "(and no disturbance.wheelbase_factor)")


def solution_of(states, controls, scenario_id, dt: float, vehicle_type: int = 2, planning_problem_id: int = PROBLEM_ID,
                initial_time_step: int = 0, file_dt: float | None = None):
    """A CommonRoad `Solution` to planning problem `planning_problem_id` of scenario `scenario_id`:
    the ego's driven states (T+1, 4) [px, py, psi, v] at enkmp's steps (dt s apart) as a kinematic
    single-track (KS) trajectory of CommonRoad vehicle type `vehicle_type`, steering angle from
    the applied controls (T, 2) [a, delta] (the last state repeats the last one).

    The trajectory lies on the scenario's own time steps: state k is written at time step
    initial_time_step + k * dt / file_dt (file_dt: the scenario's time step size, dt by default).
    file_dt must be a whole multiple m of dt (then every m-th state is written); otherwise the
    driven states do not lie on the scenario's time steps and a ScenarioError names both dts."""
    from commonroad.common.solution import CostFunction, PlanningProblemSolution, Solution, VehicleModel, VehicleType
    from commonroad.scenario.state import KSState
    from commonroad.scenario.trajectory import Trajectory

    states, controls = np.asarray(states, dtype=float), np.asarray(controls, dtype=float)
    if states.ndim != 2 or states.shape[1] != 4 or controls.shape != (len(states) - 1, 2):
        raise ValueError(f"solution_of: states must be (T+1, 4) and controls (T, 2), got {states.shape} and {controls.shape}")
    file_dt = float(dt if file_dt is None else file_dt)
    m = round(file_dt / dt)
    if m < 1 or abs(file_dt / dt - m) > STEP_TOL:
        raise ScenarioError(f"solution: the CommonRoad file's time step size dt = {file_dt:g} s is not a whole multiple of "
                            f"the run's dt = {dt:g} s, so the driven states do not lie on the file's time steps; run with "
                            f"dt = {file_dt:g} s or a whole fraction of it (sidecar dt, with model = \"bicycle\" "
                            "unless it is the NN model's 0.1 s)")
    delta = np.append(controls[:, 1], controls[-1, 1] if len(controls) else 0.0)
    ks = range(0, len(states), m)
    trajectory = Trajectory(initial_time_step, [
        KSState(time_step=initial_time_step + j, position=states[k, :2].copy(), steering_angle=float(delta[k]),
                velocity=float(states[k, 3]), orientation=float(states[k, 2])) for j, k in enumerate(ks)])
    pps = PlanningProblemSolution(int(planning_problem_id), VehicleModel.KS, VehicleType(vehicle_type), CostFunction.SM1,
                                  trajectory)
    return Solution(scenario_id, [pps])


def solution_for(scenario, states, controls):
    """The CommonRoad `Solution` of an episode driven on `scenario` (`solution_of`): for a scenario
    imported from a CommonRoad file, to that file's benchmark ID and planning problem, on its
    time steps (from the planning problem's initial time step, at the file's dt); for any other,
    to the made-up benchmark ID ``ZAM_enkmp-1`` and planning problem PROBLEM_ID (90000) that
    `to_commonroad` writes. The vehicle type is `vehicle_type_of(scenario)` (refused if none)."""
    require()
    from commonroad.scenario.scenario import ScenarioID

    vehicle = vehicle_type_of(scenario)
    source = getattr(scenario, "commonroad", None)
    # a KS trajectory has the pose and the speed: the single-track network's extra states
    # (wheel angle, yaw rate, slip) are not in it (its steering angle is the command's)
    states = np.asarray(states, dtype=float)[:, :4]
    if source is None:
        return solution_of(states, controls, ScenarioID(map_name=EXPORT_MAP), scenario.dt, vehicle)
    info = scenario.config["commonroad"]
    return solution_of(states, controls, source[0].scenario_id, scenario.dt, vehicle, info["planning_problem_id"],
                       info["initial_time_step"], source[0].dt)


def write_solution(solution, path) -> None:
    """Write a CommonRoad `Solution` (`solution_of`, `solution_for`) as solution XML to `path`, atomically."""
    require()
    from commonroad.common.solution import CommonRoadSolutionWriter

    writer = CommonRoadSolutionWriter(solution)
    _atomic(Path(path), lambda tmp: Path(tmp).write_text(writer.dump()))


# --- import: the route -----------------------------------------------------------------------
def _route(network, start_id: int, where: str) -> list[list]:
    """The route's sections, each the list of its lanelets from the rightmost lane leftwards."""
    def refuse(why):
        raise ScenarioError(f"scenario {where}: {why}")

    lanelet, back = network.find_lanelet_by_id(start_id), {start_id}
    # The road begins where the ego's lane begins: the ego's rear may stand on a predecessor.
    while len(lanelet.predecessor) == 1 and lanelet.predecessor[0] not in back:
        lanelet = network.find_lanelet_by_id(lanelet.predecessor[0])
        back.add(lanelet.lanelet_id)
    while lanelet.adj_right is not None and lanelet.adj_right_same_direction:
        lanelet = network.find_lanelet_by_id(lanelet.adj_right)
    section, seen = [], set()
    while lanelet is not None:
        section.append(lanelet)
        left = lanelet.adj_left
        lanelet = network.find_lanelet_by_id(left) if left is not None and lanelet.adj_left_same_direction else None
    if len(section) < 2:
        refuse(f"lanelet {section[0].lanelet_id} has no adjacent lane in the same direction (a road needs two lanes)")
    sections = []
    while section:
        ids = [lt.lanelet_id for lt in section]
        if seen & set(ids):
            refuse(f"the route loops back to lanelet {sorted(seen & set(ids))[0]}")
        seen |= set(ids)
        sections.append(section)
        for lt in section:
            if len(lt.successor) > 1:
                refuse(f"lanelet {lt.lanelet_id} has {len(lt.successor)} successors (an intersection or fork): "
                       "only road-following scenarios can be imported")
            if len(lt.predecessor) > 1 and sections[1:]:
                refuse(f"lanelet {lt.lanelet_id} has {len(lt.predecessor)} predecessors (a merge): "
                       "only road-following scenarios can be imported")
        ends = [not lt.successor for lt in section]
        if all(ends):
            break
        if any(ends):
            refuse(f"lane of lanelet {section[ends.index(True)].lanelet_id} ends while its neighbour goes on")
        nxt = [network.find_lanelet_by_id(lt.successor[0]) for lt in section]
        for a, b in zip(nxt, nxt[1:]):
            if a.adj_left != b.lanelet_id or not a.adj_left_same_direction:
                refuse(f"lanelets {a.lanelet_id} and {b.lanelet_id} follow adjacent lanes but are not adjacent")
        if nxt[0].adj_right is not None and nxt[0].adj_right_same_direction or \
                nxt[-1].adj_left is not None and nxt[-1].adj_left_same_direction:
            refuse(f"the number of lanes changes after lanelet {section[0].lanelet_id}")
        section = nxt
    return sections


def _resample(polyline: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(polyline, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return np.column_stack([np.interp(fractions * s[-1], s, polyline[:, i]) for i in range(2)])


def _centre(section) -> np.ndarray:
    """The middle of the road along one section (P, 2): its outer bounds resampled at equal
    fractions of their lengths (exact for parallel arcs and straights)."""
    right, left = np.asarray(section[0].right_vertices), np.asarray(section[-1].left_vertices)
    seg = np.hypot(*np.diff(right, axis=0).T)
    count = max(len(right), len(left), int(np.ceil(seg.sum() / 0.5)) + 1)
    f = np.linspace(0.0, 1.0, count)
    return (_resample(right, f) + _resample(left, f)) / 2


# --- import: fitting the centre line -----------------------------------------------------------
def _douglas_peucker(x, y, eps: float) -> list[int]:
    """Indices of the vertices of (x, y) that Douglas-Peucker keeps for a vertical tolerance eps."""
    keep, stack = {0, len(x) - 1}, [(0, len(x) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        line = y[i] + (y[j] - y[i]) * (x[i + 1:j] - x[i]) / (x[j] - x[i])
        dev = np.abs(y[i + 1:j] - line)
        m = int(np.argmax(dev))
        if dev[m] > eps:
            keep.add(i + 1 + m)
            stack += [(i, i + 1 + m), (i + 1 + m, j)]
    return sorted(keep)


def _road_of(params, n: int, lane_width: float, lanes: int) -> Road:
    x0, y0, th0 = params[:3]
    segments = tuple((float(L), 0.0 if abs(k) < 1e-12 else 1.0 / float(k)) for L, k in zip(params[3:3 + n], params[3 + n:]))
    return Road(segments, lane_width, lanes, (float(x0), float(y0)), float(th0))


def fit_pieces(points, tol: float):
    """Straights and arcs, joined with a continuous heading, through a centre polyline (P, 2):
    (start (2,), heading, [(length, kappa), ...]), or None when no fit stays within tol.

    A road of such pieces has a heading that is piecewise linear in arc length, so the
    breakpoints come from Douglas-Peucker on the polyline's heading against arc length (heading
    tolerance 0.01 rad, then finer until the fit holds); start, heading, lengths and curvatures
    are then refined together by least squares on the points' exact lateral offsets
    (`Road.project`), and the fit is accepted when every point lies within tol."""
    from scipy.optimize import least_squares

    P = np.asarray(points, dtype=float)
    P = P[np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > 1e-6])]
    if len(P) < 2:
        return None
    d = np.diff(P, axis=0)
    seg = np.hypot(*d.T)
    s_end = float(seg.sum())
    s_mid = np.cumsum(seg) - seg / 2
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    for eps in (1e-2, 3e-3, 1e-3, 3e-4, 1e-4):
        idx = _douglas_peucker(s_mid, th, eps) if len(th) > 1 else [0]
        if len(idx) == 1:
            kappas, knots = [0.0], [0.0, s_end]
        else:
            kappas = list(np.diff(th[idx]) / np.diff(s_mid[idx]))
            knots = [0.0, *s_mid[idx[1:-1]], s_end]
        lengths = np.diff(knots)
        if np.any(lengths <= 0):
            continue
        th0 = th[idx[0]] - kappas[0] * s_mid[idx[0]]
        n = len(kappas)
        start = np.array([P[0, 0], P[0, 1], th0, *lengths, *kappas])

        def residuals(params):
            road = _road_of(params, n, 1.0, 1)
            s, e = road.project(P)
            return np.concatenate([e, [s[0], s[-1] - road.length]])

        lower = np.r_[-np.inf, -np.inf, -np.inf, np.full(n, 1e-3), np.full(n, -0.1)]
        upper = np.r_[np.inf, np.inf, np.inf, np.full(n, np.inf), np.full(n, 0.1)]
        res = least_squares(residuals, np.clip(start, lower + 1e-9, upper - 1e-9), bounds=(lower, upper),
                            x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200 * (2 * n + 3))
        road = _road_of(res.x, n, 1.0, 1)
        if np.max(np.abs(road.project(P)[1])) <= tol:
            return np.array(road.start), road.heading, list(zip(road._len.tolist(), road._kappa.tolist()))
    return None


# --- import: the lanelet corridor ---------------------------------------------------------------
CORRIDOR_SPACING = 1.0  # m: the grid on which the corridor's edges and lane centres are sampled
FRAME_SPACING = 2.0     # m: the length of the frame's arcs (`scenarios.road.arc_spline`)
WINDOW_PAD = 50.0      # m: see corridor_road (a lanelet's points are projected onto its stretch of the frame)
CLASH_TOL = 1.0        # m: two lanelets of one lane number whose centres differ by more are side by side
END_TOL = 1.0          # m: a lanelet's bounds are held this far past its ends (see corridor_road)
DENSIFY = 1.0           # m: lanelet bounds are densified to this spacing before projection


def _densify(polyline, spacing: float = DENSIFY) -> np.ndarray:
    P = np.asarray(polyline, dtype=float)
    seg = np.hypot(*np.diff(P, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.unique(np.concatenate([s, np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / spacing)) + 1))]))
    return np.column_stack([np.interp(q, s, P[:, 0]), np.interp(q, s, P[:, 1])])


def _point(centre) -> np.ndarray:
    """A shape's centre as (2,): commonroad-io gives a shapely Point or an array."""
    return np.array([centre.x, centre.y], dtype=float) if hasattr(centre, "x") else np.asarray(centre, dtype=float)


def _goal_centres(state) -> list:
    """The centre points (2,) of a goal state's position shapes, in order; empty without one."""
    pos = getattr(state, "position", None)
    shapes = getattr(pos, "shapes", None) or ([pos] if pos is not None else [])
    out = []
    for shape in shapes:
        centre = getattr(shape, "center", None)
        if centre is not None:
            out.append(_point(centre))
    return out


def _goal_extent(state, road) -> tuple[float, float] | None:
    """(s_in, s_out): the arc lengths along the road's frame where a goal state's position
    region (its shapes' outlines, vertices projected) begins and ends; None without one."""
    pos = getattr(state, "position", None)
    shapes = getattr(pos, "shapes", None) or getattr(pos, "occupancies", None) or ([pos] if pos is not None else [])
    points = []
    for shape in shapes:
        outline = getattr(shape, "shapely_object", None)
        if outline is not None and hasattr(outline, "exterior"):
            points.append(np.asarray(outline.exterior.coords, dtype=float)[:, :2])
    if not points:
        return None
    s, _ = road.project(np.concatenate(points))
    return float(np.min(s)), float(np.max(s))


def _goal_lanelets(network, problem) -> set:
    """The lanelets the planning problem's goal lies on (its goal lanelets, or those holding
    the centre of a goal shape); empty when the goal names no place."""
    out = set()
    for ids in (problem.goal.lanelets_of_goal_position or {}).values():
        out |= set(ids)
    for state in problem.goal.state_list:
        for point in _goal_centres(state):
            out |= set(network.find_lanelet_by_position([point])[0])
    return out


def lanelet_route(network, start_id: int, goal_ids: set, where: str) -> tuple[list[int], list[int]]:
    """(chain, route): the route's longitudinal chain of lanelets (successor by successor), the
    frame's, and the route itself. The lanelet graph (successor edges weighted by length,
    same-direction lane changes by LANE_CHANGE_COST) gives the shortest route to a goal lanelet
    (networkx). The chain runs back along predecessors to where the start lanelet's lane
    begins, then forward from the start, following the route's longitudinal moves; where the
    route changes lanes the chain goes on along the lane it is in (the corridor holds the
    neighbours). Where that lane leaves the route's road (its continuation and their neighbours
    do not hold the goal's lanelet: the ego starts on a lane that becomes an off-ramp), the
    chain is the goal's lane instead, back along predecessors from the goal's lanelet and on
    past it, and the route's lanelets join the corridor. Without a goal, or none reachable, the
    chain follows the straightest successor. An intersection on the way (a chain lanelet whose
    successors diverge in heading by more than FORK_ANGLE) is refused, naming it."""
    import networkx as nx

    def get(i):
        return network.find_lanelet_by_id(i)

    def length(lt):
        return float(np.hypot(*np.diff(np.asarray(lt.center_vertices), axis=0).T).sum())

    def heading(lt, end):
        c = np.asarray(lt.center_vertices)
        d = c[-1] - c[-2] if end else c[1] - c[0]
        return math.atan2(d[1], d[0])

    graph = nx.DiGraph()
    for lt in network.lanelets:
        for nxt in lt.successor:
            graph.add_edge(lt.lanelet_id, nxt, weight=length(lt))
        for adj, same in ((lt.adj_left, lt.adj_left_same_direction), (lt.adj_right, lt.adj_right_same_direction)):
            if adj is not None and same:
                graph.add_edge(lt.lanelet_id, adj, weight=LANE_CHANGE_COST)
    path = None
    if goal_ids and start_id in graph:
        lengths, paths = nx.single_source_dijkstra(graph, start_id, weight="weight")
        reachable = [g for g in goal_ids if g in lengths]
        if reachable:
            path = paths[min(reachable, key=lambda g: lengths[g])]
    on_route = set(path or [])

    def walk(first):
        chain, seen = [first], {first}
        lt = get(first)
        while len(lt.predecessor) >= 1:
            pred = [p for p in lt.predecessor if p not in seen]
            if not pred:
                break
            # the predecessor that continues this lanelet most straightly
            lt = min((get(p) for p in pred), key=lambda q: abs(math.remainder(heading(q, True) - heading(get(chain[0]), False), 2 * math.pi)))
            chain.insert(0, lt.lanelet_id)
            seen.add(lt.lanelet_id)
        lt = get(first)
        while lt.successor:
            options = [get(i) for i in lt.successor if i not in seen]
            if not options:
                break
            turns = [math.remainder(heading(o, False) - heading(lt, True), 2 * math.pi) for o in options]
            spread = max(turns) - min(turns)
            if len(options) > 1 and spread > FORK_ANGLE:
                raise ScenarioError(f"scenario {where}: lanelet {lt.lanelet_id} leads into an intersection or fork "
                                    f"(successors {_listed(lt.successor)} diverge by {math.degrees(spread):.0f} deg): "
                                    "only road-following routes can be imported")
            routed = [o for o in options if o.lanelet_id in on_route]
            lt = routed[0] if routed else options[int(np.argmin(np.abs(turns)))]
            chain.append(lt.lanelet_id)
            seen.add(lt.lanelet_id)
        return chain

    try:
        chain = walk(start_id)
    except ScenarioError:
        if not path:
            raise
        chain = []  # the start's lane forks off the route (an off-ramp at a sharp angle): the goal's lane below
    if path and path[-1] not in {n.lanelet_id for i in chain for n in _neighbours(network, get(i))}:
        chain = walk(path[-1])
    return chain, list(path or [])


def _neighbours(network, lanelet) -> list:
    """The lanelet's same-direction neighbours, rightmost first, itself among them."""
    def walk(lt, side):
        out = []
        while True:
            adj, same = (lt.adj_left, lt.adj_left_same_direction) if side == "left" else (lt.adj_right, lt.adj_right_same_direction)
            if adj is None or not same or any(o.lanelet_id == adj for o in out):
                return out
            lt = network.find_lanelet_by_id(adj)
            out.append(lt)

    return walk(lanelet, "right")[::-1] + [lanelet] + walk(lanelet, "left")


def corridor_road(network, chain: list[int], where: str, extra=()):
    """(Road with a `Corridor`, lane of each corridor lanelet, corridor lanelets, the lanelets
    that are road but no lane) for a route chain (`lanelet_route`): the frame is `arc_spline` along the chain's centre vertices; the
    corridor holds every lanelet of the chain and its same-direction neighbours (not those of
    the other direction), and the lanelets in `extra` (the route's). Each corridor lanelet's
    left, right and centre vertices (densified)
    are projected into the frame; on a CORRIDOR_SPACING grid over the chain the corridor's
    edges are the outermost bounds of the lanelets that cover each s, and lane centres are
    each lane's lanelet centre. Lanes are numbered by the lanelet graph: a successor or
    predecessor keeps its lane, a left neighbour is one lane up, a right neighbour one down
    (adjacency first, so a lane that splits into two side by side becomes two lanes; then
    shifted so that the rightmost is lane 0); where a lane is absent its nearest
    present lane's centre stands in (`Corridor`). Where a lane off the chain and the route
    splits so that a lane number would hold two lanelets side by side (a lane opening between
    two: no numbering by the graph holds it), the later one is road (its bounds count for the
    edges) but no lane; on the chain or the route it is refused."""
    get = network.find_lanelet_by_id
    centre = np.vstack([np.asarray(get(i).center_vertices, dtype=float) for i in chain])
    start, heading, segments = arc_spline(centre, FRAME_SPACING)
    bad = [r for _, r in segments if r != 0 and abs(r) < 10]
    if bad:
        raise ScenarioError(f"scenario {where}: the route bends tighter than a 10 m radius ({min(map(abs, bad)):.1f} m)")
    frame = Road(tuple(segments), 3.7, 1, (float(start[0]), float(start[1])), float(heading))
    members = {}
    for i in chain:
        for lt in _neighbours(network, get(i)):
            members.setdefault(lt.lanelet_id, lt)
    for i in extra:  # the route's own lanelets where they are nobody's neighbour (an on-ramp's start)
        members.setdefault(i, get(i))
    # lanes from the graph, from the chain's first lanelet: a neighbour is one lane over, a
    # successor or predecessor keeps the lane. Neighbours are numbered before any successor
    # is, so that a lane which splits into two side by side (a turn pocket opening) numbers
    # the new one by its adjacency and not as the lane it came from; among a lanelet's
    # successors the chain's comes first.
    on_chain = set(chain)
    lane = {chain[0]: 0}
    near, far = [chain[0]], []  # far: (lanelet, lane) by succession, used only where adjacency leaves it open
    while near or far:
        if near:
            lt = members[near.pop(0)]
        else:
            j, k = far.pop(0)
            if j in lane:
                continue
            lane[j] = k
            lt = members[j]
        here = lane[lt.lanelet_id]
        for j, step, same in ((lt.adj_left, 1, lt.adj_left_same_direction), (lt.adj_right, -1, lt.adj_right_same_direction)):
            if same and j in members and j not in lane:
                lane[j] = here + step
                near.append(j)
        nxt = sorted((j for j in lt.successor + lt.predecessor if j in members), key=lambda j: j not in on_chain)
        far.extend((j, here) for j in nxt)
    low = min(lane.values())
    lane = {k: v - low for k, v in lane.items() if k in members}
    count = max(lane.values()) + 1
    if count > 8:
        raise ScenarioError(f"scenario {where}: the corridor has {count} lanes (at most 8)")
    s_start, s_end = 0.0, frame.length
    grid = np.arange(s_start, s_end + 1e-9, CORRIDOR_SPACING)
    if grid[-1] < s_end - 1e-6:
        grid = np.append(grid, s_end)
    G = len(grid)
    right, left = np.full(G, np.inf), np.full(G, -np.inf)
    lanes = np.full((count, G), np.nan)
    filler = np.zeros((count, G), dtype=np.int64)  # the lanelet whose centre filled each lane's grid point
    kept = on_chain | set(extra)
    unlaned = []  # lanelets that are road but no lane of the corridor's (see the clash below)
    # the chain's and the route's lanelets fill their lanes first
    for lid, lt in sorted(members.items(), key=lambda item: item[0] not in kept):
        prof = {}
        # the stretch of the frame this lanelet runs beside (its ends' projections, WINDOW_PAD
        # either side): its points are projected onto those segments only
        ends, _ = frame.project(np.asarray(lt.center_vertices, dtype=float)[[0, -1]])
        window = (float(ends.min()) - WINDOW_PAD, float(ends.max()) + WINDOW_PAD)
        for name in ("left", "right", "center"):
            s, e = frame.project(_densify(getattr(lt, f"{name}_vertices")), window)
            order = np.argsort(s)
            prof[name] = (s[order], e[order])
        s_lo = max(prof["left"][0][0], prof["right"][0][0])
        s_hi = min(prof["left"][0][-1], prof["right"][0][-1])
        # lanelets that meet end to end are projected a few cm apart: a lanelet's ends count
        # within END_TOL, holding its end values, so that the grid sees no false gap or step
        cover = (grid >= s_lo - END_TOL) & (grid <= s_hi + END_TOL)
        if not cover.any():
            continue
        g = grid[cover]
        e_left, e_right = np.interp(g, *prof["left"]), np.interp(g, *prof["right"])
        right[cover] = np.minimum(right[cover], e_right)
        left[cover] = np.maximum(left[cover], e_left)
        row = lanes[lane[lid]]
        centre = np.interp(g, *prof["center"])
        clash = ~np.isnan(row[cover]) & (np.abs(row[cover] - centre) > CLASH_TOL)
        if clash.any():  # two lanelets side by side drawn as one lane: a split the numbering cannot hold
            # a branch of a split beside the route (a new lane opening between two, a turn
            # pocket: its predecessor has two successors): its area stays road (the edges above),
            # its centre is no lane's. A plain lane (a merge's through lane) is not dropped so.
            branch = any(len(get(q).successor) > 1 for q in lt.predecessor if q in members)
            if lid not in kept and branch:
                unlaned.append(lid)
                continue
            other = int(filler[lane[lid], np.flatnonzero(cover)[clash][0]])
            raise ScenarioError(f"scenario {where}: lanelets {other} and {lid} lie side by side at s = "
                                f"{g[clash][0]:.1f} m but continue one lane (a merge, or a split or fork into "
                                "parallel lanes on the route): not supported")
        filler[lane[lid], cover] = np.where(np.isnan(row[cover]), lid, filler[lane[lid], cover])
        row[cover] = np.where(np.isnan(row[cover]), centre, row[cover])
    if not (np.all(np.isfinite(right)) and np.all(np.isfinite(left))):
        gap = grid[~(np.isfinite(right) & np.isfinite(left))]
        raise ScenarioError(f"scenario {where}: the route's lanelets leave a gap at s = {gap[0]:.1f} m of the frame")
    present = ~np.isnan(lanes)
    own = lanes.copy()
    for j in range(G):  # an absent lane takes its nearest present neighbour's centre
        here = np.flatnonzero(present[:, j])
        for i in np.flatnonzero(~present[:, j]):
            d = np.abs(here - i)
            near = here[d == d.min()]
            pick = near[0]
            if len(near) > 1:  # a tie, one lane each side: the one nearer where this lane last was
                seen = np.flatnonzero(present[i])
                last = own[i, seen[np.argmin(np.abs(seen - j))]] if len(seen) else own[pick, j]
                pick = near[np.argmin(np.abs(own[near, j] - last))]
            lanes[i, j] = lanes[pick, j]
    widths = [float(np.median(np.hypot(*(np.asarray(lt.left_vertices)[[0, -1]] - np.asarray(lt.right_vertices)[[0, -1]]).T)))
              for lt in members.values()]
    corridor = Corridor(grid, right, left, lanes, present)
    road = Road(frame.segments, float(np.median(widths)), count, frame.start, frame.heading, corridor)
    return road, lane, list(members.values()), sorted(unlaned)


# --- import: the scenario ----------------------------------------------------------------------
@dataclass(frozen=True)
class TrackedVehicle:
    """An obstacle vehicle that follows a recorded trajectory. s, lane and speed are its arc
    length, lane and speed at its first state (the lane-change rule reads the lane);
    times (n,) in enkmp steps, states (n, 4) [px, py, psi, v] with psi unwrapped. length and
    width: the footprint the collision constraint keeps the ego off; `shapes` (n, 2) [length,
    width] at each state where they vary (an uncertain pose: the file's occupancy rectangle of
    each state, of which length and width are the largest), else None."""

    s: float
    lane: int
    speed: float
    length: float
    width: float
    obstacle_id: int
    times: tuple
    states: tuple
    shapes: tuple | None = None
    obstacle_type: str = "car"  # the file's ObstacleType value ("car", "truck", "bus", "parkedVehicle", ...)

    def shape_at(self, k: int) -> tuple:
        """(length, width) of the footprint at step k: that of the last state at or before k
        (between two of the file's time steps, as `enkmp.verify._rectangle` holds the checker's
        rectangle there; CommonRoad itself tests whole steps only), or the constant one."""
        if self.shapes is None:
            return self.length, self.width
        i = int(np.searchsorted(np.asarray(self.times), float(k) + 1e-9, side="right")) - 1
        return tuple(self.shapes[min(max(i, 0), len(self.shapes) - 1)])

    def at(self, k) -> np.ndarray:
        """(..., 4) the state at step k (scalar or array); far away outside the trajectory."""
        k = np.asarray(k, dtype=float)
        t, x = np.asarray(self.times), np.asarray(self.states)
        out = np.stack([np.interp(k, t, x[:, i]) for i in range(4)], axis=-1)
        outside = (k < t[0] - 1e-9) | (k > t[-1] + 1e-9)
        far = np.array([ABSENT + 100.0 * self.obstacle_id % 1e5, ABSENT, 0.0, 0.0])
        return np.where(outside[..., None], far, out)


class _TrackTraffic:
    """The `scenarios.traffic.Traffic` interface over vehicles that follow recorded
    trajectories (`_Track.at`): true states, road coordinates and rates, and the same
    predictions (exact, or constant-velocity from the state at step k)."""

    predicted_states = Traffic.predicted_states  # uses only `states` and `dt`
    reactive = False  # recorded tracks do not react to the ego

    def __init__(self, tracks: tuple, road: Road, dt: float):
        self.tracks, self.road, self.dt = tuple(tracks), road, float(dt)

    def reset(self) -> None:
        """Nothing to restart: the tracks are functions of time."""

    def advance(self, k: int, x, ego_length: float, ego_width: float) -> None:
        """Nothing to do: the tracks are functions of time."""

    def __len__(self):
        return len(self.tracks)

    def states(self, k) -> np.ndarray:
        k = np.asarray(k, dtype=float)
        if not self.tracks:
            return np.zeros(k.shape + (0, 4))
        return np.stack([v.at(k) for v in self.tracks], axis=-2)

    def road_coordinates(self, k):
        """(s, n, ds/dt, dn/dt), four (..., M) arrays, from the states."""
        x = self.states(k)
        s, n = self.road.project(x[..., :2])
        _, th, kappa = self.road.frame(s)
        rel = x[..., 2] - th
        along = x[..., 3] * np.cos(rel)
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = np.where(np.abs(1 - kappa * n) > 1e-9, along / (1 - kappa * n), along)
        return s, n, ds, x[..., 3] * np.sin(rel)


class CommonRoadScenario(Scenario):
    """A `Scenario` read from a CommonRoad file: the road fitted to the route's lanelets, the
    obstacles following their trajectories (see the module docstring). `commonroad` holds the
    (Scenario, PlanningProblemSet) that commonroad-io read."""

    def __init__(self, config: dict, source: str, vehicles: tuple, x0: np.ndarray, commonroad=None, road=None):
        super().__init__(config, source, road)
        self.vehicles = tuple(vehicles)
        self.traffic = _TrackTraffic(self.vehicles, self.road, self.dt)
        self.vehicle_lengths = np.array([v.length for v in self.vehicles], dtype=float)
        self.vehicle_widths = np.array([v.width for v in self.vehicles], dtype=float)
        self._axes = np.array([superellipse_axes((self.ego_length + v.length) / 2, (self.ego_width + v.width) / 2, self.d_min)
                               for v in self.vehicles]).reshape(-1, 2)
        self.x0 = self.at_rest(x0)
        self.x0.setflags(write=False)
        self.commonroad = commonroad
        self._union = None  # the lanelets' union (`road_excess`), built when first needed

    def footprint_gaps(self, x, k) -> np.ndarray:
        """(M,) the footprint distances (m) from the ego at state x to each obstacle at step k, each
        obstacle with its footprint at k (`TrackedVehicle.shape_at`: an uncertain pose's own
        occupancy rectangle at that step, as CommonRoad's checker tests it; else its one shape)."""
        return np.array([rectangle_gap(x[:2], x[2], self.ego_length, self.ego_width, o[:2], o[2], *v.shape_at(k))
                         for o, v in zip(self.obstacles_at(k), self.vehicles)])

    def road_excess(self, x) -> float:
        """How far (m) the ego's footprint sticks out beyond the road, CommonRoad's road: the
        union of every lanelet of the file (`lanelet_union`), as its drivability checker
        reads it (`enkmp.verify`): the part of the footprint outside the union, by the larger
        of its farthest point from the union (its vertices, every 1 cm along its edges) and its
        width (2 area / perimeter of each outside part): an island under the car or a gore's
        tip between its corners has no point far from the union, and is off the road all the
        same. 0 on an off-route lanelet or the other carriageway; positive past the last
        lanelet and over a gap between lanelets that the corridor spans (its edges are the
        outermost lanelet bounds: the gore between an on-ramp and the main road on
        US101-22_1, which the corridor's figure missed). `Scenario.road_excess` is the
        corridor's figure, the road the planners are held to."""
        if self.commonroad is None:
            return super().road_excess(x)
        import shapely

        if self._union is None:
            self._union = lanelet_union(self.commonroad[0].lanelet_network)
            shapely.prepare(self._union)
        return outside_extent(self._union, self.corners(x))

    def speed_limit_ahead(self, s_ego: float, v_ego: float, horizon: int | None = None) -> float:
        """The lowest speed limit (m/s; ``commonroad.speed_limits``, the MAX_SPEED signs of the
        road's lanelets) from s_ego to where the ego gets within the horizon at v_ego (H dt
        v_ego ahead, H = `horizon`, default the scenario's): the reference slows for a lower
        limit before the ego reaches it. A tracking target, not a constraint: the planners
        may drive faster than their reference. inf where no limit applies."""
        H = self.horizon if horizon is None else horizon
        reach = s_ego + max(v_ego, 0.0) * H * self.dt
        caps = [v for lo, hi, v in self.config["commonroad"].get("speed_limits", ()) if lo <= reach and hi >= s_ego]
        return min(caps, default=math.inf)

    def reference_speed_at(self, k: int, s_ego: float, v_ego: float, horizon: int | None = None) -> float:
        """`goal_speed_at`, held to the speed limits ahead (`speed_limit_ahead` over `horizon`):
        the law before the goal's timing or velocity interval."""
        return min(self.goal_speed_at(k, s_ego, v_ego), self.speed_limit_ahead(s_ego, v_ego, horizon))

    def goal_speed_at(self, k: int, s_ego: float, v_ego: float) -> float:
        """Aiming at the goal (``commonroad.goal_arrival``), recomputed every step from where
        the ego is: its own speed v_ego where that brings it from s_ego into the inner half of
        the goal's region (its extent along the road, ``s_in`` .. ``s_out``, ARRIVAL_MARGIN of
        it off each end) within the inner half of the goal's time window (the same), else the nearest speed that does: an ego that fell behind (slowed by traffic, or
        tracking its speed loosely) catches up, one ahead waits. Among those speeds, the ones in
        the goal's velocity interval where some are (a constant speed over the horizon cannot
        both wait and arrive fast: timing comes first, and once the window is open every speed
        arrives in time, so the interval applies). Within the planning model's speed range and
        what full acceleration reaches by the latest arrival. In the region with the window
        open, its own speed within the goal's velocity interval. Once the goal is passed or
        its window has closed, or without a goal to aim at: ``ego.reference_speed``."""
        arrival = self.config["commonroad"].get("goal_arrival")
        if arrival is None:
            return self.reference_speed
        to_in, to_out = arrival["s_in"] - s_ego, arrival["s_out"] - s_ego
        if to_out <= 0 or k >= arrival["end"]:
            return self.reference_speed
        lo, hi = getattr(self.model, "ranges", {}).get("v", (0.0, SCHEMA_SPEED_MAX))
        if to_in <= 0 and k >= arrival["start"]:
            # in the region with the window open: the goal holds now if its other conditions do;
            # no arrival to aim at (a constant speed that stays in the region would be a crawl),
            # only the goal's velocity interval
            low, high = (arrival["low"], arrival["high"]) if arrival["low"] is not None else (lo, hi)
            return float(np.clip(np.clip(v_ego, low, high), lo, max(hi, lo)))
        # the inner half of the region too: an ego aimed at its edge stops on the edge (US101-like
        # goals with a one-step window, urban ones starting from standstill)
        inset = ARRIVAL_MARGIN * (arrival["s_out"] - arrival["s_in"])
        if to_out - inset > 0:  # past the inner half's end (still in the region) the region's own end counts
            to_in, to_out = to_in + inset, to_out - inset
        margin = ARRIVAL_MARGIN * (arrival["end"] - arrival["start"])
        # past the inner window's end, the rest of the window: a late ego is not asked to race
        # into the region within one step
        latest_step = arrival["end"] - margin - k if arrival["end"] - margin - k >= 1 else arrival["end"] - k
        latest = max(latest_step, 1.0) * self.dt
        earliest = max(arrival["start"] + margin - k, 1.0) * self.dt
        # at a constant speed v the ego is inside [s_in, s_out] at some time in [earliest, latest]
        # when v earliest <= to_out and v latest >= to_in
        slowest = max(to_in, 0.0) / latest
        fastest = max(to_out / earliest, slowest)
        if arrival["low"] is not None and max(slowest, arrival["low"]) <= min(fastest, arrival["high"]):
            slowest, fastest = max(slowest, arrival["low"]), min(fastest, arrival["high"])
        hi = min(hi, max(v_ego, 0.0) + float(self.u_max[0]) * latest)  # no faster than it can get by then
        return float(np.clip(np.clip(v_ego, slowest, fastest), lo, max(hi, lo)))

    def lane_offsets(self, lane, s_ref) -> np.ndarray:
        """The reference's lateral offsets: the lane centres, except that in the goal's lane
        the waypoints near the goal move over to the goal centre's offset (``goal_arrival``'s
        n; a recorded goal is a car-sized rectangle about where the recorded car was, which
        may lie 0.9 m off its lane's centre, more than the rectangle leaves either side), over
        GOAL_APPROACH m before the goal's region and back after it."""
        offsets = super().lane_offsets(lane, s_ref)
        arrival = self.config["commonroad"].get("goal_arrival")
        goal_lane = self.config["commonroad"].get("goal_lane")
        if arrival is None or goal_lane is None:
            return offsets
        s_ref = np.asarray(s_ref, dtype=float)
        before = np.clip((s_ref - (arrival["s_in"] - GOAL_APPROACH)) / GOAL_APPROACH, 0.0, 1.0)
        after = np.clip(1.0 - (s_ref - arrival["s_out"]) / GOAL_APPROACH, 0.0, 1.0)
        weight = np.minimum(before, after) * (np.asarray(lane) == goal_lane)
        return offsets + weight * (arrival["n"] - offsets)

    def obstacles_at(self, k) -> np.ndarray:
        """(..., M, 4) obstacle states [px, py, psi, v] at step k (scalar or array)."""
        return self.traffic.states(k)

    def obstacle_arc(self, k) -> np.ndarray:
        """(..., M) each obstacle's arc length along the fitted road at step k."""
        return self.traffic.road_coordinates(k)[0]


def sidecar_of(path) -> Path:
    path = Path(path)
    return path.with_name(path.name[: -len(path.suffix)] + SIDECAR_SUFFIX) if path.suffix else Path(str(path) + SIDECAR_SUFFIX)


def _sidecar(path: Path) -> dict:
    side = sidecar_of(path)
    if not side.is_file():
        return {}
    try:
        raw = tomllib.loads(side.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"scenario {side}: not valid TOML ({exc})") from None
    for field in ("road", "obstacles"):
        if field in raw:
            raise ScenarioError(f"scenario {side}: field {field} comes from the CommonRoad file and cannot be set here")
    for field in ("s", "lane", "speed"):
        if field in raw.get("ego", {}):
            raise ScenarioError(f"scenario {side}: field ego.{field} comes from the CommonRoad file's planning problem")
    return raw


def _rectangle_of(obstacle, kind: str, where: str):
    """The obstacle's shape, a centred rectangle, or a ScenarioError naming it."""
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape

    shape = obstacle.obstacle_shape
    if not isinstance(shape, RectObstacleShape) or shape.origin_x_shift != 0:
        raise ScenarioError(f"scenario {where}: {kind} {obstacle.obstacle_id} has shape {type(shape).__name__}; "
                            "only centred rectangles are supported")
    return shape


def _exact(value):
    """(value, uncertain): a state's exact value, or the middle of an uncertain one: an
    interval's midpoint, a region's (a rectangle, circle or polygon of possible positions) centre."""
    if hasattr(value, "start") and hasattr(value, "end"):
        return (float(value.start) + float(value.end)) / 2, True
    if hasattr(value, "center"):
        return _point(value.center), True
    return value, False


def _obstacle_tracks(cr, road: Road, dt: float, t0: int, where: str, uncertain: list | None = None) -> list:
    """The file's dynamic obstacles, then its static ones, each by ID (`checked_obstacles`), as
    `TrackedVehicle`s on enkmp's clock: file time step j is enkmp step (j - t0) * cr.dt / dt
    (t0: the planning problem's initial time step). States before t0 are not read; an
    obstacle whose trajectory ends before t0 never shows and is left out. A static obstacle
    (a centred rectangle) stands still at its pose from step 0 on, speed 0, for ever: the
    collision constraint keeps the ego off it as off any vehicle. A state given with uncertainty
    (positions as regions, orientation or velocity as intervals: BMW's A9 recordings) counts at
    its middle (`_exact`), and an obstacle with an uncertain position or orientation takes as its
    footprint the largest of the file's occupancy rectangles for its states (commonroad-io's
    bounding rectangle of the state set, what CommonRoad's checker tests); such obstacles' IDs
    are appended to `uncertain`."""
    tracks = []
    for ob in sorted(cr.static_obstacles, key=lambda o: o.obstacle_id):
        shape = _rectangle_of(ob, "static obstacle", where)
        st = ob.initial_state
        x = np.array([*np.asarray(st.position, dtype=float), float(st.orientation), 0.0])
        s0, e0 = road.project(x[:2])
        tracks.append(TrackedVehicle(s=float(s0), lane=int(road.lane_at(s0, e0)), speed=0.0, length=float(shape.length),
                                     width=float(shape.width), obstacle_id=int(ob.obstacle_id), times=(0.0, STANDING),
                                     states=(tuple(x.tolist()), tuple(x.tolist())), obstacle_type=ob.obstacle_type.value))
    statics = tracks
    tracks = []
    for ob in sorted(cr.dynamic_obstacles, key=lambda o: o.obstacle_id):
        shape = _rectangle_of(ob, "obstacle", where)
        states = [ob.initial_state]
        if ob.prediction is not None:
            if not hasattr(ob.prediction, "trajectory"):
                raise ScenarioError(f"scenario {where}: obstacle {ob.obstacle_id} has a set-based prediction, not a trajectory")
            states += list(ob.prediction.trajectory.state_list)
        states = [st for st in states if st.time_step >= t0]
        if not states:
            continue
        steps = np.array([st.time_step for st in states], dtype=float)
        vel = [getattr(st, "velocity", None) for st in states]
        if any(v is None for v in vel):
            raise ScenarioError(f"scenario {where}: obstacle {ob.obstacle_id} has states without a velocity")
        exact = [[_exact(getattr(st, name)) for name in ("position", "orientation", "velocity")] for st in states]
        if uncertain is not None and any(flag for row in exact for _, flag in row):
            uncertain.append(int(ob.obstacle_id))
        pos = np.array([np.asarray(row[0][0], dtype=float) for row in exact])
        psi = np.unwrap([float(row[1][0]) for row in exact])
        vel = [row[2][0] for row in exact]
        length, width, shapes = float(shape.length), float(shape.width), None
        if any(flag for row in exact for _, flag in row[:2]):
            # an uncertain pose occupies more than the car's own shape: commonroad-io's occupancy of
            # the state set (the rectangle bounding the shape over every position and orientation
            # in the intervals), which CommonRoad's checker tests. The collision constraint takes
            # one rectangle per obstacle, the largest of those occupancies at each step's centre
            # (never smaller than the checker's); a run's collisions are judged on each step's own
            # (`shapes`, `CommonRoadScenario.footprint_gaps`), as the checker judges them
            occupied = [ob.occupancy_at_time(int(st.time_step)) for st in states]
            if not all(hasattr(o, "rect_center") for o in occupied):
                raise ScenarioError(f"scenario {where}: obstacle {ob.obstacle_id} has uncertain states whose occupancy is "
                                    "no rectangle; only rectangular occupancies are supported")
            pos = np.array([_point(o.rect_center) for o in occupied])
            psi = np.unwrap([float(o.orientation) for o in occupied])
            shapes = tuple((float(o.length), float(o.width)) for o in occupied)
            length = max(length, *(a for a, _ in shapes))
            width = max(width, *(b for _, b in shapes))
        x = np.column_stack([pos, psi, np.asarray(vel, dtype=float)])
        s0, e0 = road.project(x[0, :2])
        lane = int(road.lane_at(s0, e0))
        tracks.append(TrackedVehicle(s=float(s0), lane=lane, speed=float(x[0, 3]), length=length,
                                     width=width, obstacle_id=int(ob.obstacle_id),
                                     times=tuple(((steps - t0) * cr.dt / dt).tolist()), states=tuple(map(tuple, x.tolist())),
                                     shapes=shapes, obstacle_type=ob.obstacle_type.value))
    return tracks + statics


def _listed(items, most: int = 8) -> str:
    """Up to `most` items, comma-separated, and how many more."""
    items = list(items)
    return ", ".join(map(str, items[:most])) + (f" and {len(items) - most} more" if len(items) > most else "")


def unhonoured(cr, problems, problem_id: int, sections, honoured=()) -> list[str]:
    """What the CommonRoad file holds that an enkmp scenario cannot honour, one sentence each
    (`load_commonroad` warns with each): other planning problems, traffic lights, traffic signs
    other than `honoured` (the IDs of the speed limits read, `speed_limits`), stop lines, solid markings between the route's lanes, obstacles that are not road vehicles,
    environment and phantom obstacles, lanelets off the route."""
    out = []
    network = cr.lanelet_network
    route = [lt for sec in sections for lt in sec]
    others = sorted(set(problems.planning_problem_dict) - {problem_id})
    if others:
        out.append(f"planning problems {_listed(others)} are ignored: enkmp plans for planning problem {problem_id} "
                   "(the lowest ID)")
    if network.traffic_lights:
        out.append(f"traffic lights {_listed(sorted(t.traffic_light_id for t in network.traffic_lights))} are ignored: "
                   "enkmp stops for no light")
    if network.traffic_signs:
        def unread(sign):  # its elements but the speed limit, where that was read
            return [e for e in sign.traffic_sign_elements
                    if not (sign.traffic_sign_id in set(honoured) and e.traffic_sign_element_id.name == "MAX_SPEED")]

        def named(sign):
            return " ".join(" ".join([e.traffic_sign_element_id.name, ",".join(e.additional_values)]).strip()
                            for e in unread(sign))

        signs = [f"{t.traffic_sign_id} ({named(t)})" for t in sorted(network.traffic_signs, key=lambda t: t.traffic_sign_id)
                 if unread(t)]
        if signs:
            out.append(f"traffic signs {_listed(signs)} are ignored: enkmp obeys no sign but a speed limit on the "
                       "corridor's lanelets")
    stops = [lt.lanelet_id for lt in route if lt.stop_line is not None]
    if stops:
        out.append(f"stop lines on lanelets {_listed(stops)} are ignored: enkmp does not stop")
    ids = {lt.lanelet_id: lt for lt in route}
    pairs = [(lt, ids[lt.adj_left]) for lt in route if lt.adj_left in ids and lt.adj_left_same_direction]
    solid = [f"{right.lanelet_id}|{left.lanelet_id}" for right, left in pairs
             if any(m is not None and "solid" in m.value
                    for m in (right.line_marking_left_vertices, left.line_marking_right_vertices))]
    if solid:
        out.append(f"solid lane markings between lanelets {_listed(solid)} are ignored: enkmp changes lanes across them")
    odd = [f"{ob.obstacle_id} ({ob.obstacle_type.value})"
           for ob in sorted(cr.dynamic_obstacles, key=lambda o: o.obstacle_id) + sorted(cr.static_obstacles, key=lambda o: o.obstacle_id)
           if ob.obstacle_type not in _vehicle_types()]
    if odd:
        out.append(f"obstacles {_listed(odd)} are not road vehicles: enkmp treats each as a vehicle "
                   "(its rectangle following its trajectory)")
    for kind in ("environment_obstacle", "phantom_obstacle"):
        ignored = getattr(cr, kind, None) or []
        if ignored:
            out.append(f"{kind.replace('_', ' ')}s {_listed(sorted(o.obstacle_id for o in ignored))} are ignored")
    off = {lt.lanelet_id for lt in network.lanelets} - {lt.lanelet_id for lt in route}
    if off:
        out.append(f"lanelets {_listed(sorted(off))} are off the route and are no road to enkmp "
                   "(enkmp verify's checker counts every lanelet as road)")
    return out


SLIVER = 0.05  # m: holes in the lanelets' union narrower than this are slivers between neighbours (`lanelet_union`)
ROAD_BUFFER = 5e-5  # m: the lanelets' union grown by this, as the drivability checker's road is (enkmp.verify)


def lanelet_union(network):
    """The union of every lanelet of `network` (shapely), without the slivers between
    neighbours: recorded maps draw each lanelet's bounds apart, so neighbouring lanes overlap
    and leave slivers between them (USA_US101-11_4: 79 holes, at most 4 mm wide), where a car
    in the middle of the road would be "off road". Holes narrower than SLIVER (by 2 area /
    perimeter) are filled; what is left is the road's outline and its real holes (islands
    between carriageways). Then grown by ROAD_BUFFER, as the checker's road is
    (`commonroad_dc`'s lane_polygons_postprocess): that closes the hairline cracks between
    neighbours that are open at one end (no hole, 1e-8 to 4e-5 m wide on Lanker-1_3 and
    US101-22_1), where a car would stick out by nanometres. `enkmp.verify` builds the
    checker's road the same way."""
    import shapely

    union = bare_lanelet_union(lanelet_outlines(network))
    slivers = sliver_holes(union)
    return (shapely.union_all([union, *slivers]) if slivers else union).buffer(ROAD_BUFFER)


def bare_lanelet_union(outlines):
    """The union of the lanelet outlines (`lanelet_outlines`) as they are, slivers and all."""
    import shapely

    return shapely.union_all([shapely.Polygon(o).buffer(0) for o in outlines])


def lanelet_outlines(network) -> list:
    """Each lanelet's outline (n, 2): its right bound, then its left bound backwards."""
    return [np.vstack([lt.right_vertices, lt.left_vertices[::-1]]) for lt in network.lanelets]


def sliver_holes(union) -> list:
    """The holes of a shapely (multi)polygon narrower than SLIVER (2 area / perimeter), as polygons."""
    import shapely

    holes = [shapely.Polygon(h) for part in getattr(union, "geoms", [union]) for h in getattr(part, "interiors", [])]
    return [h for h in holes if 2 * h.area / max(h.length, 1e-12) < SLIVER]


def outside_extent(region, corners) -> float:
    """How far (m) the polygon with `corners` (n, 2) lies outside the shapely `region`: 0 when
    inside, else the larger of the outside parts' farthest point from the region (vertices,
    and every 1 cm along the edges) and their width (2 area / perimeter), so that a hole or
    a notch under the polygon whose points all touch the region still counts."""
    import shapely

    outside = shapely.Polygon(np.asarray(corners, dtype=float)).difference(region)
    parts = [p for p in getattr(outside, "geoms", [outside]) if not p.is_empty and p.area > 0.0]
    if not parts:
        return 0.0
    points = shapely.points(np.vstack([shapely.get_coordinates(shapely.segmentize(p, 0.01)) for p in parts]))
    far = float(shapely.distance(region, points).max())
    return max(far, max(2.0 * p.area / p.length for p in parts))


def speed_limits(cr, lanelet_ids, road) -> tuple[list, list, list]:
    """The MAX_SPEED signs on the given lanelets (the road's, same direction as the ego) as
    commonroad-io's `TrafficSignInterpreter` reads them (m/s, each lanelet's lowest; a sign
    holds on the whole lanelet that references it, from its start, and on no successor): a
    list of [s_from, s_to, v_max] over the arc length from its centre line's first to its
    last point on `road`, sorted; the IDs of the signs read (their MAX_SPEED elements); and
    the lanelets whose limit could not be placed on the frame (their ends' span unlike their
    length: one that bends away from the road). All empty when the scenario's country has
    no sign catalogue in commonroad-io."""
    from commonroad.scenario.traffic_sign import SupportedTrafficSignCountry
    from commonroad.scenario.traffic_sign_interpreter import TrafficSignInterpreter

    network = cr.lanelet_network
    try:
        interpreter = TrafficSignInterpreter(SupportedTrafficSignCountry(cr.scenario_id.country_id), network)
    except ValueError:
        return [], [], []
    limits, signs, unplaced = [], [], []
    for i in sorted(set(lanelet_ids)):
        lanelet = network.find_lanelet_by_id(i)
        v = interpreter.speed_limit(frozenset({i}))
        if v is None:
            continue
        centre = np.asarray(lanelet.center_vertices, dtype=float)
        ends, _ = road.project(centre[[0, -1]])
        length = float(np.sum(np.linalg.norm(np.diff(centre, axis=0), axis=1)))
        if not 0.5 * length <= ends[1] - ends[0] <= 1.5 * length + 1.0:
            unplaced.append(i)  # runs against the frame, or bends away from it (a ramp leaving the road)
            continue
        limits.append([float(ends[0]), float(ends[1]), float(v)])
        signs += [t for t in lanelet.traffic_signs
                  if any(e.traffic_sign_element_id == interpreter.traffic_sign_ids.MAX_SPEED
                         for e in network.find_traffic_sign_by_id(t).traffic_sign_elements)]
    return sorted(limits), sorted(set(signs)), unplaced


def _vehicle_types() -> frozenset:
    from commonroad.scenario.obstacle import ObstacleType as T

    return frozenset({T.CAR, T.TRUCK, T.BUS, T.TAXI, T.PRIORITY_VEHICLE, T.MOTORCYCLE, T.BICYCLE, T.PARKED_VEHICLE})


def _lanelet_heading(lanelet, point) -> float:
    """The heading of the lanelet's centre line at its vertex nearest the point."""
    c = np.asarray(lanelet.center_vertices, dtype=float)
    i = int(np.clip(np.argmin(np.hypot(*(c - point).T)), 0, len(c) - 2))
    d = c[i + 1] - c[i]
    return math.atan2(d[1], d[0])


def _equal_widths(sections, tol: float) -> bool:
    """Whether every lanelet of the sections has one width, the same for all, within tol: the
    road a fit of equal lanes can hold (checked before the fit, which takes long to fail)."""
    widths = np.concatenate([np.hypot(*(np.asarray(lt.left_vertices) - np.asarray(lt.right_vertices)).T)
                             for sec in sections for lt in sec
                             if len(lt.left_vertices) == len(lt.right_vertices)] or [np.array([np.nan])])
    return bool(np.all(np.isfinite(widths)) and widths.max() - widths.min() <= 2 * tol)


def _fitted_road(sections, tol: float, where: str):
    """The road of equal lanes fitted to the sections (`fit_pieces`), every lanelet bound within
    tol of where it puts it; None when no such road holds them."""
    lanes = len(sections[0])
    fit = fit_pieces(np.vstack([_centre(sec) for sec in sections]), tol)
    if fit is None:
        return None
    start, heading, pieces = fit
    radii = [0.0 if abs(k) < 1e-9 else 1.0 / k for _, k in pieces]
    if any(r != 0 and abs(r) < 10 for r in radii):
        return None
    widths = [np.median(np.hypot(*(np.asarray(lt.left_vertices)[[0, -1]] - np.asarray(lt.right_vertices)[[0, -1]]).T))
              for sec in sections for lt in sec]
    lane_width = float(np.mean(widths))
    segments = tuple((float(L), float(r)) for (L, _), r in zip(pieces, radii))
    road = Road(segments, lane_width, lanes, (float(start[0]), float(start[1])), float(heading))
    for sec in sections:
        for i, lt in enumerate(sec):
            c = float(road.lane_offset(i))
            for name, off in (("left", c + lane_width / 2), ("right", c - lane_width / 2), ("center", c)):
                _, e = road.project(np.asarray(getattr(lt, f"{name}_vertices")))
                if float(np.max(np.abs(e - off))) > tol:
                    return None
    return road


def _road_digest(road) -> str:
    """sha256 of the road's centre line and corridor arrays (what the config's fields do not hold)."""
    h = hashlib.sha256(np.asarray(road.segments, dtype=float).tobytes())
    if road.corridor is not None:
        for a in (road.corridor.grid, road.corridor.right, road.corridor.left, road.corridor.lanes):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _start_margin(tracks, x0, config):
    """The largest margin d_min (m, at most the configured one) that the ego at x0 keeps at
    step 0 under the collision constraint (eq. 3, its superellipses) from every obstacle
    present then, by bisection; None when no obstacle is present."""
    from .constraints import CollisionConstraint

    e = config["ego"]
    present = [(v, o) for v in tracks for o in [v.at(0.0)] if abs(o[0]) < ABSENT / 2]
    if not present:
        return None
    poses = np.array([[o[:3] for _, o in present]])

    def keeps(d):
        axes = np.array([superellipse_axes((e["length"] + v.length) / 2, (e["width"] + v.width) / 2, d)
                         for v, _ in present])
        return float(np.max(CollisionConstraint(poses, axes)(x0, np.zeros(2), 0))) <= 0.0

    lo, hi = 0.0, float(config["safety"]["d_min"])
    if keeps(hi):
        return hi
    if not keeps(lo):
        return 0.0
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if keeps(mid) else (lo, mid)
    return lo


def _goal_interval(problem):
    """(low, high) of the first goal state's velocity interval (m/s), or None."""
    for state in problem.goal.state_list:
        v = getattr(state, "velocity", None)
        if v is not None and hasattr(v, "start"):
            return float(v.start), float(v.end)
    return None


def _goal_target(problem, road, x0, t0: int, file_dt: float, dt: float, half_length: float = 0.0, decel: float = 5.0):
    """(speed, lane, arrival) the goal asks of the reference: for the first goal state with a
    position (goal states are alternatives), the lane its centre lies in (among the lanes
    present there; None off the corridor) and the constant speed that brings the ego from x0 to
    it at the middle of its time window (on a corridor; on a fitted road within its velocity
    interval); without a position, the speed in its velocity interval nearest the initial one,
    else the initial speed, and on a corridor no faster than keeps the ego's front
    (`half_length` ahead of its centre) on the lanelets until the window opens, braking at
    `decel` (m/s^2) to that speed (None lane: the
    ego keeps its own). arrival: {"s", "n", "s_in", "s_out", "start", "end", "low", "high"}, the
    goal centre's arc length and lateral offset, its region's extent along the road, its window
    in enkmp steps and its velocity interval (None, None without one), for
    `CommonRoadScenario.reference_speed_at`; None without a position and a window."""
    v0 = float(x0[3])
    s_ego, _ = road.project(np.asarray(x0[:2], dtype=float))
    interval = _goal_interval(problem)
    for state in problem.goal.state_list:
        centres, window = _goal_centres(state), getattr(state, "time_step", None)
        if not centres:
            continue
        s_goal, e_goal = road.project(centres[0])
        lane = None
        if road.corridor is not None and road.end_excess(s_goal) == 0:
            right, left = road.bounds(s_goal)
            if right < e_goal < left:
                lane = int(road.lane_at(s_goal, e_goal))
        speed, arrival = v0, None
        if hasattr(window, "start"):
            start, end = ((window.start - t0) * file_dt / dt, (window.end - t0) * file_dt / dt)
            middle = (start + end) / 2
            if middle > 0 and s_goal > s_ego:
                speed = float(s_goal - s_ego) / (middle * dt)
                low, high = interval if interval is not None else (None, None)
                # the whole region along the road: a 2.3 m rectangle passed at 18 m/s (1.8 m a step)
                # holds at least one step's state only if none of it is cut away
                s_in, s_out = _goal_extent(state, road) or (float(s_goal), float(s_goal))
                arrival = {"s": float(s_goal), "n": float(e_goal), "s_in": s_in, "s_out": s_out, "start": float(start),
                           "end": float(end), "low": low, "high": high}
        if interval is not None and (road.corridor is None or arrival is None):
            speed = float(np.clip(speed, *interval))
        return speed, lane, arrival
    speed = float(np.clip(v0, *interval)) if interval is not None else v0
    opens = [state.time_step.start for state in problem.goal.state_list if hasattr(getattr(state, "time_step", None), "start")]
    if road.corridor is not None and opens and min(opens) > t0:
        # the room left to the last lanelet's end less what slowing to the speed takes (re-anchored at
        # the ego every step, the reference never wins that distance back) and END_ROOM
        room = float(road.corridor.grid[-1] - half_length - END_ROOM - s_ego)
        capped = speed
        for _ in range(3):  # the braking distance depends on the speed: a few fixed-point steps
            braking = max(v0 - capped, 0.0) ** 2 / (2.0 * decel)
            capped = min(speed, max(room - braking, 0.0) / ((min(opens) - t0) * file_dt))
        speed = capped
    return speed, None, None


def _goal_end(problem):
    """The last file time step of the goal's time window, or None when it has none."""
    ends = [state.time_step.end for state in problem.goal.state_list
            if hasattr(getattr(state, "time_step", None), "end")]
    return int(max(ends)) if ends else None


def load_commonroad(path, tol: float = FIT_TOL) -> CommonRoadScenario:
    """A road-following CommonRoad XML file as an enkmp scenario (see the module docstring)."""
    require()
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ScenarioError(f"scenario {where}: no such CommonRoad file")
    data = path.read_bytes()
    try:
        cr, problems = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # noqa: BLE001 - commonroad-io raises many kinds; each is a bad file
        raise ScenarioError(f"scenario {where}: not a readable CommonRoad file ({type(exc).__name__}: {exc})") from None
    if not problems.planning_problem_dict:
        raise ScenarioError(f"scenario {where}: has no planning problem")
    problem_id = min(problems.planning_problem_dict)
    problem = problems.planning_problem_dict[problem_id]
    init = problem.initial_state
    t0 = int(init.time_step)
    x0 = np.array([*np.asarray(init.position, dtype=float), float(init.orientation), float(init.velocity)])
    network = cr.lanelet_network
    found = network.find_lanelet_by_position([x0[:2]])[0]
    if not found:
        raise ScenarioError(f"scenario {where}: the initial position {x0[:2].tolist()} lies on no lanelet")
    start_id = min(found, key=lambda i: abs(math.remainder(_lanelet_heading(network.find_lanelet_by_id(i), x0[:2]) - x0[2],
                                                          2 * math.pi)))
    road, sections, frame, unlaned = None, None, "fitted", []
    try:
        sections = _route(network, start_id, where)
    except ScenarioError:
        sections = None  # not a road of equal parallel lanes: the corridor below takes it
    if sections is not None and _equal_widths(sections, tol):
        road = _fitted_road(sections, tol, where)
    if road is None:
        chain, route = lanelet_route(network, start_id, _goal_lanelets(network, problem), where)
        road, lane_of, members, unlaned = corridor_road(network, chain, where, extra=route)
        sections, frame = [members], "corridor"
    lanes, lane_width = road.lanes, road.lane_width
    s_ego, e_ego = road.project(x0[:2])
    if frame == "corridor" and s_ego < 0:  # the frame (the goal's lane, see lanelet_route) begins ahead of the ego
        raise ScenarioError(f"scenario {where}: the route's frame begins {-float(s_ego):.1f} m ahead of the ego's start "
                            "(the goal's lane begins after it): not supported")
    ego_lane = int(road.lane_at(s_ego, e_ego))
    start, heading = road.start, road.heading
    segments = [[float(L), float(r)] for L, r in road.segments]
    side = _sidecar(path)
    raw = copy.deepcopy(side)
    raw.setdefault("name", path.name[: -len(path.suffix)] if path.suffix else path.name)
    raw["road"] = {"lane_width": lane_width, "lanes": lanes, "start": [float(start[0]), float(start[1])],
                   "heading": float(np.clip(heading, -2 * math.pi, 2 * math.pi)), "segments": segments}
    raw["ego"] = dict(side.get("ego", {}), s=max(0.0, float(s_ego)), lane=ego_lane, speed=float(x0[3]))
    goal_speed, goal_lane, arrival = _goal_target(problem, road, x0, t0, float(cr.dt), raw.get("dt", SCHEMA[""]["dt"][0]),
                                                  raw["ego"].get("length", SCHEMA["ego"]["length"][0]) / 2,
                                                  abs(raw.get("bounds", {}).get("u_min", SCHEMA["bounds"]["u_min"][0])[0]))
    if frame != "corridor":  # a fitted road (exports, hand-made files): only a goal velocity sets the speed
        goal_lane, arrival = None, None
        goal_speed = goal_speed if _goal_interval(problem) is not None else None
    if "reference_speed" in raw["ego"]:  # a sidecar's reference speed is kept as it is
        arrival = None
    elif goal_speed is not None:
        # within the shipped network's speed range when it plans (the scenario refuses a speed outside)
        top = min(SCHEMA_SPEED_MAX, DEFAULT_RANGES["v"][1]) if raw.get("model", SCHEMA[""]["model"][0]) == "nn" else SCHEMA_SPEED_MAX
        raw["ego"]["reference_speed"] = float(np.clip(goal_speed, 0.0, top))
    if frame == "corridor" and "lane_change" not in side:
        # keep the lane the ego starts in, pass on the left (or the right from the leftmost lane)
        home = ego_lane if goal_lane is None else goal_lane  # the goal's lane, where it names one
        raw["lane_change"] = {"home_lane": home, "passing_lane": home + 1 if home + 1 < lanes else max(home - 1, 0)}
    raw["obstacles"] = []
    dt = raw.get("dt", SCHEMA[""]["dt"][0])
    v_ref = raw["ego"].get("reference_speed", SCHEMA["ego"]["reference_speed"][0])
    H = raw.get("horizon", SCHEMA[""]["horizon"][0])
    if "steps" not in side:
        goal_end = _goal_end(problem)
        limit = SCHEMA[""]["steps"][0] if goal_end is None else max(1, int(math.floor((goal_end - t0) * cr.dt / dt + 1e-9)))
        if frame == "corridor":
            # to the goal's last time step, or until the ego at the reference speed would reach
            # the end of the lanelets; the reference may look beyond it (the frame goes on below)
            half = raw["ego"].get("length", SCHEMA["ego"]["length"][0]) / 2  # the front stays on the last lanelet
            room = (int(math.floor((road.corridor.grid[-1] - half - raw["ego"]["s"]) / (v_ref * dt) + 1e-9))
                    if v_ref * dt > 0 else 10**6)
        else:  # the fitted road: the reference, H steps ahead of the ego, stays on it
            room = int(math.floor((road.length - raw["ego"]["s"]) / (v_ref * dt) + 1e-9)) - H if v_ref * dt > 0 else 10**6
        if room < 1:
            raise ScenarioError(f"scenario {where}: the route ({road.length:.1f} m) is too short for horizon {H} "
                                f"at reference speed {v_ref} m/s")
        raw["steps"] = min(limit, room)
    if frame == "corridor":
        # The frame continues straight past the last lanelet by what the reference needs (H steps
        # at the reference speed after the last step): geometry to plan in, not road (the
        # corridor ends where the lanelets do, and past it is off the road).
        need = raw["ego"]["s"] + v_ref * dt * (raw["steps"] + H) + 1.0
        if road.length < need:
            road = Road(road.segments + ((need - road.length, 0.0),), road.lane_width, road.lanes, road.start,
                        road.heading, road.corridor)
            raw["road"]["segments"] = [[float(L), float(r)] for L, r in road.segments]
    config = parse(raw, where)
    uncertain = []
    tracks = _obstacle_tracks(cr, road, config["dt"], t0, where, uncertain)
    start_margin = _start_margin(tracks, x0, config)
    margin_from_start = None
    if "d_min" not in side.get("safety", {}) and start_margin is not None and start_margin < config["safety"]["d_min"]:
        # Recorded drivers keep gaps below the default margin: a start that breaks the margin
        # makes every planner's first plans infeasible by construction (the scenario's fault,
        # not the planner's), so the margin is half of what the recording allows at the start.
        margin_from_start = round(START_MARGIN * start_margin, 3)
        raw.setdefault("safety", {})["d_min"] = margin_from_start
        config = parse(raw, where)
    limits, read, unplaced = speed_limits(cr, [lt.lanelet_id for sec in sections for lt in sec], road)
    notes = unhonoured(cr, problems, problem_id, sections, read)
    if unplaced:
        notes.append(f"the speed limits of lanelets {_listed(unplaced)} are ignored: their centre lines do not run "
                     "along the road's frame (they bend away from it)")
    if frame == "corridor" and goal_lane is None and any(_goal_centres(st) for st in problem.goal.state_list):
        notes.append("the goal's position lies outside the route's corridor (no lane holds its centre): the ego "
                     "keeps the lane it starts in (or the sidecar's [lane_change]), and the goal may be out of its reach")
    if uncertain:
        notes.append(f"obstacles {_listed(uncertain)} have uncertain states (positions as regions, orientations or "
                     "velocities as intervals): enkmp predicts and constrains each at the region's centre and the "
                     "interval's middle, with the largest of its occupancy rectangles over its states as its "
                     "shape (the set's bounding rectangle, which CommonRoad's checker tests)")
    if unlaned:
        notes.append(f"lanelets {_listed(unlaned)} split off a lane beside the route (a lane that opens between two, a "
                     "turn pocket): they are road to enkmp, but no lane of its corridor, and no reference follows them")
    if margin_from_start is not None:
        notes.append(f"the safety margin d_min is {margin_from_start:g} m, not {SCHEMA['safety']['d_min'][0]:g} m, for the "
                     f"whole episode and every obstacle: the recorded start keeps at most {start_margin:.3f} m under the "
                     f"collision constraint, and enkmp gives half of that (a sidecar's safety.d_min overrides it)")
    for note in notes:
        warnings.warn(f"scenario {where}: {note}", CommonRoadWarning, stacklevel=3)
    config["commonroad"] = {
        "sha256": hashlib.sha256(data).hexdigest(), "fit_tolerance_m": tol,
        "sidecar_sha256": hashlib.sha256(sidecar_of(path).read_bytes()).hexdigest() if side else None,
        "benchmark_id": str(cr.scenario_id), "planning_problem_id": int(problem_id), "dt": float(cr.dt),
        "road": frame, "road_sha256": _road_digest(road), "goal_lane": goal_lane, "start_margin_m": start_margin, "d_min_from_start": margin_from_start, "goal_speed": goal_speed, "goal_arrival": arrival,
        "goal_end_step": _goal_end(problem), "speed_limits": limits,
        "initial_time_step": t0, "warnings": notes,
        "x0": x0.tolist(), "obstacles": [{"id": v.obstacle_id, "type": v.obstacle_type, "length": v.length, "width": v.width,
                                          "first_step": v.times[0], "last_step": v.times[-1]} for v in tracks]}
    return CommonRoadScenario(config, where, tracks, x0, (cr, problems), road=road)
