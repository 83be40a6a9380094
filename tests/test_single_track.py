"""The dynamic plant: commonroad-vehicle-models' single-track model behind a rate-limited
steering actuator (scenarios.single_track), and scenarios that use it."""
import copy
import math

import numpy as np
import pytest

pytest.importorskip("vehiclemodels")

import enkmp  # noqa: E402
import scenarios  # noqa: E402
import solvers  # noqa: E402
from scenarios.single_track import SingleTrackPlant  # noqa: E402


@pytest.fixture(scope="module")
def plant():
    return SingleTrackPlant(vehicle=2, dt=0.1)


def drive(plant, x, commands):
    plant.reset()
    out = [np.asarray(x, dtype=float)]
    for u in commands:
        out.append(plant.step(out[-1], u))
    return np.array(out)


def test_parameters_are_the_bmw_320i(plant):
    assert (plant.lf, plant.lr) == pytest.approx((1.156, 1.422), abs=1e-3)
    assert plant.steer_rate_max == 0.4 and plant.params.m == pytest.approx(1093.3, abs=0.1)


def test_the_actuator_turns_the_wheels_at_its_rate_limit(plant):
    states = drive(plant, [0.0, 0.0, 0.0, 10.0], [[0.0, 0.2]] * 3)
    assert plant.hidden[0] == pytest.approx(3 * 0.04)  # 0.04 rad per 0.1 s, not the 0.2 commanded
    drive(plant, [0.0, 0.0, 0.0, 10.0], [[0.0, 0.2]] * 6)
    assert plant.hidden[0] == pytest.approx(0.2)  # reached after 0.5 s, then held
    assert np.all(np.diff(states[:, 2]) > 0)  # a left command turns it left


def test_steady_cornering_matches_the_kinematic_yaw_rate_at_low_lateral_acceleration(plant):
    v, delta = 10.0, 0.01  # ~0.4 m/s^2: the tyres barely slip
    drive(plant, [0.0, 0.0, 0.0, v], [[0.0, delta]] * 40)
    kinematic = v * math.tan(delta) / (plant.lf + plant.lr)
    assert plant.hidden[1] == pytest.approx(kinematic, rel=0.05)


def test_the_yaw_rate_lags_the_kinematic_one_after_a_steering_step(plant):
    """The tyres must build up slip before the car yaws: half a second after the wheels reach
    their angle the yaw rate is still below the kinematic one (which follows delta at once)."""
    v = 20.0
    drive(plant, [0.0, 0.0, 0.0, v], [[0.0, 0.04]] * 1)
    kinematic = v * math.tan(0.04) / (plant.lf + plant.lr)
    assert plant.hidden[0] == pytest.approx(0.04) and 0.0 < plant.hidden[1] < 0.8 * kinematic


def test_hidden_states_carry_over_and_restart_on_another_state(plant):
    x = drive(plant, [0.0, 0.0, 0.0, 10.0], [[0.0, 0.2]] * 3)[-1]
    carried = plant.step(x, [0.0, 0.2])
    assert plant.hidden[0] == pytest.approx(0.16)
    plant.step(x + np.array([1.0, 0.0, 0.0, 0.0]), [0.0, 0.2])  # not the state it returned: from rest
    assert plant.hidden[0] == pytest.approx(0.04)
    assert not np.allclose(carried[:2] + [1.0, 0.0], plant.observe(plant._state)[:2])


def test_slow_and_stopped_cars_stay_finite_and_do_not_reverse(plant):
    states = drive(plant, [0.0, 0.0, 0.0, 1.0], [[-3.0, 0.5]] * 20 + [[0.5, -0.5]] * 20)
    assert np.all(np.isfinite(states)) and np.abs(np.diff(states[:, 2])).max() < 0.5
    assert states[:, 3].min() >= -1e-12 and abs(states[20, 3]) < 1e-12  # braked to a stop and held there


def st_config(overtake, **over):
    config = copy.deepcopy(overtake.config)
    config.update({"plant": "single_track", "vehicle": "commonroad:2", **over})
    return config


def test_a_single_track_scenario_needs_a_named_vehicle_and_no_kinematic_stand_ins(overtake):
    with pytest.raises(scenarios.ScenarioError, match="field plant = 'single_track' needs vehicle"):
        scenarios.parse(st_config(overtake, vehicle=""))
    config = st_config(overtake)
    config["disturbance"]["tyre_limit"] = 3.0
    with pytest.raises(scenarios.ScenarioError, match="disturbance.tyre_limit"):
        scenarios.parse(config)
    sc = type(overtake)(scenarios.parse(st_config(overtake)))
    assert isinstance(sc.plant, SingleTrackPlant) and (sc.ego_length, sc.ego_width) == pytest.approx((4.508, 1.61))


def test_the_closed_loop_drives_the_dynamic_plant_and_restarts_it_per_run(overtake):
    sc = type(overtake)(scenarios.parse(st_config(overtake, model="bicycle")))
    a = enkmp.closed_loop(sc, solvers.make("sqp_rti", horizon=10), steps=5, horizon=10)
    b = enkmp.closed_loop(sc, solvers.make("sqp_rti", horizon=10), steps=5, horizon=10)
    np.testing.assert_array_equal(a.states, b.states)  # reset: the second run starts at rest too
    kinematic = enkmp.closed_loop(type(overtake)(scenarios.parse(dict(st_config(overtake, model="bicycle"),
                                                                      plant="bicycle"))),
                                  solvers.make("sqp_rti", horizon=10), steps=5, horizon=10)
    assert not np.allclose(a.states, kinematic.states, atol=1e-4)  # the plant is not the kinematic one
