import numpy as np
import pytest

import scenarios


@pytest.fixture(scope="session")
def overtake():
    return scenarios.load("overtake")


class LinearModel:
    """x_{t+1} = A x_t + B u_t: a user's own model, for exact references."""

    def __init__(self, A, B, dt=0.1):
        self.A, self.B, self.dt = np.asarray(A, float), np.asarray(B, float), dt
        self.nx, self.nu = self.B.shape

    def step(self, x, u):
        return x @ self.A.T + u @ self.B.T

    def casadi_step(self, x, u):
        import casadi as ca

        return ca.mtimes(ca.DM(self.A), x) + ca.mtimes(ca.DM(self.B), u)

    def torch_step(self, x, u):
        import torch

        return x @ torch.as_tensor(self.A.T, dtype=x.dtype) + u @ torch.as_tensor(self.B.T, dtype=x.dtype)


def double_integrator(dt=0.1):
    return LinearModel([[1, dt], [0, 1]], [[0.5 * dt * dt], [dt]], dt)


@pytest.fixture
def linear_problem():
    """A double integrator asked to move from 0 to 1 m: the zero plan is poor."""
    from solvers import Problem

    H = 20
    ref = np.zeros((H + 1, 2))
    ref[:, 0] = 1.0
    return Problem(model=double_integrator(), x0=np.zeros(2), reference=ref, state_weight=np.diag([1.0, 0.1]),
                   input_weight=np.array([[0.01]]), u_min=np.array([-2.0]), u_max=np.array([2.0]))
