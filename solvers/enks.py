"""The Ensemble Kalman Motion Planner: NMPC solved by a sequential ensemble Kalman smoother."""
from __future__ import annotations

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_integer, check_number
from .virtual_system import VirtualSystem


def ensemble_update(Z: np.ndarray, predicted: np.ndarray, observation: np.ndarray) -> None:
    """The ensemble Kalman update (paper eq. 16-21) of Z (N, d), in place.

    predicted: (N, m) perturbed predicted measurements, h(z^i) + v^i (eq. 18).
    observation: (m,) the measurement.

    z^i += P_zy P_y^{-1} (y - y^i), with the sample covariances of eq. 19-20. The 1/(N-1)
    factors cancel, and A_y' A_z = A_y' Z because the anomalies A_y sum to zero, so Z
    need not be centred. With N - 1 < m the sample P_y is singular and a least-squares
    solve (the pseudo-inverse) is used. The planner's default path applies the same
    update in ensemble space (`EnKS._smooth_fast`).
    """
    A = predicted - predicted.mean(axis=0)
    Z += (observation - predicted) @ _solve(A.T @ A, A.T @ Z, A.shape[0])


class EnKS:
    """Ensemble Kalman Motion Planner (Askari, Wang, Deshpande and Fang, "Motion Planning for
    Autonomous Vehicles: When Model Predictive Control Meets Ensemble Kalman Smoothing",
    Algorithm 1), with the sequential smoother of Evensen and van Leeuwen (MWR, 2000).

    The NMPC problem becomes the virtual system of `solvers.virtual_system`; one forward
    pass over t = 0..H propagates the ensemble of augmented states [x_t; u_t] (eq. 14),
    forms perturbed predicted measurements (eq. 18) and updates every member of the
    stacked trajectory with the cross-covariance gain (eq. 21). The plan is the smoothed
    mean of the controls, clipped to the bounds (the barrier is soft), and the states it
    gives under ``problem.model``.

    Two exact shortcuts keep the default path at a few small matrix products per step:
    past blocks never feed the future, so only the newest [x_t; u_t] is updated in full
    and every older control's final mean is accumulated in ensemble space (the plan is
    the same, to rounding: see `_smooth_fast`); and covariances are formed only when
    asked (``return_covariance``, which runs the literal update of every block).

    ensemble:          N, ensemble members (>= 2; more than the measurement count m is best).
    alpha, beta:       the softplus barrier phi(s) = ln(1 + exp(beta s)) / alpha (eq. 10);
                       beta = 20 was the best of beta in {2, 5, 10, 20}, r_eta in {0.001, ..., 0.1}
                       on 250 steps of `overtake` (N = 50, 100, 200; H = 40, 60).
    r_eta:             variance of the barrier measurement noise eta (R_eta = r_eta I).
    init_spread:       scale of the first control ensemble's spread, in units of the prior
                       std Q^{-1/2}, when there is no previous ensemble to warm start from.
    bound_barrier:     include the control bounds as barrier measurements (eq. 5).
    dtype:             "float64" or "float32" (the model is cast when it offers ``astype``).
    return_covariance: put the smoothed trajectory covariance (eq. 22) and each step's
                       prediction covariance (eq. 15) into ``Plan.info``.
    seed:              seeds the generator until `reset` reseeds it.
    """

    def __init__(self, ensemble: int = 200, alpha: float = 1.0, beta: float = 20.0, r_eta: float = 0.01,
                 init_spread: float = 1.0, bound_barrier: bool = True, dtype: str = "float64",
                 return_covariance: bool = False, seed: int = 0):
        check_integer("enks", "ensemble", ensemble, 2)
        for key, value in (("alpha", alpha), ("beta", beta), ("r_eta", r_eta), ("init_spread", init_spread)):
            check_number("enks", key, value)
        if dtype not in ("float64", "float32"):
            raise ValueError(f"enks: dtype must be 'float64' or 'float32', got {dtype!r}")
        self.ensemble, self.alpha, self.beta, self.r_eta = int(ensemble), float(alpha), float(beta), float(r_eta)
        self.init_spread, self.bound_barrier = float(init_spread), bool(bound_barrier)
        self.dtype, self.return_covariance = dtype, bool(return_covariance)
        self.name = stable_name("enks", EnKS, ("ensemble",), ensemble=self.ensemble, alpha=self.alpha, beta=self.beta,
                                r_eta=self.r_eta, init_spread=self.init_spread, bound_barrier=self.bound_barrier,
                                dtype=self.dtype)
        self._models = {}
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._previous = None  # the last solve's smoothed u_1 ensemble (N, nu), for the warm start

    def _model(self, model):
        """The model in this planner's dtype (cached: the cast copies the weights)."""
        if self.dtype == "float64" or not hasattr(model, "astype"):
            return model
        key = id(model)
        if key not in self._models:
            self._models[key] = (model, model.astype(np.float32))
        return self._models[key][1]

    def _first_controls(self, problem: Problem, noise: np.ndarray) -> np.ndarray:
        """u_0^i (N, nu): Algorithm 1 lines 6-10."""
        prev = self._previous
        if problem.warm_start is not None and prev is not None and prev.shape == noise.shape:
            # the previous solve's smoothed u_1 members, re-centred on the warm start the caller gives
            return problem.warm_start[0] + (prev - prev.mean(axis=0))
        centre = problem.warm_start[0] if problem.warm_start is not None else 0.0
        return centre + self.init_spread * noise

    def plan(self, problem: Problem) -> Plan:
        dtype = np.dtype(self.dtype).type
        vs = VirtualSystem(problem, self.alpha, self.beta, self.r_eta, self.bound_barrier, dtype)
        N, H, nu, m = self.ensemble, problem.horizon, problem.nu, vs.size
        rng = self._rng
        W = (rng.standard_normal((H + 1, N, nu)) @ vs.control_chol.T).astype(dtype)  # control prior (eq. 14)
        V = (rng.standard_normal((H + 1, N, m)) * vs.noise_std).astype(dtype)  # measurement perturbations (eq. 18)
        W[0] = self._first_controls(problem, W[0])
        smooth = self._smooth_full if self.return_covariance else self._smooth_fast
        with np.errstate(all="ignore"):
            raw, u1, info = smooth(problem, vs, self._model(problem.model), W, V)
        if not (np.all(np.isfinite(raw)) and np.all(np.isfinite(u1))):
            self._previous = None
            raise FloatingPointError("enks: the ensemble became non-finite (the model or a constraint returned NaN or inf)")
        self._previous = u1
        controls = np.clip(raw, problem.u_min, problem.u_max)
        info.update(raw_controls=raw, measurements=m,
                    raw_bound_violation=float(np.maximum(raw - problem.u_max, problem.u_min - raw).max(initial=0.0)))
        return Plan.from_controls(problem, controls, **info)

    def _smooth_fast(self, problem, vs, model, W, V):
        """The forward pass with the updates kept in ensemble space.

        Each update is Z <- T_t Z with T_t = I + D_t G_t (N x N), G_t = P_t^{-1} A_t': D_t
        the innovations, A_t the predicted-measurement anomalies, P_t = A_t' A_t. Only the
        newest [x_t; u_t] (and u_0, u_1, whose ensembles the info and the warm start need)
        are updated in full; every other control block is stored as it stood after its
        own update, and its final mean is v_s u_s with v_s = 1'/N T_H ... T_{s+1},
        accumulated backwards in O(N m) per step.
        """
        N, H, nx, nu, m = self.ensemble, problem.horizon, problem.nx, problem.nu, vs.size
        dtype = W.dtype
        # active columns: x_t, u_t, then copies of u_0 and u_1 once they exist
        Z = np.empty((N, nx + 3 * nu), dtype=dtype)
        x, u = Z[:, :nx], Z[:, nx:nx + nu]
        stored = np.empty((H + 1, N, nu), dtype=dtype)
        D = np.empty((H + 1, N, m), dtype=dtype)
        A = np.empty((N, m), dtype=dtype)  # this step's anomalies
        G = np.empty((H + 1, m, N), dtype=dtype)
        predicted = np.empty((N, m), dtype=dtype)
        average = np.full(N, 1.0 / N, dtype=dtype)
        x[:] = problem.x0
        u[:] = W[0]
        active = nx + nu
        for t in range(H + 1):
            if t > 0:
                x[:] = model.step(x, u)
                u[:] = W[t]
            vs.predict(Z[:, :nx + nu], t, out=predicted)
            predicted += V[t]
            np.subtract(predicted, average @ predicted, out=A)
            G[t] = _solve(A.T @ A, A.T, N)  # P_t^{-1} A_t', reused by the backward pass
            np.subtract(vs.observations[t], predicted, out=D[t])
            Za = Z[:, :active]
            Za += D[t] @ (G[t] @ Za)
            stored[t] = u
            if t <= 1:  # keep u_0 and u_1 in the active set from now on
                Z[:, nx + (t + 1) * nu:nx + (t + 2) * nu] = u
                active = nx + (t + 2) * nu
        means = np.empty((H + 1, nu))
        v = average
        means[H] = v @ stored[H]
        for s in range(H - 1, -1, -1):
            v = v + (v @ D[s + 1]) @ G[s + 1]
            means[s] = v @ stored[s]
        u0 = Z[:, nx + nu:nx + 2 * nu].astype(np.float64)
        u1 = Z[:, nx + 2 * nu:nx + 3 * nu].astype(np.float64) if H >= 1 else u0
        return means, u1, {"u0_spread": u0.std(axis=0, ddof=1)}

    def _smooth_full(self, problem, vs, model, W, V):
        """The literal forward pass (eq. 14-22): every block [x_t; u_t] kept and updated,
        covariances formed."""
        N, H, nx, nu, m = self.ensemble, problem.horizon, problem.nx, problem.nu, vs.size
        block = nx + nu
        B = np.empty((N, (H + 1) * block), dtype=W.dtype)
        blocks = B.reshape(N, H + 1, block)
        prior_cov = np.empty((H + 1, block, block))
        predicted = np.empty((N, m), dtype=W.dtype)
        blocks[:, 0, :nx] = problem.x0
        blocks[:, 0, nx:] = W[0]
        for t in range(H + 1):
            if t > 0:  # eq. 14: x_t = f(x_{t-1}, u_{t-1}); u_t = w_{t-1}
                blocks[:, t, :nx] = model.step(blocks[:, t - 1, :nx], blocks[:, t - 1, nx:])
                blocks[:, t, nx:] = W[t]
            prior_cov[t] = np.cov(blocks[:, t], rowvar=False)  # eq. 15
            vs.predict(blocks[:, t], t, out=predicted)
            predicted += V[t]
            ensemble_update(B[:, :(t + 1) * block], predicted, vs.observations[t])
        controls = blocks[..., nx:].astype(np.float64)
        info = {
            "u0_spread": controls[:, 0].std(axis=0, ddof=1),
            "control_spread": controls.std(axis=0, ddof=1),
            "covariance": np.cov(B.astype(np.float64), rowvar=False),  # eq. 22, blocks [x_t; u_t]
            "prediction_covariance": prior_cov,
            "smoothed_states": blocks[..., :nx].mean(axis=0).astype(np.float64),
        }
        return controls.mean(axis=0), controls[:, 1] if H >= 1 else controls[:, 0], info


def _solve(P: np.ndarray, rhs: np.ndarray, members: int) -> np.ndarray:
    """P^{-1} rhs for the sample covariance P (m, m) of `members` anomalies; least squares
    when P is rank-deficient (members - 1 < m). numpy's own LAPACK, not scipy's: calling
    into a second OpenBLAS between numpy's products made its thread pools contend and
    cost ~25x the arithmetic on these tiny matrices."""
    if members - 1 >= P.shape[0]:
        return np.linalg.solve(P, rhs)
    return np.linalg.lstsq(P, rhs, rcond=None)[0]
