"""The gradient baseline (ipopt) against an exact QP, its failure path, and the MPPI peer."""
import dataclasses

import numpy as np
import pytest

import enkmp
import scenarios
import solvers
from conftest import qp_optimum, tracking_problem
from solvers.constraints import AffineFeatureConstraint


def _lq_problem(H=20, box=0.5):
    return tracking_problem(H, box, input_weight=0.01)


def test_ipopt_matches_the_qp_with_box_bounds():
    p = _lq_problem()
    u_qp = qp_optimum(p, bounded=True)
    assert np.isclose(u_qp.max(), 0.5, atol=1e-6)  # the box is active
    plan = solvers.make("ipopt", tol=1e-10).plan(p)
    assert plan.status == "ok" and plan.info["iterations"] > 0
    np.testing.assert_allclose(plan.controls, u_qp, atol=1e-6)


class ReachAtTheEnd(AffineFeatureConstraint):
    """x_0 >= target at t = H only (g = target - x_0); nothing before."""

    ng = 1

    def __init__(self, H, target):
        F, f = np.zeros((H + 1, 3, 1)), np.full((H + 1, 1), -1.0)
        F[H, 0, 0], f[H, 0] = -1.0, target
        super().__init__(F, f, nx=2)

    def from_features(self, q, xp):
        return q


def test_ipopt_reports_an_infeasible_problem():
    p = dataclasses.replace(_lq_problem(H=10, box=0.1), constraints=(ReachAtTheEnd(10, 5.0),))
    plan = solvers.make("ipopt", max_iter=200).plan(p)
    assert plan.status != "ok" and plan.info["ipopt_status"] == plan.status
    assert np.all(np.isfinite(plan.controls))


def test_closed_loop_goes_on_when_ipopt_fails(tmp_path):
    # one lane, a stopped car 20 m ahead of an ego doing 14 m/s: no plan keeps d_min
    (tmp_path / "wall.toml").write_text(
        "name = \"wall\"\nsteps = 4\nhorizon = 20\n[road]\nlanes = 1\nsegments = [[400.0, 0.0]]\n"
        "[ego]\nspeed = 14.0\n[lane_change]\npassing_lane = 0\n[[obstacles]]\ns = 20.0\nspeed = 0.0\n")
    sc = scenarios.load(tmp_path / "wall.toml")
    ep = enkmp.closed_loop(sc, solvers.make("ipopt", max_iter=25), seed=0)
    m = enkmp.metrics.summarize(ep)
    assert m["steps"] == 4 and m["failures"] > 0
    failed = ep.failed
    assert all(s.startswith("failed: status ") for s, f in zip(ep.status, failed) if f)
    assert np.all(ep.controls[failed][:, 0] < 0)  # the fallback brakes


@pytest.mark.parametrize("H", [40, 60])
def test_ipopt_closed_loop_overtake(H, overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("ipopt"), steps=15, horizon=H)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    assert m["margin_violations"] == 0


def test_mppi_closed_loop_overtake(overtake):
    ep = enkmp.closed_loop(overtake, solvers.make("mppi", ensemble=200), steps=120, horizon=40)
    m = enkmp.metrics.summarize(ep)
    assert m["collisions"] == 0 and m["off_road"] == 0 and m["failures"] == 0, m
    s, _ = overtake.road.project(ep.states[-1, :2])
    assert s > overtake.road.project(overtake.obstacles_at(120)[0, :2])[0]  # past the first vehicle


def test_mppi_leaves_torch_global_state_alone(overtake):
    import torch

    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    solvers.make("mppi", ensemble=50).plan(overtake.problem_at(0, overtake.x0, horizon=10))
    assert torch.equal(before, torch.random.get_rng_state())


def test_option_validation():
    with pytest.raises(ValueError, match="hessian"):
        solvers.make("ipopt", hessian="newton")
    with pytest.raises(ValueError, match="temperature"):
        solvers.make("mppi", temperature=0.0)
    with pytest.raises(ValueError, match="ensemble"):
        solvers.make("ipopt", ensemble=200)
    assert solvers.make("ipopt", hessian="limited-memory").name == "ipopt[hessian=limited-memory]"
