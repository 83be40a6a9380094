"""NMPC recast as Bayesian estimation (Askari et al., sec. III-A, eq. 8-12).

The estimation planners (`enks`, and the particle planner) share this one definition of
the virtual system, so that they differ only in how they estimate it:

    x_{t+1} = f(x_t, u_t)                      the model
    u_{t+1} = w_t,           w_t ~ N(0, Q^{-1})  the control prior
    r_t     = x_t + v_t,     v_t ~ N(0, R^{-1})  the reference as a measurement
    0       = phi(g(x_t, u_t)) + eta_t,  eta_t ~ N(0, R_eta)   constraints as virtual measurements
    0       = phi(+-(u_t - u_{t-1}) / du_max - 1) + eta_t      rate limits (`Problem.du_max`), likewise

(eq. 8 and 10) with phi(s) = ln(1 + exp(beta s)) / alpha the softplus barrier (eq. 11),
stacked into the augmented system of eq. (12). A rate limit is a constraint on two
consecutive controls, |u_t - u_{t-1}| <= du_max, so its rows at step t read u_{t-1} as
well as [x_t; u_t] (u_{-1} = `Problem.u_prev`; without it they are not measured at t = 0);
each change is normalised by its limit, so that the barrier rises over the same fraction of
every limit, about 1 / beta of it (5 % at beta = 20; 20 % at enks's tuned 4.84). R may be only
positive semi-definite: the reference measurement is whitened, ``C x_t`` observed as
``C r_t`` with unit noise, where ``C' C = R`` and C has rank(R) rows, so a state with
zero weight is simply not measured.

At t = 0 the barriers of the constraints that depend on the state alone are not
measured (`Problem.binding`): x_0 is given, so such a measurement has the same value in
every member and no anomaly that the plan could answer; with the ego already past a
bound, its innovation (some 60 noise standard deviations) would be met only by the
perturbation noise and drive the controls far out of their bounds.
"""
from __future__ import annotations

import numpy as np

from .backend import numpy_ops
from .base import Problem
from .constraints import AffineFeatureConstraint


SOFTPLUS_CUT = 36.0  # beyond it ln(1 + e^z) equals z to double precision


def softplus(z, out=None):
    """ln(1 + e^z) without overflow: max(ln(1 + e^min(z, 36)), z), since ln(1 + e^z) > z
    everywhere and equals z to double precision beyond 36. Four cheap ufuncs: about 2.5x
    faster than np.logaddexp(0, z) on the small blocks the planners evaluate."""
    tmp = np.minimum(z, SOFTPLUS_CUT)
    np.exp(tmp, out=tmp)
    np.log1p(tmp, out=tmp)
    return np.maximum(tmp, z, out=out)


def softplus_barrier(s, alpha: float, beta: float):
    """phi(s) = ln(1 + exp(beta s)) / alpha (eq. 11)."""
    return softplus(beta * np.asarray(s)) / alpha


