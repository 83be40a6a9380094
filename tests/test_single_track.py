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


# --- the seven-state network: the plant's whole state as the planners' ---------------------
def test_the_full_state_plant_is_the_observed_plant_with_its_hidden_states_in_the_state():
    """Driven by the same commands, the full-state plant's [px, py, psi, v] are the observed
    plant's and its [delta, yaw rate, slip] are what the observed plant hides."""
    observed, full = SingleTrackPlant(vehicle=2, dt=0.1), SingleTrackPlant(vehicle=2, dt=0.1, full=True)
    assert (observed.nx, full.nx) == (4, 7)
    commands = [[1.0, 0.1]] * 5 + [[-2.0, -0.15]] * 5
    x, s = np.array([0.0, 0.0, 0.3, 15.0]), np.array([0.0, 0.0, 0.3, 15.0, 0.0, 0.0, 0.0])
    observed.reset()
    for u in commands:
        x, s = observed.step(x, u), full.step(s, u)
        np.testing.assert_allclose(s[:4], x, atol=1e-12)
        np.testing.assert_allclose(s[4:], observed.hidden, atol=1e-12)
    assert abs(s[5]) > 0.05 and abs(s[6]) > 1e-3  # it did yaw and slip
    with pytest.raises(ValueError, match="model's state"):
        full.step(x, [0.0, 0.0])


@pytest.fixture(scope="module")
def st_network():
    from scenarios.nn_model import weights_path

    return scenarios.NNModel.load(weights_path("nn_single_track", ""))


def test_the_shipped_single_track_network_has_the_plant_state_and_predicts_its_yaw(st_network):
    """The shipped file is the seven-state network, and on transitions it was not trained on
    (another seed) it predicts the heading's increment, which the four-state layout cannot
    (62 % of its spread missed): it is the yaw rate, a state."""
    from scenarios.nn_model import accuracy

    assert st_network.nx == 7 and st_network.weights["W1"].shape == (128, 8)
    assert "delta, yaw rate, slip" in str(st_network.meta["meta_plant"])
    report = accuracy(st_network, SingleTrackPlant(vehicle=2, dt=0.1, full=True), seed=11, n=2000, rollouts=40)
    rel = np.array(report["one_step_rel"])
    assert rel[2] < 0.1, rel  # the heading
    assert np.all(rel < 0.2), rel
    assert report["drift_mean_m_40"] < 1.0, report


def st7_config(overtake, **over):
    return st_config(overtake, model="nn_single_track", **over)


def test_a_seven_state_model_needs_the_single_track_plant(overtake):
    config = copy.deepcopy(overtake.config)
    config["model"] = "nn_single_track"
    with pytest.raises(scenarios.ScenarioError, match="field model = 'nn_single_track' has the single-track plant's state"):
        type(overtake)(scenarios.parse(config))
    sc = type(overtake)(scenarios.parse(st7_config(overtake)))
    assert sc.nx == 7 and sc.plant.full and sc.x0.shape == (7,) and np.all(sc.x0[4:] == 0)
    problem = sc.problem_at(0, sc.x0)
    assert problem.reference.shape == (sc.horizon + 1, 7) and np.all(np.diag(problem.state_weight)[4:] == 0)
    with pytest.raises(ValueError, match=r"finite \(7,\) state"):
        sc.problem_at(0, sc.x0[:4])


