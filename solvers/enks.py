"""The Ensemble Kalman Motion Planner: NMPC solved by the paper's sequential ensemble
Kalman smoother (Algorithm 1), with the ensemble variants the measurements support.

Equation numbers are those of the paper (Askari, Wang, Deshpande and Fang), counted in
/work/shared/paper/enks_motion_planning.tex: the NMPC problem (7), the virtual system (8),
the barrier measurement (10) with the softplus (11), the augmented system (12), the
propagation (17), the prediction sample statistics (18a-b) and trajectory covariance (19),
the perturbed measurement (20) and its statistics (21), the cross-covariance (22), the
update (23), the smoothed mean and covariance (24a-b).

The Gauss-Newton smoother of the same virtual system is another method and another
planner: `solvers.ieks`. ``scheme="iterative"`` is an iterative ensemble smoother of the same
virtual system (`EnKS._plan_iterative`): a variant of `enks`, not Algorithm 1, and named so.
"""
from __future__ import annotations

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number, limit_rates
from .virtual_system import VirtualSystem


def ensemble_update(Z: np.ndarray, predicted: np.ndarray, observation: np.ndarray) -> None:
    """The perturbed-measurement ensemble Kalman update (paper eq. 20-23) of Z (N, d), in place.

    predicted: (N, m) perturbed predicted measurements, h(z^i) + v^i (eq. 20).
    observation: (m,) the measurement.

    z^i += P_zy P_y^{-1} (y - y^i) (eq. 23), with the sample covariances of eq. (21b) and
    (22). The 1/(N-1) factors cancel, and A_y' A_z = A_y' Z because the anomalies A_y sum
    to zero, so Z need not be centred. With N - 1 < m the sample P_y is singular and a
    least-squares solve (the pseudo-inverse) is used. The planner's default path applies
    the same update in ensemble space (`EnKS._smooth_fast`).
    """
    A = predicted - predicted.mean(axis=0)
    Z += (observation - predicted) @ _solve(A.T @ A, A.T @ Z, A.shape[0])


def _correlated(white: np.ndarray, rho: float) -> np.ndarray:
    """Standard normal draws (N, T, nu) made a stationary AR(1) along axis 1, z_0 = w_0 and
    z_t = rho z_{t-1} + sqrt(1 - rho^2) w_t: unit variance at every t, correlation rho^|t-s|
    between steps t and s. rho = 0 returns the draws themselves."""
    if rho == 0.0:
        return white
    out = np.empty_like(white)
    out[:, 0] = white[:, 0]
    gain = np.sqrt(1.0 - rho * rho)
    for t in range(1, white.shape[1]):
        out[:, t] = rho * out[:, t - 1] + gain * white[:, t]
    return out


def _inverse_root(M: np.ndarray, floor: float) -> np.ndarray:
    """M^{-1/2} of a symmetric M = P + G'G whose eigenvalues are at least `floor`, P's
    smallest (Weyl: adding G'G >= 0 lowers none). Round-off with a large G'G (a stiff barrier)
    puts some below it, even below zero, where the root would be NaN: they are raised to it."""
    lam, vec = np.linalg.eigh(M)
    return (vec / np.sqrt(np.maximum(lam, floor))) @ vec.T


SCHEMES = ("sequential", "iterative")
LOCALISATIONS = ("none", "causal")
ITERATIONS = 3  # the iterative scheme's default K
SUBSPACE_RCOND = 1e-10  # singular values of the anomalies below this fraction of the largest span nothing
# the iterative scheme's Levenberg-Marquardt damping (Chen and Oliver 2013): its start each
# plan, its factor after a step that fails (up) or is taken (down), its floor, and the tries per iteration
LM_START, LM_FACTOR, LM_MIN, LM_TRIES = 1.0, 10.0, 1e-6, 4


