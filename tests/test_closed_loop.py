"""The closed loop and its metrics, with random shooting on a shortened overtake."""
import numpy as np
import pytest

import enkmp
import solvers
from enkmp import metrics
from solvers import Plan

KEYS = {"total_cost", "mean_solve_time_s", "median_solve_time_s", "p95_solve_time_s", "max_solve_time_s",
        "min_obstacle_distance_m", "collisions", "margin_violations", "off_road", "max_violation",
        "max_plan_violation", "failures", "not_ok", "steps", "planner", "horizon", "seed", "scenario"}


@pytest.fixture(scope="module")
def episode(overtake):
    return enkmp.closed_loop(overtake, solvers.make("random_shooting", ensemble=100), steps=40, seed=1)


def test_records_every_step(episode, overtake):
    T = 40
    assert episode.states.shape == (T + 1, 4) and episode.controls.shape == (T, 2)
    assert episode.obstacle_gap.shape == (T + 1, 2) and len(episode.status) == T
    assert np.all(np.isfinite(episode.stage_cost)) and np.all(episode.solve_time > 0)
    np.testing.assert_array_equal(episode.states[0], overtake.x0)
    # the recorded states are the plant's response to the recorded controls
    for k in (0, 17, 39):
        np.testing.assert_allclose(overtake.plant_step(episode.states[k], episode.controls[k]), episode.states[k + 1])
    assert np.all(episode.controls >= overtake.u_min) and np.all(episode.controls <= overtake.u_max)
    # it moved forward along the road without hitting anyone
    s, _ = overtake.road.project(episode.states[:, :2])
    assert s[-1] > 30


def test_metrics(episode):
    m = metrics.summarize(episode)
    assert KEYS <= set(m)
    assert m["steps"] == 40 and m["failures"] == 0 and m["collisions"] == 0
    assert m["total_cost"] == pytest.approx(float(episode.stage_cost.sum()))
    assert m["min_obstacle_distance_m"] == pytest.approx(float(episode.obstacle_gap.min()))
    assert m["median_solve_time_s"] <= m["p95_solve_time_s"] <= m["max_solve_time_s"]


def test_deterministic_for_a_seed_and_changes_with_it(episode, overtake):
    again = enkmp.closed_loop(overtake, solvers.make("random_shooting", ensemble=100), steps=40, seed=1)
    np.testing.assert_array_equal(again.states, episode.states)
    np.testing.assert_array_equal(again.controls, episode.controls)
    other = enkmp.closed_loop(overtake, solvers.make("random_shooting", ensemble=100), steps=40, seed=2)
    assert not np.array_equal(other.controls, episode.controls)


class Flaky:
    """Raises on some steps, returns NaN on others, a good plan otherwise."""

    name = "flaky"

    def reset(self, seed):
        self.calls = 0

    def plan(self, problem):
        self.calls += 1
        if self.calls % 3 == 1:
            raise RuntimeError("solver crashed")
        if self.calls % 3 == 2:
            return Plan(u=np.array([np.nan, 0.0]), controls=np.zeros((problem.horizon + 1, 2)),
                        states=np.zeros((problem.horizon + 1, 4)), cost=0.0)
        return Plan.from_controls(problem, np.zeros((problem.horizon + 1, 2)))


def test_failures_are_recorded_and_the_loop_goes_on(overtake):
    ep = enkmp.closed_loop(overtake, Flaky(), steps=9)
    assert ep.failed.tolist() == [True, True, False] * 3
    assert ep.status[0].startswith("failed: RuntimeError: solver crashed")
    assert ep.status[1] == "failed: non-finite control"
    assert ep.status[2] == "ok"
    # the fallback brakes with the wheel straight
    assert np.all(ep.controls[ep.failed][:, 0] < 0) and np.all(ep.controls[ep.failed][:, 1] == 0)
    assert metrics.summarize(ep)["failures"] == 6


def test_time_limit_counts_as_failure(overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("random_shooting", ensemble=20), steps=3, time_limit=1e-9)
    assert all(s.startswith("failed: timeout") for s in ep.status)


def test_bad_arguments(overtake):
    with pytest.raises(ValueError, match="steps"):
        enkmp.closed_loop(overtake, solvers.make("random_shooting"), steps=0)
    with pytest.raises(ValueError, match="horizon"):
        enkmp.closed_loop(overtake, solvers.make("random_shooting"), steps=2, horizon=-3)
