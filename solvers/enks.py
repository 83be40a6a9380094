"""The Ensemble Kalman Motion Planner: NMPC solved by a sequential ensemble Kalman smoother."""
from __future__ import annotations

import numpy as np

from . import planner_id
from .base import Plan, Problem
from .virtual_system import VirtualSystem


def ensemble_update(Z: np.ndarray, predicted: np.ndarray, observation: np.ndarray) -> None:
    """The ensemble Kalman update (paper eq. 16-21) of Z (N, d), in place.

    predicted: (N, m) perturbed predicted measurements, h(z^i) + v^i (eq. 18).
    observation: (m,) the measurement.

    z^i += P_zy P_y^{-1} (y - y^i), with the sample covariances of eq. 19-20. The 1/(N-1)
    factors cancel, and A_y' A_z = A_y' Z because the anomalies A_y sum to zero, so Z
    need not be centred. With N - 1 < m the sample P_y is singular and a least-squares
    solve (the pseudo-inverse) is used.
    """
    A = predicted - predicted.mean(axis=0)
    Py = A.T @ A
    PyZ = A.T @ Z
    if A.shape[0] - 1 >= A.shape[1]:
        S = np.linalg.solve(Py, PyZ)
    else:
        S = np.linalg.lstsq(Py, PyZ, rcond=None)[0]
    Z += (observation - predicted) @ S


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

    Two exact shortcuts keep the default path at a few matrix products per step: past
    state blocks never feed the future, so only the control blocks and the newest state
    are updated (the plan is the same); and covariances are formed only when asked.

    ensemble:          N, ensemble members (>= 2; more than the measurement count m is best).
    alpha, beta:       the softplus barrier phi(s) = ln(1 + exp(beta s)) / alpha (eq. 10).
    r_eta:             variance of the barrier measurement noise eta (R_eta = r_eta I).
    init_spread:       scale of the first control ensemble's spread, in units of the prior
                       std Q^{-1/2}, when there is no previous ensemble to warm start from.
    bound_barrier:     include the control bounds as barrier measurements (eq. 5).
    dtype:             "float64" or "float32" (the model is cast when it offers ``astype``).
    return_covariance: put the smoothed trajectory covariance (eq. 22) and each step's
                       prediction covariance (eq. 15) into ``Plan.info``.
    seed:              seeds the generator until `reset` reseeds it.
    """

    def __init__(self, ensemble: int = 200, alpha: float = 1.0, beta: float = 5.0, r_eta: float = 0.01,
                 init_spread: float = 1.0, bound_barrier: bool = True, dtype: str = "float64",
                 return_covariance: bool = False, seed: int = 0):
        if isinstance(ensemble, bool) or not isinstance(ensemble, (int, np.integer)) or ensemble < 2:
            raise ValueError(f"enks: ensemble must be an integer >= 2, got {ensemble!r}")
        for key, value in (("alpha", alpha), ("beta", beta), ("r_eta", r_eta), ("init_spread", init_spread)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"enks: {key} must be a finite number > 0, got {value!r}")
        if dtype not in ("float64", "float32"):
            raise ValueError(f"enks: dtype must be 'float64' or 'float32', got {dtype!r}")
        self.ensemble, self.alpha, self.beta, self.r_eta = int(ensemble), float(alpha), float(beta), float(r_eta)
        self.init_spread, self.bound_barrier = float(init_spread), bool(bound_barrier)
        self.dtype, self.return_covariance = dtype, bool(return_covariance)
        defaults = dict(alpha=1.0, beta=5.0, r_eta=0.01, init_spread=1.0, bound_barrier=True, dtype="float64")
        options = {"ensemble": self.ensemble}
        options.update({k: getattr(self, k) for k, v in defaults.items() if getattr(self, k) != v})
        self.name = planner_id("enks", options, always=("ensemble",))
        self._models = {}
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._previous = None  # the last smoothed control ensemble (N, H+1, nu), for the warm start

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
        if problem.warm_start is not None and prev is not None and prev.shape[1:] == (problem.horizon + 1, problem.nu):
            # the previous ensemble's u_1 members, re-centred on the warm start the caller gives
            members = prev[:, 1]
            return problem.warm_start[0] + (members - members.mean(axis=0))
        centre = problem.warm_start[0] if problem.warm_start is not None else 0.0
        return centre + self.init_spread * noise

    def plan(self, problem: Problem) -> Plan:
        dtype = np.dtype(self.dtype).type
        vs = VirtualSystem(problem, self.alpha, self.beta, self.r_eta, self.bound_barrier, dtype)
        model = self._model(problem.model)
        N, H, nx, nu, m = self.ensemble, problem.horizon, problem.nx, problem.nu, vs.size
        rng = self._rng
        W = (rng.standard_normal((H + 1, N, nu)) @ vs.control_chol.T).astype(dtype)  # control prior (eq. 14)
        V = (rng.standard_normal((H + 1, N, m)) * vs.noise_std).astype(dtype)  # measurement perturbations (eq. 18)

        full = self.return_covariance
        block = nx + nu
        if full:  # every block [x_t; u_t] kept and updated
            B = np.empty((N, (H + 1) * block), dtype=dtype)
            xcol = lambda t: slice(t * block, t * block + nx)  # noqa: E731
            ucol = lambda t: slice(t * block + nx, (t + 1) * block)  # noqa: E731
            end = lambda t: (t + 1) * block  # noqa: E731
            prior_cov = np.empty((H + 1, block, block))
        else:  # the newest state in the first nx columns, then u_0..u_H
            B = np.empty((N, nx + (H + 1) * nu), dtype=dtype)
            xcol = lambda t: slice(0, nx)  # noqa: E731
            ucol = lambda t: slice(nx + t * nu, nx + (t + 1) * nu)  # noqa: E731
            end = lambda t: nx + (t + 1) * nu  # noqa: E731

        predicted = np.empty((N, m), dtype=dtype)
        with np.errstate(all="ignore"):
            B[:, xcol(0)] = problem.x0
            B[:, ucol(0)] = self._first_controls(problem, W[0])
            for t in range(H + 1):
                if t > 0:  # eq. 14: x_t = f(x_{t-1}, u_{t-1}); u_t = w_{t-1}
                    B[:, xcol(t)] = model.step(B[:, xcol(t - 1)], B[:, ucol(t - 1)])
                    B[:, ucol(t)] = W[t]
                if full:
                    prior_cov[t] = np.cov(B[:, xcol(t).start:ucol(t).stop], rowvar=False)
                x, u = B[:, xcol(t)], B[:, ucol(t)]
                vs.predict(x, u, t, out=predicted)
                predicted += V[t]
                ensemble_update(B[:, :end(t)], predicted, vs.observations[t])

        if full:
            controls_ens = B.reshape(N, H + 1, block)[..., nx:]
        else:
            controls_ens = B[:, nx:].reshape(N, H + 1, nu)
        if not np.all(np.isfinite(controls_ens)):
            self._previous = None
            raise FloatingPointError("enks: the ensemble became non-finite (the model or a constraint returned NaN or inf)")
        self._previous = np.array(controls_ens, dtype=np.float64)
        raw = self._previous.mean(axis=0)
        controls = np.clip(raw, problem.u_min, problem.u_max)
        info = {
            "control_spread": self._previous.std(axis=0, ddof=1),
            "raw_controls": raw,
            "raw_violation": float(problem.violation(problem.rollout(raw), raw)),
            "measurements": m,
        }
        if full:
            info["covariance"] = np.cov(B.astype(np.float64), rowvar=False)  # eq. 22, blocks [x_t; u_t]
            info["prediction_covariance"] = prior_cov  # eq. 15, per step
            info["smoothed_states"] = B.reshape(N, H + 1, block)[..., :nx].mean(axis=0).astype(np.float64)
        return Plan.from_controls(problem, controls, **info)