class EnKS:
    """Ensemble Kalman Motion Planner (Askari, Wang, Deshpande and Fang, "Motion Planning for
    Autonomous Vehicles: When Model Predictive Control Meets Ensemble Kalman Smoothing"):
    the paper's Algorithm 1, the sequential ensemble Kalman smoother of Evensen and van
    Leeuwen (MWR, 2000) on the virtual system of `solvers.virtual_system`.

    The NMPC problem (7) becomes the virtual system (12); one forward pass over t = 0..H
    propagates the ensemble of augmented states [x_t; u_t] (eq. 17), forms perturbed
    predicted measurements (eq. 20) and updates every member of the stacked trajectory
    with the cross-covariance gain (eq. 22-23). The plan is the smoothed mean (24a) of the
    controls, clipped to the bounds (the barrier is soft) and, under rate limits
    (`Problem.du_max`), projected onto them step by step (`solvers.limit_rates`, as the
    sampling planners' plans are), and the states it gives under ``problem.model``. At t = 0 the barriers of state-only constraints are not measured
    (x_0 is given; see `solvers.virtual_system`). The warm start is Algorithm 1's (lines
    6-10): u_0's members are the previous solve's smoothed u_1 members, re-centred on
    ``problem.warm_start[0]``; the other blocks are drawn from the prior.

    Rate limits (`Problem.du_max`) are the virtual system's barrier measurements of
    u_t - u_{t-1}: at step t each member's predicted measurement uses its own u_{t-1} as it
    stands after the update at t-1 (u_prev at t = 0), and the update at t, like every
    update, corrects the whole stacked trajectory, u_{t-1} included, with sample statistics
    alone. The barrier alone may leave the smoothed mean breaking them (one pass at a small
    N often does; ES-MDA passes help), so the plan is then projected onto them
    (`solvers.limit_rates`), as said above; ``raw_controls`` keeps the mean before it.

    Two exact shortcuts keep the default path at a few small matrix products per step:
    past blocks never feed the future, so only the newest [x_t; u_t] is updated in full
    and every older control's final mean is accumulated in ensemble space (the plan is
    the same, to rounding: see `_smooth_fast`); and covariances are formed only when
    asked (``return_covariance``, which runs the literal update of every block).

    ensemble:          N, ensemble members (>= 2; more than the measurement count m per
                       step is best: below it the sample P_y is singular, a least-squares gain).
    alpha, beta:       the softplus barrier phi(s) = ln(1 + exp(beta s)) / alpha (eq. 11).
    r_eta:             variance of the barrier measurement noise eta (R_eta = r_eta I, eq. 10).
    init_spread:       scale of the first control ensemble's spread, in units of the prior
                       std Q^{-1/2}, when there is no previous ensemble to warm start from
                       (the iterative scheme: of its anomalies before the first transform).
    bound_barrier:     include the control bounds (eq. 5) as barrier measurements.
    passes:            K >= 1 passes over the horizon (ES-MDA, Emerick and Reynolds,
                       Computers & Geosciences 2013): each pass starts from the previous
                       pass's smoothed control ensemble, its measurement noise covariance
                       multiplied by alpha_i = K (sum 1/alpha_i = 1: the passes together
                       assimilate the data once, so for a linear-Gaussian problem K passes
                       equal one as N -> inf), perturbations redrawn each pass. K = 1:
                       Algorithm 1.
    fixed_draws:       the same random numbers at every planning step (common random numbers:
                       the generator restarts from the seed of `reset` at each `plan`), so the
                       Monte Carlo error of consecutive plans is correlated and the applied
                       controls change less from step to step. False: fresh draws each
                       step (Algorithm 1).
    scheme:            "sequential": Algorithm 1 (with `passes`, ES-MDA). "iterative": the
                       iterative ensemble smoother of `_plan_iterative` over the whole horizon
                       at once (Gauss-Newton in the ensemble's subspace with the anomalies'
                       own sensitivities, Chen and Oliver 2013; the transform form of the
                       IEnKS, Bocquet and Sakov 2014), for `iterations` iterations. Not
                       Algorithm 1: its rows say ``scheme=iterative``.
    iterations:        K >= 1, the iterative scheme's iterations (default 3); refused with
                       the sequential scheme, where it would change nothing.
    cold_iterations:   the iterative scheme's iterations for a plan with no warm start (the
                       first plan, and each after the closed loop fell back to the brake),
                       where the iterate starts from zero controls far from the optimum;
                       None: `iterations`. The other plans start from the previous plan
                       shifted and keep K.
    relaxation:        g in [0, 1], the iterative scheme's relaxation of each transform to the
                       prior's anomalies (RTPP, Zhang, Snyder and Sun, MWR 2004): T = (1 - g)
                       T_post + g I, so the spread stays at least g times the prior's; 0: the
                       IEnKS's transform, 1: the prior's anomalies throughout.
    localisation:      the iterative scheme's: "none" (the step in the draws' span, every
                       sensitivity from one regression) or "causal" (localisation in time:
                       the residuals of step t regressed on u_0..u_t alone, `_causal_regression`,
                       and the step taken in every control's coordinates, so that it may leave
                       the draws' span when N - 1 < n).
    draw_correlation:  rho in [0, 1), the iterative scheme's: the draws' correlation from one
                       step of the horizon to the next (each control a stationary AR(1) along
                       the horizon, so every control's marginal is still the prior's). The draws
                       only span the subspace the steps search, the prior in J is the exact one,
                       so this changes where an ensemble with N - 1 < n looks (smooth control
                       corrections, as the coloured noise of iCEM, Pinneri et al., CoRL 2020),
                       not the objective. 0: independent draws, the prior's own.
    dtype:             "float64" or "float32" (the model is cast when it offers ``astype``).
    return_covariance: put the smoothed trajectory covariance (eq. 24b) and each step's
                       prediction covariance (eq. 18b) into ``Plan.info``.
    The generator is seeded by `reset(seed)` (the closed loop's run seed), never by an option.
    """

    stochastic = True  # plans depend on the seed of `reset`

    def __init__(self, ensemble: int = 200, alpha: float = 1.0, beta: float = 20.0, r_eta: float = 0.01,
                 init_spread: float = 1.0, bound_barrier: bool = True, passes: int = 1, fixed_draws: bool = False,
                 scheme: str = "sequential", iterations: int | None = None, cold_iterations: int | None = None,
                 relaxation: float = 0.0,
                 localisation: str = "none", draw_correlation: float = 0.0,
                 dtype: str = "float64",
                 return_covariance: bool = False):
        check_integer("enks", "ensemble", ensemble, 2)
        check_integer("enks", "passes", passes, 1)
        if scheme not in SCHEMES:
            raise ValueError(f"enks: scheme must be one of {', '.join(map(repr, SCHEMES))}, got {scheme!r}")
        if scheme == "sequential":
            for key, value, default in (("iterations", iterations, None), ("cold_iterations", cold_iterations, None),
                                        ("relaxation", relaxation, 0.0),
                                        ("localisation", localisation, "none"), ("draw_correlation", draw_correlation, 0.0)):
                if value != default:
                    raise ValueError(f"enks: {key}={value!r} is the iterative scheme's; the sequential "
                                     "scheme (Algorithm 1) takes passes")
        else:
            iterations = ITERATIONS if iterations is None else iterations
            check_integer("enks", "iterations", iterations, 1)
            if cold_iterations is not None:
                check_integer("enks", "cold_iterations", cold_iterations, 1)
                cold_iterations = None if int(cold_iterations) == int(iterations) else int(cold_iterations)
            check_number("enks", "relaxation", relaxation, strict=False)
            if not 0.0 <= relaxation <= 1.0:
                raise ValueError(f"enks: relaxation must be in [0, 1], got {relaxation!r}")
            check_number("enks", "draw_correlation", draw_correlation, strict=False)
            if not 0.0 <= draw_correlation < 1.0:
                raise ValueError(f"enks: draw_correlation must be in [0, 1), got {draw_correlation!r}")
            if localisation not in LOCALISATIONS:
                raise ValueError(f"enks: localisation must be one of {', '.join(map(repr, LOCALISATIONS))}, "
                                 f"got {localisation!r}")
            if localisation == "causal" and draw_correlation != 0.0:
                # the causal step whitens the draws by the prior as if they were independent
                raise ValueError(f"enks: draw_correlation={draw_correlation!r} is for localisation='none'; "
                                 "the causal localisation takes independent draws")
            for key, value, default in (("passes", passes, 1), ("return_covariance", return_covariance, False)):
                if value != default:
                    raise ValueError(f"enks: {key}={value!r} is the sequential scheme's; scheme='iterative' "
                                     "takes iterations")
        for key, value in (("alpha", alpha), ("beta", beta), ("r_eta", r_eta), ("init_spread", init_spread)):
            check_number("enks", key, value)
        if dtype not in ("float64", "float32"):
            raise ValueError(f"enks: dtype must be one of 'float64', 'float32', got {dtype!r}")
        self.ensemble, self.alpha, self.beta, self.r_eta = int(ensemble), float(alpha), float(beta), float(r_eta)
        self.init_spread, self.bound_barrier = float(init_spread), check_flag("enks", "bound_barrier", bound_barrier)
        self.passes, self.dtype = int(passes), dtype
        self.scheme, self.iterations = scheme, None if iterations is None else int(iterations)
        self.cold_iterations = cold_iterations
        self.relaxation, self.localisation = float(relaxation), localisation
        self.draw_correlation = float(draw_correlation)
        self.return_covariance = check_flag("enks", "return_covariance", return_covariance)
        self.fixed_draws = check_flag("enks", "fixed_draws", fixed_draws)
        self.name = stable_name("enks", EnKS, ("ensemble",), ensemble=self.ensemble, alpha=self.alpha, beta=self.beta,
                                r_eta=self.r_eta, init_spread=self.init_spread, bound_barrier=self.bound_barrier,
                                passes=self.passes, fixed_draws=self.fixed_draws, scheme=self.scheme,
                                iterations=self.iterations, cold_iterations=self.cold_iterations,
                                relaxation=self.relaxation,
                                localisation=self.localisation, draw_correlation=self.draw_correlation,
                                dtype=self.dtype)
        self._models = {}
        self.reset(0)

    @staticmethod
    def key_options(options: dict) -> dict:
        """One spelling for a results key: the iterative scheme's default iterations spelled
        out or left as None run the same, and so do cold_iterations equal to them or None."""
        if options.get("scheme") == "iterative" and options.get("iterations") is None:
            options["iterations"] = ITERATIONS
        if options.get("cold_iterations") is not None and options.get("cold_iterations") == options.get("iterations"):
            options["cold_iterations"] = None
        return options

    def reset(self, seed: int) -> None:
        self._seed = seed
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

    def _normal(self, shape) -> np.ndarray:
        """Standard normal draws from the planner's generator (one place, for the profile)."""
        return self._rng.standard_normal(shape)

    def _first_controls(self, problem: Problem, noise: np.ndarray) -> np.ndarray:
        """u_0^i (N, nu): Algorithm 1 lines 6-10."""
        prev = self._previous
        if problem.warm_start is not None and prev is not None and prev.shape == noise.shape:
            # the previous solve's smoothed u_1 members, re-centred on the warm start the caller gives
            return problem.warm_start[0] + (prev - prev.mean(axis=0))
        centre = problem.warm_start[0] if problem.warm_start is not None else 0.0
        return centre + self.init_spread * noise

    def plan(self, problem: Problem) -> Plan:
        if self.fixed_draws:
            self._rng = np.random.default_rng(self._seed)
        dtype = np.dtype(self.dtype).type
        vs = VirtualSystem(problem, self.alpha, self.beta, self.r_eta, self.bound_barrier, dtype)
        if self.scheme == "iterative":
            return self._plan_iterative(problem, vs)
        N, H, nu, m = self.ensemble, problem.horizon, problem.nu, vs.size
        U = (self._normal((H + 1, N, nu)) @ vs.control_chol.T).astype(dtype)  # control prior w_t (eq. 17)
        model = self._model(problem.model)
        smooth = self._smooth_full if self.return_covariance else self._smooth_fast
        with np.errstate(all="ignore"):
            U[0] = self._first_controls(problem, U[0])
            scale = np.sqrt(float(self.passes))  # ES-MDA's alpha_i = K for every pass (1 for Algorithm 1)
            for k in range(self.passes):
                # measurement perturbations v_t (eq. 20), redrawn each pass
                V = (self._normal((H + 1, N, m)) * (vs.noise_std * dtype(scale))).astype(dtype, copy=False)
                last = k == self.passes - 1
                raw, ensemble, u1, info = smooth(problem, vs, model, U, V, not last)
                if not last:
                    U = ensemble
        if not (np.all(np.isfinite(raw)) and np.all(np.isfinite(u1))):
            self._previous = None
            raise FloatingPointError("enks: the ensemble became non-finite (the model or a constraint returned NaN or inf)")
        self._previous = u1
        return _plan_from_mean(problem, raw, measurements=m, passes=self.passes, **info)

    def _plan_iterative(self, problem: Problem, vs: VirtualSystem) -> Plan:
        """The iterative ensemble smoother (``scheme="iterative"``) of the virtual system over
        the whole horizon: K = `iterations` Levenberg-Marquardt iterations on its negative
        log-posterior

            J(U) = 1/2 ||e(U)||^2 + 1/2 sum_t u_t' Q u_t,   e = R^{-1/2} (h(X(U), U) - y)

        (the objective `solvers.ieks` minimises with Jacobians), with every sensitivity taken
        from the ensemble's own anomalies, never from a derivative.

        The anomalies S_0 (n x N, n = (H+1) nu, columns summing to zero, scaled by
        1/sqrt(N-1)) are N draws from the control prior N(0, Q^{-1}) of eq. (8), times
        `init_spread` (with `draw_correlation` rho, each control's draws correlated rho^|t-s|
        across steps of the horizon, the marginals unchanged); S_0 = W diag(s) V' (SVD, rank r <= min(n, N - 1)), and every iterate
        stays in U_0 + range(W), the span of the draws. The anomalies of iteration k are
        S_k = W C_k V' (C_0 = diag(s)). Iteration k rolls out the mean U_k and its N members
        U_k + sqrt(N-1) S_k e_j; with Y_k their residual anomalies (M x N, /sqrt(N-1)),
        e(U_k + W c) ~ e(U_k) + G_k c, G_k = Y_k V C_k^{-1}, is the ensemble's linear
        regression on its own spread (the average sensitivity of EnRML, Chen and Oliver,
        Comput. Geosci. 2013; Y_k projected onto the anomalies' row space, Evensen et al.,
        Front. Appl. Math. Stat. 2019, which matters once N - 1 > n). The step is their
        Levenberg-Marquardt step with the exact prior term, P = W' blockdiag(Q) W:

            ((1 + lambda) P + G_k' G_k) c = -(W' blockdiag(Q) U_k + G_k' e(U_k)),

        taken only if J(U_k + W c) < J(U_k); else lambda grows tenfold and the step is solved
        again, at most LM_TRIES times (the LM_TRIES candidates rolled out in one batch), and
        the iterations stop where none lowers J. A step taken divides lambda by ten (Chen and
        Oliver's schedule; lambda starts at LM_START each plan). The mean's residual is its own,
        e(U_k), not the members' average (the regression's slope is the ensemble's).

        Then the anomalies become those of the Gauss-Newton posterior in the subspace, the
        IEnKS's transform form (Bocquet and Sakov, QJRMS 2014) with the same exact prior as
        the step: C_post = (P + G_k' G_k)^{-1/2}, so S S' = W (P + G'G)^{-1} W'; with no
        information (G = 0) and N - 1 >= n this is the prior Q^{-1} itself. `relaxation` g
        relaxes it to the first anomalies (RTPP, Zhang, Snyder and Sun, MWR 2004),
        C_{k+1} = (1 - g) C_post + g C_0, so the spread never falls below g times the
        prior's draws. The reported ``control_spread`` is that of C_K (the posterior at the
        last iterate whose ensemble was rolled out).

        U_0 is the warm start (the previous plan shifted), else zero controls. The plan is
        the last iterate, clipped to the bounds and projected onto the rate limits as
        Algorithm 1's plan is. A plan costs at most K (N + 1) + K LM_TRIES rollouts (fewer
        where no step lowers J and the iterations stop). For a linear model without barriers,
        e is affine and the damped steps converge to the optimum of the subspace: with
        N - 1 >= n, the exact optimum (`tests/test_enks_iterative.py`).

        With `localisation="causal"` the sensitivities come from `_causal_regression` (G, M x n,
        each step's rows regressed on its past controls), the step is taken in every control's
        coordinates (P = blockdiag(Q)), and the next anomalies are the draws whitened by the
        prior and coloured by (P + G'G)^{-1/2}: their covariance is that posterior's in
        expectation over the draws, exactly so only when N - 1 >= n."""
        N, H, nu = self.ensemble, problem.horizon, problem.nu
        n = (H + 1) * nu
        model = self._model(problem.model)
        Q = problem.input_weight
        root = np.sqrt(N - 1.0)

        def q_times(X):  # (n, r) -> blockdiag(Q) X
            return np.einsum("ij,tjr->tir", Q, X.reshape(H + 1, nu, -1)).reshape(n, -1)

        draws = (_correlated(self._normal((N, H + 1, nu)), self.draw_correlation) @ vs.control_chol.T) * self.init_spread
        draws -= draws.mean(axis=0)
        W, s, Vt = np.linalg.svd(draws.reshape(N, n).T / root, full_matrices=False)  # S_0 = W diag(s) V'
        keep = s > SUBSPACE_RCOND * s[0]
        W, s, Vt = W[:, keep], s[keep], Vt[keep]
        C0 = np.diag(s)
        S0 = W @ C0 @ Vt  # the draws' anomalies (n, N)
        local = self.localisation == "causal"
        if local:  # the step in every control's coordinates, with the sensitivities regressed per step
            basis = np.eye(n)
            Q_root = np.linalg.cholesky(Q).T  # Q_root' Q_root = Q
            whitened = (Q_root @ S0.reshape(H + 1, nu, N)).reshape(n, N) / self.init_spread  # the draws, whitened by the prior
        else:  # the step in the draws' span, coordinates c with du = W c
            basis = W
        QB = q_times(basis)
        P = basis.T @ QB  # the exact prior's precision in the step's coordinates
        P_floor = np.linalg.eigvalsh(P)[0]
        C, S = C0, S0
        U = np.zeros((H + 1, nu)) if problem.warm_start is None else problem.warm_start.astype(np.float64)
        iterations = self.cold_iterations if problem.warm_start is None and self.cold_iterations else self.iterations
        buffers, history, lam, steps, nonfinite = {}, [], LM_START, 0, 0
        with np.errstate(all="ignore"):
            for k in range(iterations):
                members = np.concatenate(
                    [U[:, None, :], U[:, None, :] + root * S.reshape(H + 1, nu, N).transpose(0, 2, 1)], axis=1)
                J, E = self._objective(problem, vs, model, members, buffers)
                if k == 0:
                    history.append(float(J[0]))
                if not np.all(np.isfinite(E)):  # a member left the model's range: no regression from it
                    nonfinite = int((~np.isfinite(E)).any(axis=0).sum())
                    break
                Y = E[:, 1:] - E[:, 1:].mean(axis=1, keepdims=True)
                if local:
                    G = _causal_regression(Y / root, S, vs.size, nu)
                else:
                    G = np.linalg.solve(C.T, (Y @ Vt.T).T).T / root  # Y S^+ in the coordinates c: Y V C^{-1}
                GtG = G.T @ G
                grad = QB.T @ U.ravel() + G.T @ E[:, 0]
                # the steps at lambda, 10 lambda, ... in one batched rollout; the first that lowers J is
                # taken (what trying them one by one would take, at one rollout's cost)
                dampings = lam * LM_FACTOR ** np.arange(LM_TRIES)
                trials = np.stack([U + (basis @ np.linalg.solve((1.0 + d) * P + GtG, -grad)).reshape(H + 1, nu)
                                   for d in dampings], axis=1)  # (H+1, LM_TRIES, nu)
                J_trials = self._objective(problem, vs, model, trials, buffers)[0]
                lower = np.flatnonzero(J_trials < history[-1])
                if lower.size:
                    i = int(lower[0])
                    U, lam, steps = trials[:, i], max(dampings[i] / LM_FACTOR, LM_MIN), steps + 1
                    history.append(float(J_trials[i]))
                else:
                    lam = dampings[-1] * LM_FACTOR
                post_root = _inverse_root(P + GtG, P_floor)  # (P + G'G)^{-1/2}
                if local:  # the whitened draws coloured by the posterior
                    S = (1.0 - self.relaxation) * (post_root @ whitened) + self.relaxation * S0
                else:
                    C = (1.0 - self.relaxation) * post_root + self.relaxation * C0
                    S = W @ C @ Vt
                if len(history) < k + 2:  # no step lowered J: U is where the ensemble cannot improve it
                    break
        raw = np.array(U, dtype=np.float64)
        if not (np.all(np.isfinite(raw)) and np.isfinite(history[-1])):
            raise FloatingPointError("enks: the iterative smoother's objective became non-finite "
                                     "(the model or a constraint returned NaN or inf)")
        self._previous = None
        spread = np.sqrt((S ** 2).sum(axis=1)).reshape(H + 1, nu)  # the members' std of every control
        return _plan_from_mean(problem, raw, measurements=vs.size, iterations=iterations, steps_taken=steps,
                               nonfinite_members=nonfinite, objective=history[-1], objective_start=history[0],
                               damping=lam, u0_spread=spread[0], control_spread=spread)

    def _objective(self, problem, vs, model, controls, buffers):
        """J (B,) and the whitened residuals e (M, B) of B control trajectories (H+1, B, nu),
        rolled out from x_0 under the model (the measurements of `VirtualSystem.predict_all`,
        the rows left out at t = 0 as zeros)."""
        H1, B, nu = controls.shape
        dtype = vs.dtype
        u = np.ascontiguousarray(controls, dtype=dtype)
        X = np.empty((H1, B, problem.nx), dtype=dtype)
        X[0] = problem.x0
        for t in range(1, H1):
            X[t] = model.step(X[t - 1], u[t - 1])  # eq. (17)
        h = vs.predict_all(X, u, whitened=True, buffers=buffers)  # (H+1, B, m), a view of (H+1, m, B)
        E = h.transpose(0, 2, 1).reshape(H1 * vs.size, B).astype(np.float64)
        effort = np.einsum("tbi,ij,tbj->b", controls, problem.input_weight, controls)
        return 0.5 * (np.einsum("mb,mb->b", E, E) + effort), E

    def _gain(self, vs, t: int, h: np.ndarray, YV: np.ndarray, average: np.ndarray):
        """(D_t, G_t), (N, m_t) and (m_t, N), with this step's update Z <- Z + D_t (G_t Z)
        (eq. 20-23).

        h: (N, m_t) the predicted measurements h(z^i), overwritten. YV: (H+1, N, m) the
        perturbed observations y - v^i. average: (N,) 1/N.

        D_t = y - (h(z^i) + v^i) the innovations, written into h; G_t = P_t^{-1} A_t' with
        A_t the anomalies of h + v (= mean(D_t) - D_t) and P_t = A_t' A_t (the 1/(N-1) of
        eq. 21b and 22 cancel). The update left-multiplies the (N, d) ensemble by the
        N x N matrix I + D_t G_t, so the backward accumulation of `_smooth_fast` holds.
        """
        N = h.shape[0]
        np.subtract(YV[t] if t > 0 or vs.size_at(0) == vs.size else YV[0][:, vs.rows(0)], h, out=h)
        A = average @ h - h
        return h, _solve(A.T @ A, A.T, N)

    def _smooth_fast(self, problem, vs, model, U, V, keep=False):
        """One forward pass with the updates kept in ensemble space.

        U: (H+1, N, nu) the pass's control ensemble before any update; V: (H+1, N, m) the
        measurement perturbations; keep: also return every control block's smoothed
        ensemble (H+1, N, nu) (else None), the next ES-MDA pass's prior.

        Each update is Z <- T_t Z with T_t = I + D_t G_t (N x N; `_gain`). Only the newest
        [x_t; u_t] (and u_0, u_1, whose ensembles the info and the warm start need; every
        block with `keep`) are updated in full; every other control block is stored as it
        stood after its own update, and its final mean is v_s u_s with
        v_s = 1'/N T_H ... T_{s+1} = v_{s+1} + (v_{s+1} D_{s+1}) G_{s+1}, accumulated
        backwards in O(N m) per step. The rate rows at t read u_{t-1} as stored after T_{t-1}
        (stored[t-1], the members the literal update holds at that point); that T_t then
        moves u_{t-1} as well is what v_{t-1} = v_t T_t accounts for, as for every block.
        """
        N, H, nx, nu = self.ensemble, problem.horizon, problem.nx, problem.nu
        m = vs.size
        dtype = U.dtype
        slots = H + 1 if keep else min(2, H + 1)
        # active columns: x_t, u_t, then copies of u_0, u_1, ... once they exist
        Z = np.empty((N, nx + nu + slots * nu), dtype=dtype)
        average = np.full(N, 1.0 / N, dtype=dtype)
        YV = vs.observations[:, None, :] - V  # y - v^i for every t at once
        x, u = Z[:, :nx], Z[:, nx:nx + nu]
        stored = np.empty((H + 1, N, nu), dtype=dtype)
        D = np.empty((H + 1, N, m), dtype=dtype)
        G = np.empty((H + 1, m, N), dtype=dtype)
        x[:] = problem.x0
        u[:] = U[0]
        active = nx + nu
        for t in range(H + 1):
            if t > 0:
                x[:] = model.step(x, u)  # eq. (17)
                u[:] = U[t]
            # the backward pass needs D_t, G_t for t >= 1 only (and m_0 may be smaller than m)
            ht = D[t] if t > 0 else np.empty((N, vs.size_at(0)), dtype=dtype)
            # the rate rows read u_{t-1} as it stood after its own update T_{t-1}: stored[t-1];
            # T_t below then corrects u_{t-1} too, through the backward accumulation. Without
            # rate rows the call is the one it always was.
            before = {"u_before": stored[t - 1]} if vs.rate_size and t > 0 else {}
            vs.predict(Z[:, :nx + nu], t, out=ht, **before)
            Dt, Gt = self._gain(vs, t, ht, YV, average)
            if t > 0:
                if Dt is not ht:
                    D[t] = Dt
                G[t] = Gt
            Za = Z[:, :active]
            Za += Dt @ (Gt @ Za)
            stored[t] = u
            if t < slots:  # keep u_t in the active set from now on
                Z[:, nx + (t + 1) * nu:nx + (t + 2) * nu] = u
                active = nx + (t + 2) * nu
        u0 = Z[:, nx + nu:nx + 2 * nu].astype(np.float64)
        u1 = Z[:, nx + 2 * nu:nx + 3 * nu].astype(np.float64) if H >= 1 else u0
        info = {"u0_spread": u0.std(axis=0, ddof=1)}
        if keep:
            ensemble = Z[:, nx + nu:].reshape(N, H + 1, nu).transpose(1, 0, 2).copy()
            return ensemble.mean(axis=1).astype(np.float64), ensemble, u1, info
        means = np.empty((H + 1, nu))
        v = average
        means[H] = v @ stored[H]
        for s in range(H - 1, -1, -1):
            v = v + (v @ D[s + 1]) @ G[s + 1]
            means[s] = v @ stored[s]
        return means, None, u1, info

    def _smooth_full(self, problem, vs, model, U, V, keep=False):
        """The literal forward pass (eq. 17-24): every block [x_t; u_t] kept and updated,
        covariances formed. Same arguments and results as `_smooth_fast`."""
        N, H, nx, nu = self.ensemble, problem.horizon, problem.nx, problem.nu
        block = nx + nu
        B = np.empty((N, (H + 1) * block), dtype=U.dtype)
        blocks = B.reshape(N, H + 1, block)
        prior_cov = np.empty((H + 1, block, block))
        blocks[:, 0, :nx] = problem.x0
        blocks[:, 0, nx:] = U[0]
        for t in range(H + 1):
            if t > 0:  # eq. (17): x_t = f(x_{t-1}, u_{t-1}); u_t = w_{t-1}
                blocks[:, t, :nx] = model.step(blocks[:, t - 1, :nx], blocks[:, t - 1, nx:])
                blocks[:, t, nx:] = U[t]
            prior_cov[t] = np.cov(blocks[:, t], rowvar=False)  # eq. (18b)
            # the rate rows read u_{t-1} as updated so far (through step t-1)
            before = {"u_before": blocks[:, t - 1, nx:]} if vs.rate_size and t > 0 else {}
            predicted = vs.predict(blocks[:, t], t, **before)
            predicted += V[t][:, vs.rows(t)]  # eq. (20)
            ensemble_update(B[:, :(t + 1) * block], predicted, vs.observation(t))
        controls = blocks[..., nx:].astype(np.float64)
        info = {
            "u0_spread": controls[:, 0].std(axis=0, ddof=1),
            "control_spread": controls.std(axis=0, ddof=1),
            "covariance": np.cov(B.astype(np.float64), rowvar=False),  # eq. (24b), blocks [x_t; u_t]
            "prediction_covariance": prior_cov,
            "smoothed_states": blocks[..., :nx].mean(axis=0).astype(np.float64),
        }
        ensemble = blocks[..., nx:].transpose(1, 0, 2).copy() if keep else None
        return controls.mean(axis=0), ensemble, controls[:, 1] if H >= 1 else controls[:, 0], info



