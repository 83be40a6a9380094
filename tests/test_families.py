"""Scenario families: each loads, draws valid variants, and shows its defining behaviour."""
import numpy as np
import pytest

import scenarios
from scenarios.traffic import quintic


def _lane_of(sc, n):
    return np.clip(np.floor(n / sc.road.lane_width + sc.road.lanes / 2), 0, sc.road.lanes - 1).astype(int)


@pytest.mark.parametrize("name", scenarios.BUILTIN)
def test_family_loads_and_draws_valid_variants(name):
    sc = scenarios.load(name)
    assert sc.name == name and sc.vehicles and sc.config["family"]["ranges"]
    ranges = sc.config["family"]["ranges"]
    drawn = scenarios.variants(name, 4, seed=0)
    assert [v[0] for v in drawn] == [f"{name}~eval.0.{i}" for i in range(4)]
    for _, config, _ in drawn:
        variant = scenarios.Scenario(config)  # validated again; builds
        variant.problem_at(0, variant.x0)
        for path, (lo, hi) in ranges.items():
            assert lo <= scenarios.scenario.get_path(config, path) <= hi, path
    values = [[scenarios.scenario.get_path(c, p) for p in sorted(ranges)] for _, c, _ in drawn]
    assert len({tuple(v) for v in values}) == 4  # four different draws
    assert scenarios.variants(name, 4, seed=0) == drawn  # seeded


def test_eval_and_tune_splits_never_share_a_draw():
    ev = scenarios.variants("cut_in", 5, seed=0, split="eval")
    tu = scenarios.variants("cut_in", 5, seed=0, split="tune")
    assert {n for n, _, _ in ev}.isdisjoint({n for n, _, _ in tu})
    key = lambda c: (c["ego"]["speed"], c["obstacles"][0]["s"])  # noqa: E731
    assert {key(c) for _, c, _ in ev}.isdisjoint({key(c) for _, c, _ in tu})
    # variant i of a split does not depend on how many are drawn: eval 0..999, tune 1000.. are fixed streams
    assert scenarios.variants("cut_in", 2, seed=0, split="tune") == tu[:2]
    with pytest.raises(ValueError, match="split"):
        scenarios.variants("cut_in", 1, split="test")
    with pytest.raises(ValueError, match="count"):
        scenarios.variants("cut_in", 1001)


def test_overtake_values_are_the_papers_table_one_setting(overtake):
    """Unchanged by the families: Table I stays comparable."""
    assert [(v.s, v.lane, v.speed, v.behaviour) for v in overtake.vehicles] == [(40.0, 0, 7.0, "lane_keep"),
                                                                                (110.0, 0, 9.0, "lane_keep")]
    assert overtake.road.segments == ((100.0, 0.0), (250.0, 200.0), (100.0, 0.0), (200.0, -250.0), (400.0, 0.0))
    assert overtake.prediction == "exact" and overtake.steps == 500 and overtake.reference_speed == 14.0


def test_s_bend_has_three_slow_vehicles_on_alternating_tight_curves():
    sc = scenarios.load("s_bend")
    radii = [r for _, r in sc.road.segments if r != 0]
    assert len(radii) >= 3 and all(100 <= abs(r) <= 150 for r in radii)
    assert all(a * b < 0 for a, b in zip(radii, radii[1:]))  # alternating
    assert len(sc.vehicles) == 3 and all(v.speed < sc.reference_speed and v.lane == 0 for v in sc.vehicles)


def test_cut_in_vehicle_enters_the_egos_lane_smoothly():
    sc = scenarios.load("cut_in")
    v = sc.vehicles[0]
    assert v.behaviour == "lane_change" and v.speed < sc.reference_speed
    k = np.arange(0, 100)
    states = sc.obstacles_at(k)[:, 0]
    s, n = sc.road.project(states[:, :2])
    lanes = _lane_of(sc, n)
    ego_lane = sc.config["ego"]["lane"]
    assert lanes[0] == v.lane != ego_lane and lanes[-1] == ego_lane  # from the next lane into the ego's
    t = k * sc.dt
    before, after = t <= v.start_time, t >= v.start_time + v.duration
    np.testing.assert_allclose(n[before], sc.road.lane_offset(v.lane), atol=1e-9)
    np.testing.assert_allclose(n[after], sc.road.lane_offset(v.target_lane), atol=1e-9)
    # the quintic: halfway across at mid-manoeuvre
    mid = sc.obstacles_at((v.start_time + v.duration / 2) / sc.dt)[0]  # steps may be fractional
    _, n_mid = sc.road.project(mid[:2])
    assert n_mid == pytest.approx((sc.road.lane_offset(v.lane) + sc.road.lane_offset(v.target_lane)) / 2, abs=1e-6)
    # smooth: zero lateral speed at both ends, and the heading follows the path
    assert quintic(0.0)[1] == 0 and quintic(1.0)[1] == 0
    fine = sc.obstacles_at(np.linspace(0, 60, 6001))[:, 0]
    step = np.diff(fine[:, :2], axis=0)
    path_heading = np.arctan2(step[:, 1], step[:, 0])
    np.testing.assert_allclose(path_heading, (fine[1:, 2] + fine[:-1, 2]) / 2, atol=2e-4)
    np.testing.assert_allclose(np.hypot(*step.T) / 0.001, (fine[1:, 3] + fine[:-1, 3]) / 2, rtol=1e-3)


