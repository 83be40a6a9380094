"""Real-time-iteration NMPC: one Gauss-Newton SQP step per planning step, its QP solved by OSQP."""
from __future__ import annotations

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number
from .ipopt import BuildCache, Shooting

OK = ("solved", "solved inaccurate")


class _Pattern:
    """A fixed sparsity pattern, given as (row, col) triplets in the order its values come
    in, and the permutation that puts values in that order into CSC order."""

    def __init__(self, rows: list, cols: list, shape: tuple[int, int]):
        import scipy.sparse as sp

        rows, cols = np.concatenate(rows), np.concatenate(cols)
        order = sp.coo_matrix((np.arange(1.0, rows.size + 1), (rows, cols)), shape=shape).tocsc()
        order.sort_indices()
        if order.nnz != rows.size:
            raise AssertionError("duplicate entries in a QP pattern")
        self.perm = order.data.astype(np.int64) - 1
        self.indices, self.indptr, self.shape = order.indices, order.indptr, shape

    def data(self, values: np.ndarray) -> np.ndarray:
        """`values` (in triplet order) in CSC order: what OSQP's ``update(Ax=...)`` takes."""
        return values[self.perm]

    def matrix(self, values: np.ndarray):
        import scipy.sparse as sp

        return sp.csc_matrix((self.data(values), self.indices, self.indptr), shape=self.shape)


class _QP:
    """The Gauss-Newton QP of one problem structure in the step dw = w - w_bar around a
    linearisation point w_bar = (X_bar, U_bar) (layout and rows of `Shooting`):

        min  1/2 dw' P dw + q' dw,   P = 2 blockdiag(R, .., R, Q, .., Q),  q = grad J(w_bar)
        s.t. dX_0 = x0 - X_bar_0
             A_t dX_t + B_t dU_t - dX_{t+1} = X_bar_{t+1} - f(X_bar_t, U_bar_t)
             g_c,t + G_c,t [dX_t; dU_t] <= 0                  (binding rows; others free)
             u_min - U_bar_t <= dU_t <= u_max - U_bar_t

    with [A_t B_t] and G_c,t the Jacobians at w_bar. The cost is quadratic, so P is its
    exact Hessian; the Gauss-Newton step leaves out the constraints' curvature. The
    pattern (dense stage blocks) is fixed, so between solves only values change
    (OSQP ``update``); rows: those of `Shooting`, then the control bounds (nu (H+1)).
    """

    def __init__(self, problem: Problem, settings: dict):
        import osqp

        self.shooting = sh = Shooting(problem, jacobians=True)
        H, nx, nu = sh.H, sh.nx, sh.nu
        nz, n_x, t = nx + nu, nx * (H + 1), np.arange(H + 1)
        self.n = n_x + nu * (H + 1)
        zcol = np.hstack([t[:, None] * nx + np.arange(nx), n_x + t[:, None] * nu + np.arange(nu)])  # (H+1, nz)

        def blocks(first_row, steps, ng):  # dense (ng, nz) blocks on z_t, rows first_row + t ng + j
            r = first_row + np.arange(steps)[:, None] * ng + np.arange(ng)
            return np.repeat(r[..., None], nz, axis=2).ravel(), np.broadcast_to(zcol[:steps, None], (steps, ng, nz)).ravel()

        rows, cols = [np.arange(nx)], [np.arange(nx)]
        r, c = blocks(nx, H, nx)
        rows += [r, nx + np.arange(nx * H)]
        cols += [c, nx + np.arange(nx * H)]  # -I on X_{t+1}
        first = sh.n_eq
        for ng in sh.constraint_sizes:
            r, c = blocks(first, H + 1, ng)
            rows.append(r)
            cols.append(c)
            first += ng * (H + 1)
        rows.append(first + np.arange(nu * (H + 1)))
        cols.append(n_x + np.arange(nu * (H + 1)))
        self.m = first + nu * (H + 1)
        self.A = _Pattern(rows, cols, (self.m, self.n))
        ix, iu = np.triu_indices(nx), np.triu_indices(nu)
        self.P = _Pattern([(t[:, None] * nx + ix[0]).ravel(), (n_x + t[:, None] * nu + iu[0]).ravel()],
                          [(t[:, None] * nx + ix[1]).ravel(), (n_x + t[:, None] * nu + iu[1]).ravel()], (self.n, self.n))
        self._triu = (ix, iu)
        self.solver = osqp.OSQP()
        data = self.linearise(problem, *sh.initial_guess(problem))
        self.solver.setup(self.P.matrix(data["Px"]), data["q"], self.A.matrix(data["Ax"]), data["l"], data["u"],
                          **settings)

    def linearise(self, problem: Problem, states: np.ndarray, controls: np.ndarray, constrained: bool = True) -> dict:
        """The QP's values at w_bar = (states (H+1, nx), controls (H+1, nu)), in triplet
        order: Px, Ax, q, l, u. Not `constrained`: every constraint row free."""
        sh = self.shooting
        H, nx, nu = sh.H, sh.nx, sh.nu
        X, U = states.T, controls.T
        f, J = (np.array(v) for v in sh.step_jac(X[:, :H], U[:, :H]))
        Ax = [np.ones(nx), J.reshape(nx, H, nx + nu).transpose(1, 0, 2).ravel(), -np.ones(nx * H)]
        gap = np.concatenate([problem.x0 - states[0], (states[1:] - f.T).ravel()])
        g = []
        for fun, theta in zip(sh.constraints, sh.theta(problem)):
            G, JG = (np.array(v) for v in fun(X, U, theta))
            ng = G.shape[0]
            Ax.append(JG.reshape(ng, H + 1, nx + nu).transpose(1, 0, 2).ravel())
            g.append(G.T.ravel())
        Ax.append(np.ones(nu * (H + 1)))
        upper = sh.constraint_upper(problem) if constrained else np.full(sh.n_ineq, np.inf)
        g_upper = np.where(np.isinf(upper), np.inf, -np.concatenate(g)) if g else upper
        R, Q = problem.state_weight, problem.input_weight
        (ix, iu) = self._triu
        return {
            "Px": np.concatenate([np.tile(2 * R[ix], H + 1), np.tile(2 * Q[iu], H + 1)]),
            "Ax": np.concatenate(Ax),
            "q": np.concatenate([(2 * (states - problem.reference) @ R).ravel(), (2 * controls @ Q).ravel()]),
            "l": np.concatenate([gap, np.full(sh.n_ineq, -np.inf), (problem.u_min - controls).ravel()]),
            "u": np.concatenate([gap, g_upper, (problem.u_max - controls).ravel()]),
        }

    def solve(self, data: dict, y0: np.ndarray):
        """Update the values, warm-start (dw = 0, multipliers y0) and solve: OSQP's result."""
        self.solver.update(Px=self.P.data(data["Px"]), Ax=self.A.data(data["Ax"]), q=data["q"], l=data["l"],
                           u=data["u"])
        self.solver.warm_start(x=np.zeros(self.n), y=y0)
        return self.solver.solve(raise_error=False)

    def shift_duals(self, y: np.ndarray, problem: Problem) -> np.ndarray:
        """The QP's multipliers moved one step earlier (`Shooting.shift_duals`, whose sign
        conventions OSQP's y shares: +y on an active upper bound)."""
        sh, split = self.shooting, self.m - self.shooting.nu * (self.shooting.H + 1)
        return np.concatenate([sh.shift_duals(y[:split], problem), sh.shift_control_duals(y[split:])])


