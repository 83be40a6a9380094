"""The iterated extended Kalman smoother planner: Gauss-Newton on the paper's virtual system.

Not an ensemble method: the same Bayesian recasting of NMPC as `solvers.enks` (the virtual
system of `solvers.virtual_system`: controls as hidden states, the reference as
measurements, constraints as softplus-barrier measurements), estimated by the iterated
extended Kalman smoother, i.e. Gauss-Newton on its negative log-posterior (Bell, SIAM J.
Control Optim. 1994), with the Jacobians by central differences. It belongs to the
derivative-based family beside `sqp_rti`: a real-time iteration on soft barriers.
"""
from __future__ import annotations

import numpy as np

from . import lq, stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number
from .virtual_system import VirtualSystem

FD_STEP = 1e-6  # central differences of the model and the measurement map, relative to max(1, |z|)
LENGTHS = 0.5 ** np.arange(13)  # the backtracking line search's step lengths, 1 down to 2.4e-4, tried in one batch
EPS_ACTIVE = 1e-3  # the eps-active set's widest margin, as a fraction of each bound's range (`IEKS._active`)
CONVERGED = 1e-10  # a cold start stops once an iteration lowers J by less than this fraction of J
ARMIJO = 1e-4  # sufficient decrease: J(a) <= J(0) + ARMIJO * grad' (U(a) - U)