def test_constant_velocity_prediction_differs_from_the_truth_in_cut_in():
    sc = scenarios.load("cut_in")
    cfg = dict(sc.config, prediction="constant_velocity")
    cv = scenarios.Scenario(scenarios.parse(cfg))
    k = round(sc.vehicles[0].start_time / sc.dt) + 5  # the lane change is under way
    truth, told = sc.predicted_obstacles(k, 40), cv.predicted_obstacles(k, 40)
    np.testing.assert_allclose(truth, sc.obstacles_at(k + np.arange(41)))  # exact: the truth
    np.testing.assert_allclose(told[0], truth[0])  # both start from the true state now
    miss = np.hypot(*(told[:, 0, :2] - truth[:, 0, :2]).T)
    assert miss[-1] > 1.0  # the straight line misses the lane change's end by metres
    # and it is a straight line at constant speed along the current heading
    d = np.diff(told[:, 0, :2], axis=0)
    np.testing.assert_allclose(np.arctan2(d[:, 1], d[:, 0]), truth[0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(np.hypot(*d.T), truth[0, 0, 3] * sc.dt, rtol=1e-12)
    # the planner's constraints use the prediction
    x = np.array(sc.x0)
    g_exact = sc.problem_at(k, x).constraints[0]
    g_cv = cv.problem_at(k, x).constraints[0]
    X = np.broadcast_to(x, (41, 4))
    assert not np.allclose(g_exact(X, np.zeros((41, 2)), np.arange(41)), g_cv(X, np.zeros((41, 2)), np.arange(41)))


def test_cut_in_reference_follows_while_the_vehicle_straddles_the_lanes():
    sc = scenarios.load("cut_in")
    v = sc.vehicles[0]
    k = round((v.start_time + 0.5) / sc.dt)  # the lane change has begun; it straddles the lanes soon
    s_cut = sc.obstacle_arc(k)[0]
    home = sc.road.lane_offset(0)
    p, th = sc.road.point(s_cut - 25.0, home)
    x = np.array([p[0], p[1], th, 12.0])
    ref = sc.reference_at(k, x)
    _, n = sc.road.project(ref[:, :2])
    np.testing.assert_allclose(n, home, atol=1e-9)  # no pass into the lane it is leaving
    assert ref[:, 3].min() == pytest.approx(v.speed)  # and the reference slows to follow it
    # once it is in the ego's lane, the pass is on
    k_after = round((v.start_time + v.duration) / sc.dt) + 1
    p, th = sc.road.point(sc.obstacle_arc(k_after)[0] - 25.0, home)
    _, n_after = sc.road.project(sc.reference_at(k_after, np.array([p[0], p[1], th, 12.0]))[:, :2])
    assert np.any(np.abs(n_after - sc.road.lane_offset(1)) < 1e-6)


def test_oncoming_vehicles_drive_the_other_way_in_their_lane():
    sc = scenarios.load("oncoming")
    on = [i for i, v in enumerate(sc.vehicles) if v.behaviour == "oncoming"]
    assert len(on) == 2
    k = np.arange(0, 120, 10)
    states = sc.obstacles_at(k)
    s, n = sc.road.project(states[..., :2])
    _, th, _ = sc.road.frame(s)
    for i in on:
        v = sc.vehicles[i]
        np.testing.assert_allclose(np.diff(s[:, i]), -v.speed * 10 * sc.dt, atol=1e-6)
        np.testing.assert_allclose(n[:, i], sc.road.lane_offset(v.lane), atol=1e-9)
        np.testing.assert_allclose(np.cos(states[:, i, 2] - th[:, i]), -1.0, atol=1e-12)  # road heading + pi
        # the state's heading and speed are the motion's
        step = np.diff(states[:, i, :2], axis=0)
        np.testing.assert_allclose(np.cos(np.arctan2(step[:, 1], step[:, 0]) - states[1:, i, 2]), 1.0, atol=1e-3)


def test_oncoming_reference_follows_until_the_gap_allows_the_pass():
    sc = scenarios.load("oncoming")
    home = sc.road.lane_offset(sc.lane_change["home_lane"])
    ref = sc.reference_at(0, sc.x0)
    _, n = sc.road.project(ref[:, :2])
    np.testing.assert_allclose(n, home, atol=1e-9)  # the oncoming car arrives before a pass could end
    assert ref[:, 3].min() == pytest.approx(sc.vehicles[0].speed)  # and the reference slows to follow
    lead_s = sc.obstacle_arc(np.arange(41))[:, 0]
    s_ref, _ = sc.road.project(ref[:, :2])
    assert np.all(lead_s - s_ref >= (sc.ego_length + sc.vehicles[0].length) / 2 + sc.d_min - 1e-6)
    # with the first oncoming car far away the same state gets the pass
    cfg = dict(sc.config, obstacles=[dict(o) for o in sc.config["obstacles"]])
    cfg["obstacles"][1]["s"] = 900.0
    free = scenarios.Scenario(scenarios.parse(cfg))
    ref2 = free.reference_at(0, free.x0)
    _, n2 = free.road.project(ref2[:, :2])
    assert np.any(np.abs(n2 - free.road.lane_offset(1)) < 1e-6) and np.all(ref2[:, 3] == free.reference_speed)
    # and once the first oncoming car is past the ego, the pass is on (gap to the second is long)
    k = 90
    lead = free.obstacle_arc(k)[0]
    p, th = sc.road.point(lead - 20.0, home)
    x = np.array([p[0], p[1], th, 7.0])
    assert sc.obstacle_arc(k)[1] < lead - 20.0  # the first oncoming car has gone by
    _, n3 = sc.road.project(sc.reference_at(k, x)[:, :2])
    assert np.any(np.abs(n3 - sc.road.lane_offset(1)) < 1e-6)


def test_parked_vehicles_do_not_move_and_stand_partly_in_the_lane():
    sc = scenarios.load("parked")
    states = sc.obstacles_at(np.arange(0, 300, 7))
    np.testing.assert_array_equal(states, np.broadcast_to(states[0], states.shape))
    assert np.all(states[..., 3] == 0)
    s, n = sc.road.project(states[0, :, :2])
    lane_centre = sc.road.lane_offset(0)
    assert np.all(n < lane_centre) and np.all(n + 0.9 > lane_centre - sc.ego_width / 2)  # towards the kerb, in the way
    curved = [sc.road._kappa[sc.road.segment_index(si)] != 0 for si in s]
    assert any(curved)  # one of them on a curve
    # the reference weaves: out to the passing lane near each parked car, back in between (a slalom)
    lanes = []
    for si in np.arange(0.0, 260.0, 5.0):
        p, th = sc.road.point(si, lane_centre)
        _, n_ref = sc.road.project(sc.reference_at(0, np.array([p[0], p[1], th, 14.0]), 1)[:1, :2])
        lanes.append(int(n_ref[0] > 0))
    changes = np.count_nonzero(np.diff(lanes))
    assert changes >= 4


def test_disturbances_are_seeded_and_mismatch_the_plant(tmp_path, overtake):
    cfg = dict(overtake.config, disturbance={"process_noise_std": [0.1, 0.1, 0.01, 0.1], "wheelbase_factor": 1.2,
                                             "tyre_limit": 2.0})
    sc = scenarios.Scenario(scenarios.parse(cfg))
    assert sc.plant.lf == pytest.approx(1.35 * 1.2) and sc.model.dt == overtake.model.dt
    x, u = np.array(sc.x0), np.array([0.5, 0.0])
    sc.reset(3)
    a = [sc.plant_step(x, u) for _ in range(3)]
    sc.reset(3)
    b = [sc.plant_step(x, u) for _ in range(3)]
    np.testing.assert_array_equal(a, b)
    sc.reset(4)
    assert not np.allclose(sc.plant_step(x, u), a[0])
    # the noise has the declared spread around the mismatched plant's step
    sc.reset(0)
    draws = np.array([sc.plant_step(x, u) for _ in range(4000)]) - sc.plant.step(x, u)
    np.testing.assert_allclose(draws.std(axis=0), [0.1, 0.1, 0.01, 0.1], rtol=0.06)
    # the tyre limit caps v * yaw rate
    quiet = scenarios.Scenario(scenarios.parse(dict(cfg, disturbance=dict(cfg["disturbance"], process_noise_std=[0.0] * 4))))
    x = np.array([0.0, 0.0, 0.0, 15.0])
    full = quiet.plant_step(x, np.array([0.0, 0.4]))
    assert full[3] * full[2] / quiet.dt == pytest.approx(2.0, rel=0.05)
    free = overtake.plant_step(x, np.array([0.0, 0.4]))
    assert free[3] * free[2] / overtake.dt > 10