class SQPRTI:
    """Real-time-iteration NMPC (Diehl, Bock and Schloeder, SIAM J. Control Optim., 2005;
    as acados' SQP_RTI, Verschueren et al., Math. Prog. Comp., 2022): each planning step
    takes one Gauss-Newton SQP step of the direct multiple-shooting NLP (Bock and Plitt,
    1984) from the previous solution shifted by one step, with x_0 the measured state.

    The dynamics (``problem.model.casadi_step``) and every constraint are linearised with
    CasADi (Andersson et al., Math. Prog. Comp., 2019) around that point; the QP (`_QP`:
    the cost's exact Hessian 2 blockdiag(R, Q), the linearised dynamics as equalities, the
    linearised binding constraints (`Problem.binding`) as inequalities, the control bounds
    hard) is solved by OSQP (Stellato et al., Math. Prog. Comp., 2020), warm-started from
    the previous QP's multipliers shifted, and the full step is taken. The CasADi functions
    and the QP's fixed sparsity pattern are built in `prepare` (untimed; parametric
    constraints once per structure, others per constraint object as in `solvers.ipopt`);
    `plan` only evaluates, updates values and solves. The first step, or one without a warm
    start, linearises around ``problem.warm_start`` (or zero controls) rolled out, and first
    takes ``cold_iter`` steps with the constraints left out, towards the reference: on
    `overtake` at H = 60 the zero-control rollout runs through the slow vehicles, where the
    collision constraint's gradient vanishes and the linearised QP is infeasible.

    Status "ok" when OSQP reports "solved" or "solved inaccurate" (its tolerances met only
    at its relaxed level within qp_max_iter: the step of a real-time iteration is an
    approximation by design, and the plan is judged by its own prediction); otherwise
    OSQP's status, and the plan is the linearisation point's controls.

    max_iter:    SQP iterations per planning step (1: the real-time iteration; more
                 converge to a local optimum of the NLP, like Ipopt's).
    tol:         with max_iter > 1, stop once the step's largest entry is below tol.
    eps_abs, eps_rel: OSQP's absolute and relative tolerances.
    qp_max_iter: OSQP's ADMM iteration limit.
    warm_start:  start OSQP from the shifted multipliers of the previous QP (else zeros).
    cold_iter:   constraint-free SQP steps before the first one on a cold start (see above).
    """

    def __init__(self, max_iter: int = 1, tol: float = 1e-8, eps_abs: float = 1e-5, eps_rel: float = 1e-5,
                 qp_max_iter: int = 4000, warm_start: bool = True, cold_iter: int = 3):
        self.max_iter = check_integer("sqp_rti", "max_iter", max_iter, 1)
        self.qp_max_iter = check_integer("sqp_rti", "qp_max_iter", qp_max_iter, 1)
        self.cold_iter = check_integer("sqp_rti", "cold_iter", cold_iter, 0)
        self.tol = check_number("sqp_rti", "tol", tol, strict=False)
        self.eps_abs = check_number("sqp_rti", "eps_abs", eps_abs)
        self.eps_rel = check_number("sqp_rti", "eps_rel", eps_rel)
        self.warm_start = check_flag("sqp_rti", "warm_start", warm_start)
        self.name = stable_name("sqp_rti", SQPRTI, max_iter=self.max_iter, tol=self.tol, eps_abs=self.eps_abs,
                                eps_rel=self.eps_rel, qp_max_iter=self.qp_max_iter, warm_start=self.warm_start,
                                cold_iter=self.cold_iter)
        self._qps = BuildCache(lambda problem: _QP(problem, self._settings()))
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._last = None  # (structure key, states, controls, y) of the previous plan

    def _settings(self) -> dict:
        return {"eps_abs": self.eps_abs, "eps_rel": self.eps_rel, "max_iter": self.qp_max_iter, "verbose": False,
                "warm_starting": True, "polishing": False}

    def _qp(self, problem: Problem):
        return self._qps.get(problem)

    def prepare(self, problem: Problem) -> None:
        """Build (untimed, once) the CasADi functions and the QP for this problem's structure."""
        self._qp(problem)

    def plan(self, problem: Problem) -> Plan:
        key, qp = self._qp(problem)
        warm = self._last is not None and self._last[0] == key and problem.warm_start is not None
        point = qp.shooting.initial_guess(problem, self._last[1:3] if warm else None)
        y = qp.shift_duals(self._last[3], problem) if warm and self.warm_start else np.zeros(qp.m)
        counts = {"qp_iterations": 0, "sqp_iterations": 0}
        if not warm:  # first reach the reference: a linearisation deep inside an obstacle can make the QP infeasible
            point, y, qp_status = self._iterate(problem, qp, point, y, self.cold_iter, counts, constrained=False)
        point, y, qp_status = self._iterate(problem, qp, point, y, self.max_iter, counts)
        status = "ok" if qp_status in OK else qp_status
        self._last = (key, *point, y) if status == "ok" else None
        states, controls = point
        return Plan.from_controls(problem, np.clip(controls, problem.u_min, problem.u_max), status=status,
                                  qp_status=qp_status, shooting_states=states, **counts)

    def _iterate(self, problem: Problem, qp: _QP, point, y, iterations: int, counts: dict, constrained: bool = True):
        """Up to `iterations` full Gauss-Newton SQP steps from point = (states, controls):
        -> the last point, its multipliers and the last QP's status."""
        states, controls = point
        qp_status = "unsolved"
        for _ in range(iterations):
            result = qp.solve(qp.linearise(problem, states, controls, constrained), y)
            qp_status = result.info.status
            counts["sqp_iterations"] += 1
            counts["qp_iterations"] += int(result.info.iter)
            if qp_status not in OK:
                break
            dX, dU = qp.shooting.unpack(result.x)
            states, controls, y = states + dX, controls + dU, result.y
            if np.abs(result.x).max() < self.tol:
                break
        return (states, controls), y, qp_status