def test_a_seven_state_problem_constrains_the_pose_as_a_four_state_one(overtake, near_car):
    """The constraints of the seven-state problem read the same [px, py, psi, v] columns as the
    four-state problem's (a column slip would move the collision, road or lateral-acceleration
    rows)."""
    comfort = {"comfort": {"lat_accel_max": 4.0, "steer_rate_max": 0.5}}
    sc4 = type(overtake)(scenarios.parse(st_config(overtake, model="bicycle", **comfort)))
    sc7 = type(overtake)(scenarios.parse(st7_config(overtake, **comfort)))
    x4 = near_car
    x7 = np.concatenate([x4, [0.05, 0.3, 0.01]])
    c4, c7 = sc4.constraints_at(0, sc4.reference_at(0, x4, 10), x4), sc7.constraints_at(0, sc7.reference_at(0, x7, 10), x7)
    rng = np.random.default_rng(3)
    states4 = x4 + rng.normal(0.0, [3.0, 1.0, 0.1, 1.0], (20, 4))
    states7 = np.column_stack([states4, rng.normal(0.0, [0.1, 0.3, 0.05], (20, 3))])
    u = rng.normal(0.0, [1.0, 0.1], (20, 2))
    assert [type(c).__name__ for c in c4] == [type(c).__name__ for c in c7]
    for a, b in zip(c4, c7):
        for t in (0, 4, 10):
            g4, g7 = a(states4, u, t), b(states7, u, t)
            np.testing.assert_allclose(g7[:, :a.ng], g4, atol=1e-12)
    assert all(a.ng == b.ng for a, b in zip(c4, c7))


def test_a_seven_state_run_verifies_and_exports_as_its_pose(overtake):
    pytest.importorskip("commonroad_dc")
    from enkmp.verify import verify_episode
    from scenarios.commonroad import solution_for

    sc = type(overtake)(scenarios.parse(st7_config(overtake)))
    episode = enkmp.closed_loop(sc, solvers.make("sqp_rti", horizon=8), steps=3, horizon=8, seed=0)
    assert verify_episode(sc, episode.states) == verify_episode(sc, episode.states[:, :4])
    trajectory = solution_for(sc, episode.states, episode.controls).planning_problem_solutions[0].trajectory
    np.testing.assert_allclose(trajectory.state_list[-1].position, episode.states[-1, :2])


def test_the_network_must_be_the_vehicle_it_was_trained_on(overtake):
    with pytest.raises(scenarios.ScenarioError, match="field vehicle = 'commonroad:1'.*parameter set 2"):
        type(overtake)(scenarios.parse(st7_config(overtake, vehicle="commonroad:1")))


@pytest.fixture(scope="module")
def dynamic_file():
    """The shipped scenario file with plant = "single_track" (scenarios/data/overtake_dynamic.toml)."""
    from importlib import resources

    return scenarios.load(str(resources.files("scenarios") / "data" / "overtake_dynamic.toml"))


def test_the_shipped_dynamic_file_is_the_paper_overtake_on_the_single_track_plant(dynamic_file, overtake):
    sc = dynamic_file
    assert isinstance(sc.plant, SingleTrackPlant) and sc.nx == 7 and sc.config["vehicle"] == "commonroad:2"
    assert sc.lat_accel_max == 4.0 and sc.du_max[1] == pytest.approx(0.5 * sc.dt)
    same = st7_config(overtake, comfort={"lat_accel_max": 4.0, "steer_rate_max": 0.5})
    for key in ("road", "obstacles", "weights", "bounds", "safety", "lane_change", "ego"):
        assert sc.config[key] == scenarios.parse(same)[key], key  # the paper's overtake but for plant and limits


@pytest.mark.parametrize("planner", sorted(solvers.available()))
def test_every_planner_drives_the_dynamic_plant_on_its_network(planner, dynamic_file):
    """The contract is generic in nx: each registered planner plans over the seven-state
    network and the closed loop drives the single-track plant of the shipped file with its
    plans (a lane's straight start, so every plan of a working planner is accepted), within
    the file's comfort limits."""
    sc = dynamic_file
    episode = enkmp.closed_loop(sc, solvers.make(planner, horizon=8), steps=4, horizon=8, seed=0)
    assert episode.states.shape == (5, 7) and np.all(np.isfinite(episode.states))
    assert not episode.failed.any(), episode.status
    assert episode.states[-1, 0] > sc.x0[0] + 3.0  # it drove on


