"""NMPC by particle filtering and smoothing: the authors' earlier planner (two passes)."""
from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from . import stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number, limit_rates
from .virtual_system import VirtualSystem

SMOOTHERS = ("ffbs", "backward_simulation")


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (N,) drawn by systematic resampling (Kitagawa, 1996) from normalised weights (N,)."""
    N = weights.shape[0]
    positions = (rng.random() + np.arange(N)) / N
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard against round-off leaving the last position unmatched
    return np.searchsorted(cumulative, positions, side="right").clip(max=N - 1)


def normalise_log(logw: np.ndarray) -> np.ndarray:
    """exp(logw) / sum(exp(logw)) computed in the log domain (no underflow)."""
    logw = logw - np.max(logw, axis=-1, keepdims=True)
    w = np.exp(logw)
    return w / w.sum(axis=-1, keepdims=True)


def effective_sample_size(weights: np.ndarray) -> float:
    return float(1.0 / np.sum(weights ** 2))


class ParticlePlanner:
    """NMPC as Bayesian estimation solved by a particle filter forward and a smoother
    backward (Askari, Zeng and Fang, "Nonlinear model predictive control based on
    constraint-aware particle filtering/smoothing", ACC 2021; Askari et al., "Sampling-based
    nonlinear MPC of neural network dynamics with application to autonomous vehicle motion
    planning", ACC 2022), over the same virtual system as `enks`
    (`solvers.virtual_system`).

    Forward: a particle filter over [x_t; u_t]. Controls are drawn from the prior
    N(0, Q^{-1}) (bootstrap), or, with a warm start, from N(warm_start[t], Q^{-1}) and
    importance-corrected by prior / proposal, so the target is the same posterior either
    way; weights are the Gaussian likelihood of [r_t; 0] given [x_t; phi(g(x_t, u_t))],
    kept in the log domain; systematic resampling when the effective sample size falls
    below `resample_threshold` x N.

    Backward: the state transition x_{t+1} = f(x_t, u_t) is deterministic, so its density
    is a delta; the smoother replaces it by a Gaussian kernel on the measured states
    (whitened by R^{1/2}) whose width is `kernel_width` times the rms spread of the
    predicted particles at that step, which makes
    forward-filtering backward-smoothing reweighting (Doucet, Godsill and Andrieu, 2000;
    O(N^2 H), vectorised) or backward simulation (Godsill, Doucet and West, 2004) well
    defined; as the width shrinks both reduce to tracing each particle's ancestry. The
    plan is the smoothed mean of the controls, clipped to the bounds and, under rate limits,
    projected onto them step by step (`solvers.limit_rates`), and the states it gives under the model.

    Rate limits (`Problem.du_max`): the virtual system's rate rows at t measure
    u_t - u_{t-1}, a function of two consecutive states, so the joint posterior is
    prod_t p(z_t | z_{t-1}) l_t(z_t) r_t(u_{t-1}, u_t) with z_t = [x_t; u_t], l_t the other
    rows' likelihood and r_t the rate rows' (`VirtualSystem.rate_log_likelihood`; at t = 0,
    against u_prev). Forward, particle i at t is weighted by r_t(u_{t-1}^{a(i)}, u_t^i) with
    a(i) its ancestor (the particle its state was propagated from). Backward, since
    p(z_t | z_{t+1:H}, y_{0:H}) is proportional to p(z_t | y_{0:t}) p(z_{t+1} | z_t)
    r_{t+1}(u_t, u_{t+1}) (l_{t+1} and the control prior do not depend on z_t), the rate term is
    a pairwise factor beside the transition kernel: FFBS uses
    w_{t|H}^i = w_t^i sum_j w_{t+1|H}^j K_ij r_ij / sum_k w_t^k K_kj r_kj with
    r_ij = r_{t+1}(u_t^i, u_{t+1}^j), and backward simulation draws the ancestor of the
    chosen j with probability proportional to w_t^i K_ij r_ij. Without a rate limit r = 1.

    ensemble:           N, the number of particles (>= 2).
    resample_threshold: resample when ESS < threshold x N (0 never, 1 always).
    smoother:           "ffbs" (marginal reweighting) or "backward_simulation".
    trajectories:       backward-simulated trajectories (default N).
    kernel_width:       the smoothing kernel's width (see above).
    alpha, beta, r_eta: the softplus barrier and its noise, as for `enks` (beta = 5 here:
                        not tuned yet; `enks` was, to 20).
    bound_barrier:      include the control bounds as barrier measurements.
    """

    stochastic = True  # plans depend on the seed of `reset`

    def __init__(self, ensemble: int = 200, resample_threshold: float = 0.5, smoother: str = "ffbs",
                 trajectories: int | None = None, kernel_width: float = 0.05, alpha: float = 1.0, beta: float = 5.0,
                 r_eta: float = 0.01, bound_barrier: bool = True):
        check_integer("particle", "ensemble", ensemble, 2)
        if not (isinstance(resample_threshold, (int, float)) and 0.0 <= resample_threshold <= 1.0):
            raise ValueError(f"particle: resample_threshold must be in [0, 1], got {resample_threshold!r}")
        if smoother not in SMOOTHERS:
            raise ValueError(f"particle: smoother must be one of {', '.join(SMOOTHERS)}, got {smoother!r}")
        if trajectories is not None:
            check_integer("particle", "trajectories", trajectories, 1)
        for key, value in (("kernel_width", kernel_width), ("alpha", alpha), ("beta", beta), ("r_eta", r_eta)):
            check_number("particle", key, value)
        self.ensemble, self.resample_threshold, self.smoother = int(ensemble), float(resample_threshold), smoother
        self.trajectories = int(trajectories) if trajectories is not None else int(ensemble)
        self.kernel_width, self.alpha, self.beta, self.r_eta = float(kernel_width), float(alpha), float(beta), float(r_eta)
        self.bound_barrier = check_flag("particle", "bound_barrier", bound_barrier)
        self.name = stable_name("particle", ParticlePlanner, ("ensemble",), ensemble=self.ensemble,
                                resample_threshold=self.resample_threshold, smoother=self.smoother,
                                trajectories=None if trajectories is None else self.trajectories,
                                kernel_width=self.kernel_width, alpha=self.alpha, beta=self.beta, r_eta=self.r_eta,
                                bound_barrier=self.bound_barrier)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def plan(self, problem: Problem) -> Plan:
        vs = VirtualSystem(problem, self.alpha, self.beta, self.r_eta, self.bound_barrier)
        rng, N, H, nx, nu = self._rng, self.ensemble, problem.horizon, problem.nx, problem.nu
        L = vs.control_chol  # L L' = Q^{-1}
        Q = problem.input_weight
        centre = problem.warm_start if problem.warm_start is not None else np.zeros((H + 1, nu))
        controls = centre[:, None, :] + rng.standard_normal((H + 1, N, nu)) @ L.T  # proposal draws
        # log prior - log proposal (both Gaussian with covariance Q^{-1}); 0 for the bootstrap
        d_prior = np.einsum("tni,ij,tnj->tn", controls, Q, controls)
        shifted = controls - centre[:, None, :]
        correction = -0.5 * d_prior + 0.5 * np.einsum("tni,ij,tnj->tn", shifted, Q, shifted)

        # forward: the filter's particles [x_t, u_t] and normalised weights at each t
        xu = np.empty((H + 1, N, nx + nu))
        predicted = np.empty((H + 1, N, nx))  # predicted[t][i] = f(x_{t-1}^i, u_{t-1}^i)
        W = np.empty((H + 1, N))
        resampled = 0
        with np.errstate(all="ignore"):
            xu[0, :, :nx] = problem.x0
            base = np.zeros(N)
            for t in range(H + 1):
                if t > 0:
                    predicted[t] = problem.model.step(xu[t - 1, :, :nx], xu[t - 1, :, nx:])
                    if effective_sample_size(W[t - 1]) < self.resample_threshold * N:
                        parents, base = systematic_resample(W[t - 1], rng), np.full(N, -np.log(N))
                        resampled += 1
                    else:
                        parents, base = np.arange(N), np.log(W[t - 1])
                    xu[t, :, :nx] = predicted[t][parents]
                xu[t, :, nx:] = controls[t]
                # the rate rows at t weigh u_t^i against its ancestor's u_{t-1}
                before = xu[t - 1, parents, nx:] if t > 0 and vs.rate_size else None
                W[t] = normalise_log(base + vs.log_likelihood(xu[t], t, u_before=before) + correction[t])
            if not (np.all(np.isfinite(xu)) and np.all(np.isfinite(W))):
                raise FloatingPointError("particle: non-finite particles or weights "
                                         "(the model or a constraint returned NaN or inf)")
            smooth = self._ffbs if self.smoother == "ffbs" else self._backward_simulation
            mean_controls = smooth(vs, xu, predicted, W)
        ess = 1.0 / np.sum(W ** 2, axis=1)
        controls = limit_rates(problem, mean_controls)  # the bounds' clip; under rate limits, projected onto them too
        return Plan.from_controls(problem, controls, ess=ess, min_ess=float(ess.min()), resampled=resampled,
                                  raw_controls=mean_controls)

    def _log_kernel(self, vs, x_next, predicted_next):
        """log K[i, j] = -|C (x_{t+1}^j - f(x_t^i, u_t^i))|^2 / (2 h^2): (N, N), with
        h = kernel_width x the rms spread of the predictions (whitened by C)."""
        C = vs.C
        a, b = predicted_next @ C.T, x_next @ C.T
        h2 = self.kernel_width ** 2 * max(float(a.var(axis=0).mean()), 1e-300)
        d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
        return -0.5 * np.maximum(d2, 0.0) / h2

    def _log_pairwise(self, vs, xu, predicted, t, later):
        """The backward pass's log pairwise factor between particle i at t and particle j at
        t+1 (j over the indices `later`): the transition kernel (`_log_kernel`) plus the rate
        rows' log-likelihood of the change from u_t^i to u_{t+1}^j (none without a rate
        limit). (N, len(later))."""
        nx = vs.problem.nx
        logK = self._log_kernel(vs, xu[t + 1, later, :nx], predicted[t + 1])
        if vs.rate_size:
            logK += vs.rate_log_likelihood(xu[t, :, None, nx:], xu[t + 1, later, nx:][None])
        return logK

    def _ffbs(self, vs, xu, predicted, W):
        """Marginal smoothed weights w_{t|H}, backwards; the smoothed control means (H+1, nu)."""
        H, nx = xu.shape[0] - 1, vs.problem.nx
        logs = np.log(W[H])
        means = np.empty((H + 1, xu.shape[2] - nx))
        means[H] = np.exp(logs) @ xu[H, :, nx:]
        for t in range(H - 1, -1, -1):
            logK = self._log_pairwise(vs, xu, predicted, t, slice(None))  # (i at t, j at t+1)
            logw = np.log(W[t])
            denominator = logsumexp(logw[:, None] + logK, axis=0)  # (j,)
            logs = logw + logsumexp(logK + (logs - denominator)[None, :], axis=1)
            logs -= logsumexp(logs, axis=0)
            means[t] = np.exp(logs) @ xu[t, :, nx:]
        return means

    def _backward_simulation(self, vs, xu, predicted, W):
        """Mean controls of `trajectories` trajectories drawn backwards from the smoothing distribution."""
        rng, M, H, nx = self._rng, self.trajectories, xu.shape[0] - 1, vs.problem.nx
        j = rng.choice(W.shape[1], size=M, p=W[H])
        means = np.empty((H + 1, xu.shape[2] - nx))
        means[H] = xu[H, j, nx:].mean(axis=0)
        for t in range(H - 1, -1, -1):
            logK = self._log_pairwise(vs, xu, predicted, t, j)  # (i, m)
            p = normalise_log((np.log(W[t])[:, None] + logK).T)  # (m, i)
            cumulative = np.cumsum(p, axis=1)
            j = (cumulative < rng.random(M)[:, None]).sum(axis=1).clip(max=W.shape[1] - 1)
            means[t] = xu[t, j, nx:].mean(axis=0)
        return means
