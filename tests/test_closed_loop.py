"""The closed loop and its metrics, with random shooting on a shortened overtake."""
import numpy as np
import pytest

import enkmp
import solvers
from enkmp import metrics
from enkmp.closed_loop import ACCEPT_VIOLATION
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
    assert ep.status[1] == "failed: non-finite control (status ok)"
    assert ep.status[2] == "ok"
    # before any plan was applied the fallback brakes with the wheel straight; after one
    # was, its shifted rest (all zeros here) is still acceptable and is applied instead
    assert ep.fallback == ("brake", "brake", "") + ("previous", "previous", "") * 2
    assert np.all(ep.controls[:2, 0] < 0) and np.all(ep.controls[:2, 1] == 0)
    np.testing.assert_array_equal(ep.controls[3:], 0.0)
    summary = metrics.summarize(ep)
    assert (summary["failures"], summary["fallback_brake"], summary["fallback_previous"]) == (6, 2, 4)


class Scripted:
    """Returns a fixed control sequence with a status of our choosing."""

    name = "scripted"

    def __init__(self, steer: float, status: str):
        self.steer, self.status = steer, status

    def reset(self, seed):
        pass

    def plan(self, problem):
        controls = np.zeros((problem.horizon + 1, 2))
        controls[:, 1] = self.steer
        return Plan.from_controls(problem, controls, status=self.status)


def test_plans_are_judged_by_what_they_predict_not_by_what_the_planner_says(overtake):
    # a plan that steers hard left for the whole horizon leaves the road: rejected though "ok"
    ep = enkmp.closed_loop(overtake, Scripted(0.5, "ok"), steps=3)
    assert ep.failed.all() and ep.status[0].startswith("failed: predicted violation")
    assert ep.status[0].endswith("(status ok)") and ep.fallback == ("brake",) * 3
    assert np.all(ep.plan_violation > ACCEPT_VIOLATION)
    # a feasible plan is applied whatever status its planner gives it
    ep = enkmp.closed_loop(overtake, Scripted(0.0, "max_iter"), steps=3)
    assert not ep.failed.any() and ep.status == ("max_iter",) * 3


def _past_the_edge(scenario, excess=0.3):
    """The scenario with the ego starting `excess` m beyond the right road edge."""
    import copy

    moved = copy.copy(scenario)
    p, th = scenario.road.point(0.0, -(scenario.e_max + excess))
    moved.x0 = np.array([p[0], p[1], th, scenario.x0[3]])
    return moved


class Recording:
    """Wraps a planner and keeps every (problem, plan) it produced."""

    def __init__(self, planner):
        self.inner, self.name, self.seen = planner, planner.name, []

    def reset(self, seed):
        self.inner.reset(seed)

    def prepare(self, problem):
        if hasattr(self.inner, "prepare"):
            self.inner.prepare(problem)

    def plan(self, problem):
        plan = self.inner.plan(problem)
        self.seen.append((problem, plan))
        return plan


@pytest.mark.parametrize("name", solvers.available())
def test_every_planner_is_judged_by_the_same_rule_past_the_road_edge(name, overtake):
    from enkmp.closed_loop import judge

    scenario = _past_the_edge(overtake)
    assert scenario.road_excess(scenario.x0) == pytest.approx(0.3)
    options = {"ensemble": 50} if solvers.takes(name, "ensemble") else {}
    planner = Recording(solvers.make(name, **options))
    ep = enkmp.closed_loop(scenario, planner, steps=3, horizon=20)
    assert len(planner.seen) == 3
    for k, (problem, plan) in enumerate(planner.seen):
        rejected = judge(problem, plan.controls)[3] is not None
        assert ep.failed[k] == rejected
        assert ep.plan_violation[k] == pytest.approx(float(problem.violation(*judge(problem, plan.controls)[1::-1])))


def test_judge_allows_what_the_start_state_forces_and_no_more(overtake):
    from enkmp.closed_loop import judge

    scenario = _past_the_edge(overtake, 0.3)
    problem = scenario.problem_at(0, scenario.x0, 10)
    slowly_back = np.zeros((11, 2))
    slowly_back[:, 1] = 0.01  # edging back: still out at t = 1, by less than x_0 forces
    controls, states, violation, why = judge(problem, slowly_back)
    assert why is None and 0.1 < violation < 0.3
    drift = np.zeros((11, 2))
    drift[:, 1] = -0.05  # further out than x_0: rejected
    assert 0.3 < judge(problem, drift)[2] and judge(problem, drift)[3] is not None


class BadPrepare(Flaky):
    def prepare(self, problem):
        raise RuntimeError("cannot build")

    def plan(self, problem):
        raise RuntimeError("not prepared")


def test_a_failing_prepare_is_a_recorded_failure(overtake):
    ep = enkmp.closed_loop(overtake, BadPrepare(), steps=2)
    assert ep.failed.all() and "prepare raised RuntimeError: cannot build" in ep.status[0]


def test_time_limit_counts_as_failure(overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("random_shooting", ensemble=20), steps=3, time_limit=1e-9)
    assert all(s.startswith("failed: timeout") for s in ep.status)


def test_bad_arguments(overtake):
    with pytest.raises(ValueError, match="steps"):
        enkmp.closed_loop(overtake, solvers.make("random_shooting"), steps=0)
    with pytest.raises(ValueError, match="horizon"):
        enkmp.closed_loop(overtake, solvers.make("random_shooting"), steps=2, horizon=-3)


def test_one_constraints_excess_at_the_start_licenses_no_other(overtake):
    from enkmp.closed_loop import judge

    scenario = _past_the_edge(overtake, 0.3)
    problem = scenario.problem_at(0, scenario.x0, 10)
    # a second, input-dependent constraint (steering <= -0.2) broken by 0.21: the road's 0.3 at x_0 does not excuse it
    import dataclasses

    from conftest import FeatureBound

    steer_at_most = FeatureBound(10, nz=6, index=5, limit=-0.2, nx=4)
    both = dataclasses.replace(problem, constraints=problem.constraints + (steer_at_most,))
    slowly_back = np.zeros((11, 2))
    slowly_back[:, 1] = 0.01
    assert judge(problem, slowly_back)[3] is None
    why = judge(both, slowly_back)[3]
    assert why is not None and "0.21 > 0.05 (constraint output 4)" in why