class IEKS:
    """Iterated extended Kalman smoother (Gauss-Newton) on the virtual system of the paper
    (Askari et al., eq. 8-12): each iteration linearises the model and the measurement map
    about the iterate and takes the linearised system's smoothed mean as the step, the
    iterated Kalman smoother as Gauss-Newton (Bell 1994), with the control bounds held by
    a projected Newton method (Bertsekas, SIAM J. Control Optim. 1982).

    The negative log-posterior of the virtual system, with whitened innovations
    e(U) = R^{-1/2} (h(X(U), U) - y) over the measurements of t = 0..H (state-only barrier
    rows left out at t = 0, `Problem.binding`) and the prior u_t ~ N(0, Q^{-1}), is

        J(U) = 1/2 ||e(U)||^2 + 1/2 sum_t u_t' Q u_t,

    the NMPC cost (7) with the constraints as softplus penalties. One iteration:

    1. Jacobians: [A_t B_t] of the model and the measurement map's, by central differences
       at the iterate in the nx + nu coordinates of [x_t; u_t] (step FD_STEP max(1, |z|)),
       all steps in one batched call of each (H 2k and (H+1)(2k + 1) points, k = nx + nu).
    2. Active set: the components at (or within a vanishing eps of) a bound whose gradient
       (`lq.gradient`, the adjoint recursion) points out of the box are held and moved onto
       the bound (`_active`); the Gauss-Newton step of the others is the banded KKT solve
       of the linear-quadratic problem along the trajectory with those held (`lq.solve`).
    3. Projected backtracking (Armijo): U(a) = clip(U + a dU) for a = 1, 1/2, ..., 2^-12,
       rolled out in one batch; the longest a with J(U(a)) <= J(U) + 1e-4 grad'(U(a) - U)
       is taken, else the lowest J if it is below J(U), else U is kept (step 0).

    The iterate starts at the warm start (the previous plan shifted) and takes `passes`
    iterations, the real-time iteration of Diehl et al. (2005); without a warm start (the
    first step, and after a fallback to the brake) it iterates up to `cold_passes` times
    from zero controls, until a step changes no control by more than 1e-9 of its range, or
    lowers J by less than CONVERGED of J, or no step length lowers J (``converged`` in the
    plan's info). Gauss-Newton with large barrier residuals converges linearly: on
    `overtake`'s first step 20 iterations left a projected gradient of 0.25 (H = 40).
    Deterministic: no ensemble, no random numbers; `reset`'s seed changes nothing.

    Rate limits (`Problem.du_max`) are the virtual system's rate rows, barriers of
    u_t - u_{t-1}: a measurement of two consecutive controls, which the per-step linear-
    quadratic problem of `lq.solve` has no place for. The smoother's state is then
    augmented with the previous control, s_t = [x_t; u_{t-1}] (`_linearise`), so that the
    step is the same banded KKT solve, only wider; without a rate limit nothing changes.

    alpha, beta:   the softplus barrier phi(s) = ln(1 + exp(beta s)) / alpha (eq. 11).
    r_eta:         the barrier measurements' noise variance (R_eta = r_eta I, eq. 10).
    bound_barrier: also measure the control bounds as barriers (the projection holds
                   them exactly; the barrier keeps the iterate off them).
    passes:        Gauss-Newton iterations per planning step with a warm start.
    cold_passes:   at most this many iterations without one.
    dtype:         "float64" only: central differences of step 1e-6 max(1, |z|) are below
                   float32's resolution at positions of 100 m (6e-8 relative).
    """

    stochastic = False  # no random numbers: one run stands for every seed

    def __init__(self, alpha: float = 1.0, beta: float = 20.0, r_eta: float = 0.01, bound_barrier: bool = False,
                 passes: int = 1, cold_passes: int = 100, dtype: str = "float64"):
        for key, value in (("alpha", alpha), ("beta", beta), ("r_eta", r_eta)):
            check_number("ieks", key, value)
        self.passes = check_integer("ieks", "passes", passes, 1)
        self.cold_passes = check_integer("ieks", "cold_passes", cold_passes, 1)
        self.bound_barrier = check_flag("ieks", "bound_barrier", bound_barrier)
        if dtype == "float32":
            raise ValueError("ieks: dtype='float32' is refused: its Jacobians are central differences of relative step "
                             f"{FD_STEP:g}, which float32 (resolution 6e-8) does not resolve; use dtype='float64'")
        if dtype != "float64":
            raise ValueError(f"ieks: dtype must be 'float64', got {dtype!r}")
        self.alpha, self.beta, self.r_eta, self.dtype = float(alpha), float(beta), float(r_eta), dtype
        self.name = stable_name("ieks", IEKS, alpha=self.alpha, beta=self.beta, r_eta=self.r_eta,
                                bound_barrier=self.bound_barrier, passes=self.passes, cold_passes=self.cold_passes)

    def reset(self, seed: int) -> None:
        """Nothing to reset: the planner is deterministic and keeps no state between plans."""

    def plan(self, problem: Problem) -> Plan:
        vs = VirtualSystem(problem, self.alpha, self.beta, self.r_eta, self.bound_barrier)
        L_inv = np.linalg.inv(vs.control_chol)  # v = L^-1 u whitens the prior: ||v||^2 = u' Q u
        Q = L_inv.T @ L_inv
        q = np.diag(Q)
        warm = problem.warm_start is not None
        U = np.clip(problem.warm_start if warm else np.zeros((problem.horizon + 1, problem.nu)),
                    problem.u_min, problem.u_max)
        X = _rollout(problem.model, problem.x0, U[:, None, :])[:, 0]
        J = _objective(vs, X[:, None], U[:, None], L_inv)[0]
        lengths, held, converged = [], 0, False
        tol = 1e-9 * np.maximum(problem.u_max - problem.u_min, 1e-12)
        with np.errstate(all="ignore"):
            for _ in range(self.passes if warm else self.cold_passes):
                AB, gz = self._linearise(problem, vs, X, U)
                grad = lq.gradient(AB, gz[1], U, Q)
                fixed = self._active(problem, U, grad, q)
                held = int(fixed.sum())
                dU = lq.solve(AB, gz[0], gz[1], U, Q, fixed)
                dU[fixed] = -grad[fixed] / np.broadcast_to(q, U.shape)[fixed]  # onto the bound (the projection stops it)
                U_new, X_new, J_new, length = self._line_search(problem, vs, U, X, dU, J, grad, L_inv)
                lengths.append(length)
                if length == 0.0:  # no length lowers J: a stationary point (to the differences' accuracy)
                    converged = True
                    break
                moved = np.abs(U_new - U)
                decrease = J - J_new
                U, X, J = U_new, X_new, J_new
                if np.all(moved <= tol) or decrease <= CONVERGED * abs(J):
                    converged = True
                    if not warm:
                        break
        _require_finite("iterate", U, X, J)
        return Plan.from_controls(problem, U, states=X, objective=J, iterations=len(lengths), step=lengths[-1],
                                  steps=lengths, held=held, converged=converged, cold_start=not warm)

    @staticmethod
    def _active(problem: Problem, U: np.ndarray, grad: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(H+1, nu) bool, the components held by the step: within eps of a bound with the
        gradient pointing out of the box (Bertsekas 1982's eps-active set, eps =
        min(EPS_ACTIVE x the bound's range, max_t |U - clip(U - grad / q)|) per input, so that it
        shrinks to the exact active set as the iterate converges; q the prior precision's
        diagonal scales the gradient step). Without the eps a component a hair inside its
        bound is left free, its Newton step is cut by the projection at any length, and
        the projected step need not descend (it stalled 1 m past the road edge)."""
        lo, hi = problem.u_min, problem.u_max
        w = np.abs(U - np.clip(U - grad / q, lo, hi)).max(axis=0)  # per input: each in its own unit
        eps = np.minimum(EPS_ACTIVE * (hi - lo), w)
        return ((U <= lo + eps) & (grad > 0)) | ((U >= hi - eps) & (grad < 0))

    def _linearise(self, problem: Problem, vs: VirtualSystem, X: np.ndarray, U: np.ndarray):
        """At the iterate (X (H+1, nx), U (H+1, nu)): AB (H, k, n), the stacked [A_t B_t]' of
        the model, and (HtH (H+1, k, k), g (H+1, k)), the Gauss-Newton blocks H_t' H_t and
        H_t' e_t of the whitened measurements, H_t = de_t/d[s_t; u_t]; all by central
        differences of one batched call each. The smoother's state s_t is x_t (n = nx,
        k = nx + nu), or, when the problem is rate-limited, [x_t; u_{t-1}] (n = nx + nu,
        k = nx + 2 nu), whose second block is carried by s_{t+1} = [f(x_t, u_t); u_t]
        (A_t = [[df/dx, 0], [0, 0]], B_t = [df/du; I]) and fixed at t = 0 (u_{-1} = u_prev):
        the rate rows at t read u_{t-1} and u_t, and with u_{t-1} in the state they are
        again a measurement of [s_t; u_t] alone, the per-step structure `lq.solve` needs."""
        nx, nu = problem.nx, problem.nu
        rated = vs.rate_size > 0
        if rated:  # z = [x_t, u_{t-1}, u_t]; u_{-1} = u_prev (or u_0 without one: its rows are not measured)
            first = U[:1] if problem.u_prev is None else problem.u_prev[None]
            z0 = np.concatenate([X, np.concatenate([first, U[:-1]]), U], axis=-1)
        else:
            z0 = np.concatenate([X, U], axis=-1)  # (H+1, k)
        k = z0.shape[1]
        j = np.arange(k)
        Z = np.repeat(z0[:, None, :], 2 * k + 1, axis=1)  # (H+1, 2k+1, k): z, z + d e_j, z - d e_j
        delta = FD_STEP * np.maximum(1.0, np.abs(z0))
        Z[:, 1 + j, j] += delta
        Z[:, 1 + k + j, j] -= delta
        width = (Z[:, 1 + j, j] - Z[:, 1 + k + j, j])[:, :, None]  # the steps actually applied, (H+1, k, 1)
        F = np.asarray(problem.model.step(Z[:-1, 1:, :nx], Z[:-1, 1:, k - nu:]), dtype=np.float64)  # (H, 2k, nx)
        AB = (F[:, :k] - F[:, k:]) / width[:-1]
        if rated:  # the carried u_t: d u_t / d u_t = I, into the state's second block
            AB = np.concatenate([AB, np.zeros((len(AB), k, nu))], axis=2)
            AB[:, k - nu:, nx:] = np.eye(nu)
            e = vs.predict_all(Z[..., :nx], Z[..., k - nu:], whitened=True, u_before=Z[..., nx:nx + nu])
        else:
            e = vs.predict_all(Z[..., :nx], Z[..., nx:], whitened=True)  # (H+1, 2k+1, m)
        Hz = (e[:, 1:k + 1] - e[:, k + 1:]) / width  # (H+1, k, m): the Jacobians' transposes
        e0 = e[:, 0]
        _require_finite("linearisation", AB, Hz, e0)
        return AB, (Hz @ Hz.transpose(0, 2, 1), (Hz @ e0[:, :, None])[..., 0])

    def _line_search(self, problem: Problem, vs: VirtualSystem, U, X, dU, J0: float, grad, L_inv):
        """Projected backtracking in one batched rollout of every length in LENGTHS:
        -> (U, X, J, length), the iterate kept with length 0 when no length lowers J."""
        candidates = np.clip(U + LENGTHS[:, None, None] * dU, problem.u_min, problem.u_max)  # (K, H+1, nu)
        Uc = candidates.transpose(1, 0, 2)
        Xc = _rollout(problem.model, problem.x0, Uc)
        Jc = _objective(vs, Xc, Uc, L_inv)
        Jc[~np.isfinite(Jc)] = np.inf  # a length that sends the model to NaN is just not taken
        decrease = np.einsum("kti,ti->k", candidates - U, grad)  # the first-order change, < 0 along a descent
        sufficient = np.flatnonzero((Jc <= J0 + ARMIJO * decrease) & (Jc < J0))
        best = int(sufficient[0]) if sufficient.size else int(np.argmin(Jc))
        if Jc[best] < J0:
            return candidates[best], Xc[:, best], float(Jc[best]), float(LENGTHS[best])
        return U, X, J0, 0.0


def _objective(vs: VirtualSystem, X: np.ndarray, U: np.ndarray, L_inv: np.ndarray) -> np.ndarray:
    """J of each trajectory: X (H+1, K, nx), U (H+1, K, nu) -> (K,)."""
    e = vs.predict_all(X, U, whitened=True)
    v = U @ L_inv.T
    return 0.5 * (np.einsum("tkj,tkj->k", e, e) + np.einsum("tkj,tkj->k", v, v))


def _rollout(model, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """X (H+1, K, nx) with X[t + 1] = f(X[t], U[t]) from x0, for controls U (H+1, K, nu)."""
    X = np.empty(U.shape[:2] + x0.shape)
    X[0] = x0
    for t in range(len(U) - 1):
        X[t + 1] = model.step(X[t], U[t])
    return X


def _require_finite(what: str, *arrays) -> None:
    """FloatingPointError naming `what` unless every entry of `arrays` is finite."""
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise FloatingPointError(f"ieks: the {what} became non-finite (the model or a constraint returned NaN or inf)")