def whitening(weight: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """C with C' C = weight and rank(weight) rows (weight symmetric PSD)."""
    lam, vec = np.linalg.eigh(weight)
    keep = lam > tol * max(1.0, lam.max(initial=0.0))
    return (np.sqrt(lam[keep]) * vec[:, keep]).T


class VirtualSystem:
    """The virtual measurement model of one `Problem`.

    Measurements at step t, m = rank(R) + 2 nu (bounds, when `bound_barrier`) + sum(ng)
    + 2 n_rate (the rate limits, n_rate = the inputs with a finite `du_max`), observed as
    ``observations[t]``:

        h(x_t, u_t, t; u_{t-1}) = [C x_t;  phi(u_t - u_max); phi(u_min - u_t);  phi(g_1(x_t, u_t, t)); ...;
                                   phi(d_t - 1); phi(-d_t - 1)],   d_t = (u_t - u_{t-1}) / du_max

    (the h-bar of eq. 12b, with the rate rows last, d_t over the rate-limited inputs only).
    At t = 0 only the rows ``rows(0)`` are measured (m_0 = size_at(0) <= m): the barriers of
    state-only constraints are left out (`Problem.binding`), and so are the rate rows when
    there is no `Problem.u_prev`; with it, u_{-1} = u_prev. Without a rate limit
    (du_max None) there are no rate rows and u_{t-1} is never read.

    Everything affine in [x; u] (the reference map, the bounds, and the features of every
    `AffineFeatureConstraint`) comes from one matrix product per step; only the
    constraints' nonlinear rest and the barrier are evaluated after it.

    noise_std: (m,) standard deviation of each measurement's noise (1 for the whitened
               reference, sqrt(r_eta) for the barriers, rate rows included); ``noise_at(t)``
               gives step t's rows.
    rate_size: 2 n_rate, the rate rows (the last ones of h); 0 without a rate limit.
    control_chol: (nu, nu) L with L L' = Q^{-1}, so ``z @ L.T`` samples the control prior.
    """

    def __init__(self, problem: Problem, alpha: float, beta: float, r_eta: float, bound_barrier: bool = True,
                 dtype=np.float64):
        self.problem, self.alpha, self.beta = problem, float(alpha), float(beta)
        self.dtype = dtype = np.dtype(dtype).type
        nx, nu, H = problem.nx, problem.nu, problem.horizon
        C = whitening(problem.state_weight)
        self.C = C.astype(dtype)  # (rank R, nx) with C' C = R
        r = self.reference_size = C.shape[0]
        nb = 2 * nu if bound_barrier else 0
        self.affine = [c for c in problem.constraints if isinstance(c, AffineFeatureConstraint)]
        self.other = [c for c in problem.constraints if not isinstance(c, AffineFeatureConstraint)]
        q_total = sum(c.features for c in self.affine)
        # the affine map: [C x | u - u_max | u_min - u | features of each affine constraint]
        F = np.zeros((H + 1, nx + nu, r + nb + q_total))
        f = np.zeros((H + 1, r + nb + q_total))
        F[:, :nx, :r] = C.T
        if bound_barrier:
            F[:, nx:, r:r + nu], f[:, r:r + nu] = np.eye(nu), -problem.u_max
            F[:, nx:, r + nu:r + nb], f[:, r + nu:r + nb] = -np.eye(nu), problem.u_min
        col = r + nb
        for c in self.affine:
            F[:, :, col:col + c.features], f[:, col:col + c.features] = c.F, c.f
            col += c.features
        self._F, self._f = F.astype(dtype), f.astype(dtype)
        self._FT = None  # their transposes for `predict_all`, made on first use
        self._direct = r + nb  # measurements that are the affine map itself
        if problem.du_max is None:
            self._rate_inputs = None
            self.rate_size = 0
        else:
            self._rate_inputs = np.flatnonzero(np.isfinite(problem.du_max))
            self._rate_scale = (1.0 / problem.du_max[self._rate_inputs]).astype(dtype)
            self.rate_size = 2 * self._rate_inputs.size
            self._u_prev = None if problem.u_prev is None else problem.u_prev.astype(dtype)
        self.barrier_size = nb + problem.ng + self.rate_size
        self.size = r + self.barrier_size
        self.noise_std = np.concatenate([np.ones(r), np.full(self.barrier_size, np.sqrt(r_eta))]).astype(dtype)
        y = np.zeros((H + 1, self.size))
        y[:, :r] = problem.reference @ C.T
        self.observations = y.astype(dtype)
        # t = 0: drop the barriers of constraints that do not depend on u (x_0 is given)
        used = np.ones(self.size, dtype=bool)
        used[r + nb:r + nb + problem.ng] = problem.binding[0] if problem.ng else True
        if self.rate_size and problem.u_prev is None:  # no u_{-1}: nothing to hold u_0's change to
            used[self.size - self.rate_size:] = False
        self.used0 = used  # (m,) the rows measured at t = 0
        self._rows0 = None if used.all() else np.flatnonzero(used)
        try:
            self.control_chol = np.linalg.cholesky(np.linalg.inv(problem.input_weight)).astype(dtype)
        except np.linalg.LinAlgError:
            raise ValueError("input_weight must be positive definite here: the control prior is N(0, Q^-1)") from None

    def rows(self, t: int):
        """The measurement rows used at step t: an index array at t = 0 when some are left
        out, else ``slice(None)``."""
        return self._rows0 if t == 0 and self._rows0 is not None else slice(None)

    def size_at(self, t: int) -> int:
        """m_t, the number of measurements at step t (m, or fewer at t = 0)."""
        return self._rows0.size if t == 0 and self._rows0 is not None else self.size

    def observation(self, t: int) -> np.ndarray:
        """The measurement at step t, (m_t,)."""
        return self.observations[t, self.rows(t)]

    def noise_at(self, t: int) -> np.ndarray:
        """The noise standard deviations at step t, (m_t,)."""
        return self.noise_std[self.rows(t)]

    def predict(self, xu, t: int, out=None, u_before=None):
        """h for a batch of augmented states xu = [x, u] (N, nx+nu) -> (N, m_t), into `out` when given.

        u_before: (N, nu) each member's u_{t-1}, which the rate rows read at t >= 1 (required
        there when the problem is rate-limited, ignored otherwise); at t = 0 they read
        `Problem.u_prev`."""
        if t == 0 and self._rows0 is not None:
            full = self._predict(xu, 0, None, u_before)
            if out is None:
                return full[:, self._rows0]
            np.take(full, self._rows0, axis=1, out=out)
            return out
        return self._predict(xu, t, out, u_before)

    def _predict(self, xu, t: int, out=None, u_before=None):
        if out is None:
            out = np.empty((xu.shape[0], self.size), dtype=self.dtype)
        lin = xu @ self._F[t]
        lin += self._f[t]
        if self.rate_size:
            u = xu[..., self.problem.nx:]
            self._rate_arguments(u, self._before(u, t, u_before), out[..., self.size - self.rate_size:])
        return self._finish(xu, lin, t, out)

    def _before(self, u, t: int, u_before):
        """u_{t-1} for the rate rows at step t (u_prev at t = 0; u itself there without one,
        rows that are then not measured)."""
        if t == 0:
            return u if self._u_prev is None else self._u_prev
        if u_before is None:
            raise ValueError("VirtualSystem: the rate rows at t >= 1 need u_before, the members' u_{t-1}")
        return u_before

    def _rate_arguments(self, u, u_before, out):
        """The barrier arguments of the rate rows, [d - 1, -d - 1] with d = (u - u_before) /
        du_max over the rate-limited inputs, into `out` (..., 2 n_rate)."""
        i, n = self._rate_inputs, self._rate_inputs.size
        d = (u[..., i] - u_before[..., i]) * self._rate_scale
        np.subtract(d, 1.0, out=out[..., :n])
        np.negative(d, out=out[..., n:])
        out[..., n:] -= 1.0
        return out

    def rate_barrier(self, u_before, u):
        """phi of the rate rows for the change from u_before to u ((..., nu) each, broadcast)
        -> (..., 2 n_rate): what the rate rows of h measure at a step t >= 1."""
        u_before, u = np.broadcast_arrays(np.asarray(u_before, dtype=self.dtype), np.asarray(u, dtype=self.dtype))
        out = np.empty(u.shape[:-1] + (self.rate_size,), dtype=self.dtype)
        self._rate_arguments(u, u_before, out)
        out *= self.dtype(self.beta)
        softplus(out, out=out)
        out *= self.dtype(1.0 / self.alpha)
        return out

    def rate_log_likelihood(self, u_before, u):
        """The rate rows' part of log p(observation | ...) at a step t >= 1, up to a constant:
        -1/2 sum_j (phi_j / sqrt(r_eta))^2 over the rate rows (observed as 0) for the change
        from u_before to u ((..., nu) each, broadcast) -> (...); 0 without a rate limit."""
        if not self.rate_size:
            return np.zeros(np.broadcast_shapes(np.shape(u_before)[:-1], np.shape(u)[:-1]))
        r = self.rate_barrier(u_before, u) / self.noise_std[-1]
        return -0.5 * np.einsum("...j,...j->...", r, r)

    def predict_all(self, x, u, whitened: bool = False, buffers: dict | None = None, u_before=None):
        """h at every step at once for a batch of trajectories: x (H+1, N, nx), u (H+1, N, nu),
        step t in row t, -> (H+1, N, m), all m rows at t = 0 too (``used0`` says which count
        there). With `whitened`, (h - y) / std instead, the rows left out at t = 0 set to 0.
        u_before: (H+1, N, nu) the u_{t-1} the rate rows of step t read; default each
        trajectory's own, [u_prev; u_0; ...; u_{H-1}] (a caller that perturbs u_t alone, for
        a Jacobian, passes the unperturbed ones). Ignored without a rate limit.

        The result is a view of an (H+1, m, N) array: stored member-last, so that every
        elementwise pass of the constraints and the barrier runs over N contiguous members
        (with the feature axis last, numpy's inner loops would be 2-4 long), and its (H+1) m
        rows reshape into one (M, N) matrix without a copy. One batched product for the
        affine part and one barrier call for every step, instead of H+1 calls of `predict`.
        `buffers`: a dict the caller keeps between calls, so that the work arrays are reused
        (fresh ones of this size cost page faults on every call)."""
        H1, N = x.shape[:2]
        nx, m = self.problem.nx, self.size
        if self._FT is None:  # (H+1, q, nx), (H+1, q, nu), (H+1, q, 1): F_t' per step
            self._FT = tuple(np.ascontiguousarray(a) for a in (self._F[:, :nx, :].transpose(0, 2, 1),
                                                                 self._F[:, nx:, :].transpose(0, 2, 1),
                                                                 self._f[:, :, None]))
        Fx, Fu, f = (a[:H1] for a in self._FT)
        buffers = {} if buffers is None else buffers
        q = Fx.shape[1]
        lin = _buffer(buffers, "lin", (H1, q, N), self.dtype)
        tmp = _buffer(buffers, "lin_u", (H1, q, N), self.dtype)
        np.matmul(Fx, x.transpose(0, 2, 1), out=lin)
        lin += np.matmul(Fu, u.transpose(0, 2, 1), out=tmp)
        lin += f
        out = _buffer(buffers, "h", (H1, m, N), self.dtype).transpose(0, 2, 1)
        xu = np.concatenate([x, u], axis=-1) if self.other else None
        if self.rate_size:
            if u_before is None:
                first = u[:1] if self._u_prev is None else np.broadcast_to(self._u_prev, u[:1].shape)
                u_before = np.concatenate([first, u[:-1]], axis=0)
            self._rate_arguments(u, u_before, out[..., m - self.rate_size:])
        scale = 1.0 / self.alpha
        if whitened:  # every barrier row has the noise std sqrt(r_eta); the reference rows 1
            scale /= float(self.noise_std[-1]) if self.barrier_size else 1.0
        self._finish(xu, lin.transpose(0, 2, 1), np.arange(H1)[:, None], out, scale)
        if whitened:
            r = self.reference_size
            out[..., :r] -= self.observations[:H1, None, :r]  # the barriers are observed as 0
            if self._rows0 is not None:
                out[0][:, ~self.used0] = 0.0
        return out

    def _finish(self, xu, lin, t, out, scale=None):
        """The measurements from the affine features `lin` (..., q_all): the reference and
        bound rows are `lin` itself, the constraints' rest and the barrier (times `scale`,
        default 1 / alpha) follow. The rate rows' arguments are already in `out`'s last
        `rate_size` columns (`_rate_arguments`); the barrier is applied to them here with
        the others."""
        k = self._direct
        out[..., :k] = lin[..., :k]
        col, fcol = k, k
        for c in self.affine:
            out[..., col:col + c.ng] = c.from_features(lin[..., fcol:fcol + c.features], numpy_ops)
            col, fcol = col + c.ng, fcol + c.features
        if self.other:
            nx = self.problem.nx
            for c in self.other:
                out[..., col:col + c.ng] = c(xu[..., :nx], xu[..., nx:], t)
                col += c.ng
        barrier = out[..., self.reference_size:]
        barrier *= self.dtype(self.beta)
        softplus(barrier, out=barrier)  # phi, eq. (11)
        barrier *= self.dtype(1.0 / self.alpha if scale is None else scale)
        return out

    def log_likelihood(self, xu, t: int, u_before=None):
        """log p(observation(t) | x, u, u_{t-1}) up to a constant: -1/2 sum_j ((y_j - h_j) / std_j)^2.
        (N,); `u_before` as for `predict`."""
        r = (self.observation(t) - self.predict(xu, t, u_before=u_before)) / self.noise_at(t)
        return -0.5 * np.einsum("ij,ij->i", r, r)


def _buffer(buffers: dict, name: str, shape: tuple, dtype) -> np.ndarray:
    """buffers[name] if it has this shape and dtype, else a new one kept there."""
    array = buffers.get(name)
    if array is None or array.shape != shape or array.dtype != dtype:
        array = buffers[name] = np.empty(shape, dtype=dtype)
    return array