def _plan_from_mean(problem: Problem, raw: np.ndarray, **info) -> Plan:
    """The plan from a smoother's mean controls `raw`: clipped to the bounds and, under rate
    limits, projected onto them (`solvers.limit_rates`); ``raw_controls`` and how far `raw`
    left the bounds go into its info beside `info`."""
    violation = float(np.maximum(raw - problem.u_max, problem.u_min - raw).max(initial=0.0))
    return Plan.from_controls(problem, limit_rates(problem, raw), raw_controls=raw, raw_bound_violation=violation, **info)


def _causal_regression(Y: np.ndarray, S: np.ndarray, m: int, nu: int) -> np.ndarray:
    """The sensitivities G (M, n) of the residuals to the controls, regressed step by step on
    the controls that can move them: the m rows of step t on the anomalies of u_0..u_t alone,
    G_t = Y_t S_{0..t}^+ (least squares, the minimum-norm solution where N - 1 < (t+1) nu),
    and zero on u_{t+1}.. (x_t depends on u_0..u_{t-1}, the rate rows on u_{t-1}, u_t).
    Y: (M, N) residual anomalies, M = (H+1) m, rows step by step; S: (n, N) control anomalies,
    n = (H+1) nu; both scaled alike. Localisation in time, the ensemble smoother's analogue of
    distance-based localisation in space: no sample correlation with a future control is kept."""
    H1 = S.shape[0] // nu
    G = np.zeros((H1 * m, H1 * nu))
    for t in range(H1):
        k = (t + 1) * nu
        rows = slice(t * m, (t + 1) * m)
        G[rows, :k] = np.linalg.lstsq(S[:k].T, Y[rows].T, rcond=None)[0].T
    return G


def _solve(P: np.ndarray, rhs: np.ndarray, members: int) -> np.ndarray:
    """P^{-1} rhs for the sample covariance P (m, m) of `members` anomalies; least squares
    when P is rank-deficient (members - 1 < m). numpy's own LAPACK, not scipy's: calling
    into a second OpenBLAS between numpy's products made its thread pools contend and
    cost ~25x the arithmetic on these tiny matrices."""
    if members - 1 >= P.shape[0]:
        return np.linalg.solve(P, rhs)
    return np.linalg.lstsq(P, rhs, rcond=None)[0]
