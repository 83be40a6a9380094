"""NMPC recast as Bayesian estimation (Askari et al., sec. III-A, eq. 8-11).

The estimation planners (`enks`, and the particle planner) share this one definition of
the virtual system, so that they differ only in how they estimate it:

    x_{t+1} = f(x_t, u_t)                      the model
    u_{t+1} = w_t,           w_t ~ N(0, Q^{-1})  the control prior
    r_t     = x_t + v_t,     v_t ~ N(0, R^{-1})  the reference as a measurement
    0       = phi(g(x_t, u_t)) + eta_t,  eta_t ~ N(0, R_eta)   constraints as virtual measurements

with phi(s) = ln(1 + exp(beta s)) / alpha the softplus barrier (eq. 10). R may be only
positive semi-definite: the reference measurement is whitened, ``C x_t`` observed as
``C r_t`` with unit noise, where ``C' C = R`` and C has rank(R) rows, so a state with
zero weight is simply not measured.
"""
from __future__ import annotations

import numpy as np

from .base import Problem


def softplus_barrier(s, alpha: float, beta: float):
    """phi(s) = ln(1 + exp(beta s)) / alpha, computed without overflow for large beta s."""
    return np.logaddexp(0.0, beta * s) / alpha


def whitening(weight: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """C with C' C = weight and rank(weight) rows (weight symmetric PSD)."""
    lam, vec = np.linalg.eigh(weight)
    keep = lam > tol * max(1.0, lam.max(initial=0.0))
    return (np.sqrt(lam[keep]) * vec[:, keep]).T


class VirtualSystem:
    """The virtual measurement model of one `Problem`.

    Measurements at step t, m = rank(R) + sum(ng) + 2 nu (bounds included when
    `bound_barrier`), observed as ``observation(t)``:

        h(x_t, u_t, t) = [C x_t;  phi(g_1(x_t, u_t, t)); ...;  phi(u_t - u_max); phi(u_min - u_t)]

    noise_std: (m,) standard deviation of each measurement's noise (1 for the whitened
               reference, sqrt(r_eta) for the barriers).
    control_chol: (nu, nu) L with L L' = Q^{-1}, so ``z @ L.T`` samples the control prior.
    """

    def __init__(self, problem: Problem, alpha: float, beta: float, r_eta: float, bound_barrier: bool = True,
                 dtype=np.float64):
        self.problem, self.alpha, self.beta = problem, float(alpha), float(beta)
        self.dtype = np.dtype(dtype).type
        self.C = whitening(problem.state_weight).astype(self.dtype)
        self.reference_size = self.C.shape[0]
        self.bound_barrier = bound_barrier
        self.barrier_size = problem.ng + (2 * problem.nu if bound_barrier else 0)
        self.size = self.reference_size + self.barrier_size
        self.noise_std = np.concatenate([np.ones(self.reference_size), np.full(self.barrier_size, np.sqrt(r_eta))]).astype(self.dtype)
        y = np.zeros((problem.horizon + 1, self.size))
        y[:, :self.reference_size] = problem.reference @ self.C.T.astype(np.float64)
        self.observations = y.astype(self.dtype)
        try:
            self.control_chol = np.linalg.cholesky(np.linalg.inv(problem.input_weight)).astype(self.dtype)
        except np.linalg.LinAlgError:
            raise ValueError("input_weight must be positive definite here: the control prior is N(0, Q^-1)") from None
        self._u_min = problem.u_min.astype(self.dtype)
        self._u_max = problem.u_max.astype(self.dtype)

    def constraint_values(self, x, u, t: int, out) -> None:
        """Write g(x, u, t) of every constraint, then the bound constraints, into out (N, barrier_size)."""
        col = 0
        for c in self.problem.constraints:
            out[:, col:col + c.ng] = c(x, u, t)
            col += c.ng
        if self.bound_barrier:
            nu = self.problem.nu
            np.subtract(u, self._u_max, out=out[:, col:col + nu])
            np.subtract(self._u_min, u, out=out[:, col + nu:col + 2 * nu])

    def predict(self, x, u, t: int, out=None):
        """h(x, u, t) for a batch: x (N, nx), u (N, nu) -> (N, m), into `out` when given."""
        if out is None:
            out = np.empty((x.shape[0], self.size), dtype=self.dtype)
        np.matmul(x, self.C.T, out=out[:, :self.reference_size])
        barrier = out[:, self.reference_size:]
        self.constraint_values(x, u, t, barrier)
        np.logaddexp(0.0, self.dtype(self.beta) * barrier, out=barrier)
        barrier *= self.dtype(1.0 / self.alpha)
        return out

    def log_likelihood(self, x, u, t: int):
        """log p(observation(t) | x, u) up to a constant: -1/2 sum_j ((y_j - h_j) / std_j)^2. (N,)"""
        r = (self.observations[t] - self.predict(x, u, t)) / self.noise_std
        return -0.5 * np.einsum("ij,ij->i", r, r)