@pytest.mark.parametrize("planner", ["sqp_rti", "ipopt"])
def test_the_gradient_planners_drive_the_dynamic_plant_within_the_comfort_limits(planner, dynamic_file):
    """Issue 21's check on the dynamic plant: the paper's overtake with [comfort] lat_accel_max
    = 4 m/s^2 and steer_rate_max = 0.5 rad/s, planned on the seven-state network, keeps both
    limits on the plant (to 10 %: the lateral acceleration is measured on the plant's states,
    v times its yaw rate) through the first lane change, with no collision and no off-road
    step. (On the same plant the four-state kinematic model had 132 of 150 plans rejected by
    sqp_rti, docs/scenarios.md.) The scenario is the shipped file overtake_dynamic.toml."""
    sc = dynamic_file
    episode = enkmp.closed_loop(sc, solvers.make(planner, horizon=20), steps=60, horizon=20, seed=0)
    lat = np.abs(episode.states[:, 3] * episode.states[:, 5])
    rate = np.abs(np.diff(np.vstack([sc.u_initial, episode.controls])[:, 1])) / sc.dt
    assert 2.0 < lat.max() <= 4.0 * 1.1 and rate.max() <= 0.5 * 1.1
    assert episode.obstacle_gap.min() > 0.0 and episode.road_excess.max() == 0.0
    assert episode.states[-1, 1] > 0.0  # in the passing lane: the limits were tested
    assert episode.failed.sum() <= (0 if planner == "ipopt" else 10), episode.status


def test_one_period_is_the_librarys_single_track_model_integrated_to_tolerance(plant):
    """The plant's RK4 period against commonroad-vehicle-models' own vehicle_dynamics_st
    integrated by scipy (RK45, rtol 1e-10) under the same inputs: the actuator's steering
    rate (what reaches the command by the period's end, cut to +-0.4 rad/s) and a, held."""
    from scipy.integrate import solve_ivp
    from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st

    states = [[0.0, 0.0, 0.0, 5.0, 0.3, 0.0, 0.0], [10.0, -3.0, 0.1, 15.0, -1.0, 0.2, 0.01],
              [0.0, 0.0, -0.05, 25.0, 2.0, -0.1, -0.005]]
    commands = [[1.0, 0.2], [-3.0, 0.0], [0.5, -0.08]]
    for s0, u in zip(states, commands):
        rate = plant.steering_rate(s0[2], u[1])
        exact = solve_ivp(lambda t, z: vehicle_dynamics_st(z, [rate, u[0]], plant.params), (0.0, plant.dt), s0,
                          rtol=1e-10, atol=1e-12).y[:, -1]
        np.testing.assert_allclose(plant.advance(np.array(s0), u), exact, rtol=0, atol=1e-5)  # RK4: ~1e-6 rad/s
    assert plant.steering_rate(0.0, 0.2) == 0.4 and plant.steering_rate(0.0, -0.01) == pytest.approx(-0.1)


def test_process_noise_does_not_roll_a_stopped_car_backwards(overtake):
    """overtake/disturbed's noise on the speed, at a stop under the brake: the dynamic plant's
    speed stays at zero or above and its state finite (below zero speed the single-track model
    broke down: NaN states raised five suite runs)."""
    config = st_config(overtake, model="nn_single_track")
    config["disturbance"]["process_noise_std"] = [0.02, 0.02, 0.002, 0.2]
    sc = type(overtake)(scenarios.parse(config))
    sc.reset(3)
    x = sc.at_rest(np.array([0.0, 0.0, 0.0, 0.5]))
    speeds = []
    for _ in range(40):
        x = sc.plant_step(x, [-4.0, 0.0])
        speeds.append(x[3])
    assert np.all(np.isfinite(x)) and min(speeds) >= -1e-12 and speeds[-1] < 0.5  # (the plant rounds to -1e-15 at a stop)
    # the kinematic bicycle reverses by itself under a negative command: the hold leaves that
    config = copy.deepcopy(overtake.config)
    config["disturbance"]["process_noise_std"] = [0.0, 0.0, 0.0, 0.01]
    kinematic = type(overtake)(scenarios.parse(config))
    kinematic.reset(3)
    assert kinematic.plant_step(np.array([0.0, 0.0, 0.0, 0.1]), [-4.0, 0.0])[3] < -0.2
