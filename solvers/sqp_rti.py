"""Real-time-iteration NMPC: one Gauss-Newton SQP step per planning step, its QP solved by OSQP."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number
from .ipopt import BuildCache, Shooting, _float_slack, check_after_rejection

OK = ("solved", "solved inaccurate")
EIGEN_FLOOR = 1e-8  # the smallest eigenvalue a stage block of the cold start's Hessian keeps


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
    (OSQP ``update``); rows: those of `Shooting`, then the control bounds (nu (H+1)), then,
    where the problem limits rates (`Problem.du_max`), `Shooting`'s rate rows in the step,

             -du_max[i] <= (U_bar_t - U_bar_{t-1})[i] + dU_t[i] - dU_{t-1}[i] <= du_max[i]

    (t = 1..H, and t = 0 with U_bar_{-1} = u_prev and dU_{-1} = 0 when u_prev is given):
    linear in U, so exact at every linearisation point, coefficients +-1 whatever the data
    (the pattern stays fixed), du_max and u_prev in l and u; hard, also with `slack`, and
    kept on the constraint-free steps (`linearise` with ``constrained`` False).

    A second OSQP instance (`solve` with ``blocks``, set up with `cold_settings`) takes the
    same rows with P = blockdiag(P_0, .., P_H) of dense stage blocks on (x_t, u_t): the
    Hessian of the Lagrangian, the constraints' curvature weighted by their multipliers
    included (`exact_hessian`), for the cold start's SQP.

    With `slack` = w > 0 (and constraints) the L1 exact penalty of `solvers.ipopt._NLP`:
    n_s = n_ineq slack variables s after dw, in the constraint rows' layout, each QP's own
    (values, not steps), cost w sum(s) and no curvature, the linearised rows
    g_c,t + G_c,t dz_t - s_c,t <= 0, and n_s rows 0 <= s <= inf last (after the control
    bounds and the rate rows)
    (0 <= s <= 0 on rows that are free: not binding, or every row on a constraint-free
    step). The rows before them, and so the multipliers `exact_hessian` reads, keep their
    places; s adds no curvature to the Lagrangian.

    OSQP's ADMM is not invariant to how s is scaled, and no one scaling served both cases
    (`solve`). In penalty units, sigma = w s (cost sum(sigma), rows ... - sigma / w <= 0),
    the QPs of a feasible problem took about what the hard ones took (on `overtake` at step
    40, the ego 20 m behind the slow vehicle and its own lane as reference, H = 20, w = 1e4:
    250 ADMM iterations for the cold start against 175 hard, where s itself took over
    200,000), while those of an infeasible one diverged (sigma -> 1e10, or OSQP certifies the
    hard rows' infeasibility, which holds there to 1 / w); in constraint units, s, those took
    175-300. So a QP is solved in penalty units first and, if OSQP does not solve it, again in
    constraint units: the same QP, so the same solution either way, at the cost of the first
    try (~125 iterations at w = 1e4, where OSQP certifies; the whole iteration limit at
    w <~ 1e3, where it does not). The values of `linearise` are in penalty units; `solve`
    gives x and y in them too. ``n_w`` is the size of dw, ``n`` of the QP's variables, ``m``
    of its rows.
    """

    def __init__(self, problem: Problem, settings: dict, cold_settings: dict | None = None, slack: float = 0.0):
        import osqp

        self.shooting = sh = Shooting(problem, jacobians=True, hessians=cold_settings is not None)
        H, nx, nu = sh.H, sh.nx, sh.nu
        nz, n_x, t = nx + nu, nx * (H + 1), np.arange(H + 1)
        self.slack, self.n_s = float(slack), sh.n_ineq if slack > 0 else 0
        self.n_w = n_x + nu * (H + 1)
        self.n = self.n_w + self.n_s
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
        if sh.n_rate:  # +1 on dU_t[i] in each rate row, -1 on dU_{t-1}[i] where t >= 1 (at t = 0 u_prev is data)
            nr = sh.rate_inputs.size
            steps = np.arange(0 if sh.rate_first else 1, H + 1)
            rate_rows = self.m + np.arange(sh.n_rate)
            on = (n_x + steps[:, None] * nu + sh.rate_inputs).ravel()
            rows += [rate_rows, rate_rows[nr:] if sh.rate_first else rate_rows]
            cols += [on, on[nr:] - nu if sh.rate_first else on - nu]
            self.m += sh.n_rate
        if self.n_s:  # -I / w on sigma in the constraint rows, then the rows that bound it
            slack_cols = self.n_w + np.arange(self.n_s)
            rows += [sh.n_eq + np.arange(self.n_s), self.m + np.arange(self.n_s)]
            cols += [slack_cols, slack_cols]
            self.m += self.n_s
        self.A = _Pattern(rows, cols, (self.m, self.n))
        ix, iu = np.triu_indices(nx), np.triu_indices(nu)
        self.P = _Pattern([(t[:, None] * nx + ix[0]).ravel(), (n_x + t[:, None] * nu + iu[0]).ravel()],
                          [(t[:, None] * nx + ix[1]).ravel(), (n_x + t[:, None] * nu + iu[1]).ravel()], (self.n, self.n))
        self._triu = (ix, iu)
        self.solver = osqp.OSQP()
        data = self.linearise(problem, *sh.initial_guess(problem))
        self.solver.setup(self.P.matrix(data["Px"]), data["q"], self.A.matrix(data["Ax"]), data["l"], data["u"],
                          **settings)
        self.exact = None
        if cold_settings is not None:
            iz = np.triu_indices(nz)
            self.P_full = _Pattern([zcol[:, iz[0]].ravel()], [zcol[:, iz[1]].ravel()], (self.n, self.n))
            self._triu_full = iz
            self.exact = osqp.OSQP()
            gauss_newton = np.zeros((H + 1, nz, nz))
            gauss_newton[:, :nx, :nx], gauss_newton[:, nx:, nx:] = 2 * problem.state_weight, 2 * problem.input_weight
            self.exact.setup(self.P_full.matrix(gauss_newton[:, iz[0], iz[1]].ravel()), data["q"],
                             self.A.matrix(data["Ax"]), data["l"], data["u"], **cold_settings)

    def linearise(self, problem: Problem, states: np.ndarray, controls: np.ndarray, constrained: bool = True) -> dict:
        """The QP's values at w_bar = (states (H+1, nx), controls (H+1, nu)), in triplet
        order: Px, Ax, q, l, u. Not `constrained`: every constraint row free (the rate rows
        kept)."""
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
        if sh.n_rate:
            Ax += [np.ones(sh.n_rate), -np.ones(sh.n_rate - sh.rate_first * sh.rate_inputs.size)]
        upper = sh.constraint_upper(problem) if constrained else np.full(sh.n_ineq, np.inf)
        g_upper = np.where(np.isinf(upper), np.inf, -np.concatenate(g)) if g else upper
        R, Q = problem.state_weight, problem.input_weight
        (ix, iu) = self._triu
        data = {
            "Px": np.concatenate([np.tile(2 * R[ix], H + 1), np.tile(2 * Q[iu], H + 1)]),
            "Ax": np.concatenate(Ax),
            "q": np.concatenate([(2 * (states - problem.reference) @ R).ravel(), (2 * controls @ Q).ravel()]),
            "l": np.concatenate([gap, np.full(sh.n_ineq, -np.inf), (problem.u_min - controls).ravel()]),
            "u": np.concatenate([gap, g_upper, (problem.u_max - controls).ravel()]),
        }
        if sh.n_rate:  # -du <= (U_bar_t - U_bar_{t-1}) + (dU_t - dU_{t-1}) <= du, exact (linear in U)
            du, change = sh.rate_limits(problem), sh.rate_changes(problem, controls)
            data["l"] = np.concatenate([data["l"], -du - change])
            data["u"] = np.concatenate([data["u"], du - change])
        if self.n_s:  # sigma enters its rows with -1 / w, costs 1 each, is >= 0 (pinned to 0 where its row is free)
            data["Ax"] = np.concatenate([data["Ax"], np.full(self.n_s, -1.0 / self.slack), np.ones(self.n_s)])
            data["q"] = np.concatenate([data["q"], np.ones(self.n_s)])
            data["l"] = np.concatenate([data["l"], np.zeros(self.n_s)])
            data["u"] = np.concatenate([data["u"], np.where(np.isinf(upper), 0.0, np.inf)])
        return data

    def exact_hessian(self, problem: Problem, states: np.ndarray, controls: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(H+1, nx+nu, nx+nu) the stage blocks of the Lagrangian's Hessian at w_bar =
        (states, controls) with the QP multipliers `y` (OSQP's, whose Lagrangian is
        J + y' c(w) for the rows c: the dynamics rows f(x_t, u_t) - x_{t+1}, the constraint
        rows g_c,t; the bounds and rate rows are linear): 2 blockdiag(R, Q) + sum_i mu_t,i
        d^2 f_i + sum_j lam_t,j d^2 g_j, each block projected onto the positive semi-definite
        cone (its negative eigenvalues raised to EIGEN_FLOOR, as acados' "PROJECT"
        regularisation), since OSQP takes a convex QP only."""
        sh = self.shooting
        H, nx, nu = sh.H, sh.nx, sh.nu
        nz = nx + nu
        X, U = states.T, controls.T
        blocks = np.zeros((H + 1, nz, nz))
        blocks[:, :nx, :nx] += 2 * problem.state_weight
        blocks[:, nx:, nx:] += 2 * problem.input_weight
        mu = y[nx:sh.n_eq].reshape(H, nx).T
        blocks[:H] += np.array(sh.step_hess(X[:, :H], U[:, :H], mu)).reshape(nz, H, nz).transpose(1, 0, 2)
        start = sh.n_eq
        for fun, theta, ng in zip(sh.constraint_hessians, sh.theta(problem), sh.constraint_sizes):
            lam = y[start:start + ng * (H + 1)].reshape(H + 1, ng).T
            blocks += np.array(fun(X, U, theta, lam)).reshape(nz, H + 1, nz).transpose(1, 0, 2)
            start += ng * (H + 1)
        blocks = 0.5 * (blocks + blocks.transpose(0, 2, 1))
        w, V = np.linalg.eigh(blocks)
        return np.einsum("tij,tj,tkj->tik", V, np.maximum(w, EIGEN_FLOOR), V)

    def solve(self, data: dict, y0: np.ndarray, blocks: np.ndarray | None = None):
        """Update the values, warm-start (dw = 0, multipliers y0) and solve: OSQP's result.
        With `blocks` (`exact_hessian`), the QP with that P, by the second instance. With
        slacks, a QP that OSQP does not solve in penalty units is solved again in constraint
        units (see the class): the result then has x, y in penalty units, ``info.status``
        and ``info.iter`` (both solves' iterations)."""
        if blocks is None:
            solver, Px = self.solver, self.P.data(data["Px"])
        else:
            iz = self._triu_full
            solver, Px = self.exact, self.P_full.data(blocks[:, iz[0], iz[1]].ravel())
        solver.update(Px=Px, Ax=self.A.data(data["Ax"]), q=data["q"], l=data["l"], u=data["u"])
        solver.warm_start(x=np.zeros(self.n), y=y0)
        result = solver.solve(raise_error=False)
        if not self.n_s or result.info.status in OK:
            return result
        # s = sigma / w: its column in the rows is -1 (not -1 / w), its cost w (not 1), the
        # multipliers of its bounds w times those of sigma's
        w, Ax, q, bound_rows = self.slack, data["Ax"].copy(), data["q"].copy(), slice(self.m - self.n_s, self.m)
        Ax[-2 * self.n_s:-self.n_s], q[self.n_w:] = -1.0, w
        y = y0.copy()
        y[bound_rows] *= w
        solver.update(Ax=self.A.data(Ax), q=q)
        solver.warm_start(x=np.zeros(self.n), y=y)
        second = solver.solve(raise_error=False)
        x, y = second.x.copy(), second.y.copy()
        x[self.n_w:] *= w
        y[bound_rows] /= w
        return SimpleNamespace(x=x, y=y, info=SimpleNamespace(status=second.info.status,
                                                              iter=result.info.iter + second.info.iter))

    def shift_duals(self, y: np.ndarray, problem: Problem) -> np.ndarray:
        """The QP's multipliers moved one step earlier (`Shooting.shift_duals`, whose sign
        conventions OSQP's y shares: +y on an active upper bound); the rate rows' per step
        (`Shooting.shift_rate_rows`); the slack rows' per row as the constraint rows'
        (`Shooting.shift_rows`)."""
        sh = self.shooting
        split = sh.n_eq + sh.n_ineq
        controls = slice(split, split + sh.nu * (sh.H + 1))
        rates = slice(controls.stop, controls.stop + sh.n_rate)
        parts = [sh.shift_duals(y[:split], problem), sh.shift_control_duals(y[controls])]
        if sh.n_rate:
            parts.append(sh.shift_rate_rows(y[rates]))
        if self.n_s:
            parts.append(sh.shift_rows(y[rates.stop:], problem))
        return np.concatenate(parts)


class SQPRTI:
    """Real-time-iteration NMPC (Diehl, Bock and Schloeder, SIAM J. Control Optim., 2005;
    as acados' SQP_RTI, Verschueren et al., Math. Prog. Comp., 2022): each planning step
    takes one Gauss-Newton SQP step of the direct multiple-shooting NLP (Bock and Plitt,
    1984) from the previous solution shifted by one step, with x_0 the measured state.

    The dynamics (``problem.model.casadi_step``) and every constraint are linearised with
    CasADi (Andersson et al., Math. Prog. Comp., 2019) around that point; the QP (`_QP`:
    the cost's exact Hessian 2 blockdiag(R, Q), the linearised dynamics as equalities, the
    linearised binding constraints (`Problem.binding`) as inequalities, the control bounds
    and the rate limits (`Problem.du_max`: rows on u_t - u_{t-1}, at t = 0 against u_prev
    when given, as in `solvers.ipopt`) hard) is solved by OSQP (Stellato et al., Math.
    Prog. Comp., 2020), warm-started from the previous QP's multipliers shifted, and the
    full step is taken. The CasADi functions
    and the QP's fixed sparsity pattern are built in `prepare` (untimed; parametric
    constraints once per structure, others per constraint object as in `solvers.ipopt`);
    `plan` only evaluates, updates values and solves.

    A cold start (the first step; a plan of this planner's that was not "ok"; and, with
    ``after_rejection="applied"`` (the default), a problem without a warm start, as the
    closed loop gives after braking, or a warm start that is not this planner's last plan
    shifted, as after the closed loop rejected an "ok" plan whose prediction violated the
    constraints and applied its previous plan instead) starts the
    real-time iteration from a converged solve, as acados users do: it linearises around
    ``problem.warm_start`` (or zero controls) rolled out, first takes ``cold_iter`` steps
    with the constraints left out, towards the reference (on `overtake` at H = 60 the
    zero-control rollout runs through the slow vehicles, where the collision constraint's
    gradient vanishes and the linearised QP is infeasible), then SQP iterations with the
    exact Hessian of the Lagrangian (the NN's and the constraints' curvature weighted by
    the last QP's multipliers, each stage block projected onto the positive semi-definite
    cone: `_QP.exact_hessian`) and full steps, until the step's largest entry is below
    ``cold_tol`` or after ``cold_max_iter`` of them, with OSQP's iteration limit
    ``cold_qp_max_iter`` and, with ``cold_polish``, its polishing. The warm steps stay one
    Gauss-Newton QP each. On the first step of each built-in scenario at H = 40 and 60,
    Gauss-Newton iterations stalled (steps of 0.2-0.5 after 30 iterations on `overtake`,
    `s_bend` and `parked`, growing on `oncoming`: they leave out the NN's curvature times
    multipliers of ~90), where the exact Hessian met 1e-6 in 3-11 iterations without a line
    search, at Ipopt's optimum (~1e-7 in the controls; on `s_bend` at H = 60 at a better one,
    cost 151.8, than Ipopt's cold start found, 3937.7). Before, the cold start was
    `cold_iter` free steps and one Gauss-Newton QP at ``qp_max_iter``: on `cut_in` at H = 40
    an "ok" plan rejected at step 34 led to a brake at step 38, and from there every cold QP
    failed (primal infeasible or at its limit): 115 failures, 110 steps off the road in 150.

    Status "ok" when the QP that gave the plan's point reports "solved" or "solved
    inaccurate" (its tolerances met only at its relaxed level: the step of a real-time
    iteration is an approximation by design, and the plan is judged by its own prediction);
    a later QP of the same step that fails ends the iterations there and keeps the point so
    far (mid-episode cold starts met exact-Hessian QPs near convergence where OSQP's dual
    residual stalled at its limit). If no constrained QP of the step is solved, the status
    is OSQP's and the plan is the linearisation point's controls. The plan's info: OSQP's
    ``qp_status`` of the last QP, ``qp_iterations``, ``sqp_iterations`` (constraint-free
    steps included), ``cold_start`` and, on a cold start, ``cold_step`` (the last step's
    largest entry).

    max_iter:    SQP iterations per warm planning step (1: the real-time iteration; more
                 converge to a local optimum of the NLP, like Ipopt's).
    tol:         with max_iter > 1, stop once the step's largest entry is below tol.
    eps_abs, eps_rel: OSQP's absolute and relative tolerances.
    qp_max_iter: OSQP's ADMM iteration limit on a warm step.
    warm_start:  start OSQP from the shifted multipliers of the previous QP (else zeros).
    cold_iter:   constraint-free SQP steps first on a cold start (see above).
    cold_max_iter: the cold start's exact-Hessian SQP iterations, at most.
    cold_tol:    the cold start stops once the step's largest entry is below cold_tol.
    cold_qp_max_iter: OSQP's ADMM iteration limit in the cold start's QPs (the first steps
                 of the built-in scenarios took up to 17,525, on `parked` at H = 40).
    cold_polish: OSQP's solution polishing in the cold start's QPs (an accurate step, so
                 that the iterations can meet cold_tol).
    slack:       the L1 penalty weight w of slacked constraints, in the cost's units per
                 unit of violation (as acados' zl = zu = w): every QP's linearised binding
                 rows become g + G dz <= s, s >= 0, with w sum(s) in its cost (`_QP`); the
                 control bounds stay hard. For w above the constraints' largest multiplier
                 a feasible QP's step is the hard one; an infeasible one still gives the
                 step that minimises cost + w sum(s) (close to the least violation for large w)
                 instead of a failed QP. The rate limits stay hard. 0 (the default):
                 hard constraints, the QP without slacks. Suggested: 1e4
                 (docs/planners.md). ``Plan.info["max_slack"]`` then holds the largest slack
                 of the QP that gave the plan (on a constraint-free step, 0).
    after_rejection: where the iteration goes on after the closed loop rejected the last
                 plan: "applied" (the default) a cold start from the plan applied instead
                 (the problem's warm start); "own" the warm step (``max_iter`` iterations)
                 from its own last point shifted, with its multipliers when ``warm_start``,
                 as acados' RTI goes on when its iterate is not reset. It keeps only the
                 point of an "ok" plan: after a failed QP it starts cold either way. The
                 two differ only after a rejected plan (docs/planners.md).
    """

    stochastic = False  # no random numbers: one run stands for every seed

    def __init__(self, max_iter: int = 1, tol: float = 1e-8, eps_abs: float = 1e-5, eps_rel: float = 1e-5,
                 qp_max_iter: int = 4000, warm_start: bool = True, cold_iter: int = 3, cold_max_iter: int = 30,
                 cold_tol: float = 1e-6, cold_qp_max_iter: int = 20000, cold_polish: bool = True,
                 slack: float = 0.0, after_rejection: str = "applied"):
        self.max_iter = check_integer("sqp_rti", "max_iter", max_iter, 1)
        self.qp_max_iter = check_integer("sqp_rti", "qp_max_iter", qp_max_iter, 1)
        self.cold_iter = check_integer("sqp_rti", "cold_iter", cold_iter, 0)
        self.cold_max_iter = check_integer("sqp_rti", "cold_max_iter", cold_max_iter, 1)
        self.cold_qp_max_iter = check_integer("sqp_rti", "cold_qp_max_iter", cold_qp_max_iter, 1)
        self.tol = check_number("sqp_rti", "tol", tol, strict=False)
        self.cold_tol = check_number("sqp_rti", "cold_tol", cold_tol, strict=False)
        self.eps_abs = check_number("sqp_rti", "eps_abs", eps_abs)
        self.eps_rel = check_number("sqp_rti", "eps_rel", eps_rel)
        self.warm_start = check_flag("sqp_rti", "warm_start", warm_start)
        self.cold_polish = check_flag("sqp_rti", "cold_polish", cold_polish)
        self.slack = check_number("sqp_rti", "slack", slack, strict=False)
        self.after_rejection = check_after_rejection("sqp_rti", after_rejection)
        self.name = stable_name("sqp_rti", SQPRTI, max_iter=self.max_iter, tol=self.tol, eps_abs=self.eps_abs,
                                eps_rel=self.eps_rel, qp_max_iter=self.qp_max_iter, warm_start=self.warm_start,
                                cold_iter=self.cold_iter, cold_max_iter=self.cold_max_iter, cold_tol=self.cold_tol,
                                cold_qp_max_iter=self.cold_qp_max_iter, cold_polish=self.cold_polish, slack=self.slack,
                                after_rejection=self.after_rejection)
        self._qps = BuildCache(lambda problem: _QP(problem, self._settings(), self._settings(cold=True), self.slack),
                               tag=("slack", self.slack) if self.slack > 0 else None)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._last = None  # (structure key, states, controls, y) of the previous plan

    def _settings(self, cold: bool = False) -> dict:
        return {"eps_abs": self.eps_abs, "eps_rel": self.eps_rel,
                "max_iter": self.cold_qp_max_iter if cold else self.qp_max_iter, "verbose": False,
                "warm_starting": True, "polishing": cold and self.cold_polish}

    def _qp(self, problem: Problem):
        return self._qps.get(problem)

    def prepare(self, problem: Problem) -> None:
        """Build (untimed, once) the CasADi functions and the QP for this problem's structure."""
        self._qp(problem)

    @staticmethod
    def key_options(options: dict) -> dict:
        """A results key without ``tol`` when ``max_iter`` is 1: a warm step then takes its one
        iteration whatever the tolerance (the cold start has its own ``cold_tol``); ``slack``
        as a float (0 and 0.0 are the same hard QP)."""
        if options.get("max_iter") == 1:
            options.pop("tol", None)
        return _float_slack(options)

    def _continues(self, problem: Problem, key) -> bool:
        """Whether `problem` continues this planner's last plan: the same structure, and a
        warm start that is that plan shifted (`Shooting.continues`), or any warm start with
        ``after_rejection="own"``."""
        return self._last is not None and self._last[0] == key and Shooting.continues(problem, self._last[2],
                                                                                     self.after_rejection)

    def plan(self, problem: Problem) -> Plan:
        key, qp = self._qp(problem)
        warm = self._continues(problem, key)
        point = qp.shooting.initial_guess(problem, self._last[1:3] if warm else None)
        y = qp.shift_duals(self._last[3], problem) if warm and self.warm_start else np.zeros(qp.m)
        self._last = None  # until this step's plan is "ok": a raised step leaves nothing to continue
        counts = {"qp_iterations": 0, "sqp_iterations": 0}
        if self.slack > 0:  # NaN until a QP with slacks is solved
            counts["max_slack"] = float("nan") if qp.n_s else 0.0
        if warm:  # the real-time iteration
            point, y, status, qp_status, _ = self._iterate(problem, qp, point, y, self.max_iter, self.tol, counts)
        else:  # first reach the reference: a linearisation deep inside an obstacle can make the QP infeasible
            point, y, _, _, _ = self._iterate(problem, qp, point, y, self.cold_iter, self.cold_tol, counts,
                                              constrained=False)
            point, y, status, qp_status, step = self._iterate(problem, qp, point, y, self.cold_max_iter,
                                                              self.cold_tol, counts, exact=True)
            counts["cold_step"] = step
        self._last = (key, *point, y) if status == "ok" else None
        states, controls = point
        return Plan.from_controls(problem, np.clip(controls, problem.u_min, problem.u_max), status=status,
                                  qp_status=qp_status, shooting_states=states, cold_start=not warm, **counts)

    def _iterate(self, problem: Problem, qp: _QP, point, y, iterations: int, tol: float, counts: dict,
                 constrained: bool = True, exact: bool = False):
        """Up to `iterations` full SQP steps from point = (states, controls), Gauss-Newton or
        (`exact`) with the Lagrangian's Hessian at the current multipliers: -> the last
        point, its multipliers, "ok" if a QP gave that point (else the failed QP's status),
        the last QP's status, and the last step's largest entry (NaN if none)."""
        states, controls = point
        status = qp_status = "unsolved"
        step = float("nan")
        for _ in range(iterations):
            data = qp.linearise(problem, states, controls, constrained)
            result = qp.solve(data, y, qp.exact_hessian(problem, states, controls, y) if exact else None)
            qp_status = result.info.status
            counts["sqp_iterations"] += 1
            counts["qp_iterations"] += int(result.info.iter)
            if qp_status not in OK:
                if status != "ok":
                    status = qp_status
                break
            dX, dU = qp.shooting.unpack(result.x[:qp.n_w])
            states, controls, y, status = states + dX, controls + dU, result.y, "ok"
            step = float(np.abs(result.x[:qp.n_w]).max())  # the slacks are the QP's own values, not steps
            if qp.n_s:
                counts["max_slack"] = float(result.x[qp.n_w:].max(initial=0.0)) / qp.slack
            if step < tol:
                break
        return (states, controls), y, status, qp_status, step
