"""Gradient NMPC: multiple shooting with CasADi and Ipopt, the strongest honest baseline."""
from __future__ import annotations

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_integer, check_number, shift

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


class _NLP:
    """The multiple-shooting NLP of one problem structure (model, H, constraint kinds), built
    once; everything that changes between solves is a parameter:

        min  sum_t (x_t - r_t)' R (x_t - r_t) + u_t' Q u_t
        s.t. x_0 = x0,  x_{t+1} = f(x_t, u_t),  g_c(x_t, u_t, theta_c,t) <= 0,  u_min <= u_t <= u_max

    Decision vector w = [vec(X) (nx, H+1); vec(U) (nu, H+1)], column-major (one column per
    step); parameters p = [x0; vec(ref); vec(R); vec(Q); vec(theta_1); ...].
    """

    def __init__(self, problem: Problem, opts: dict):
        import casadi as ca

        model, H, nx, nu = problem.model, problem.horizon, problem.nx, problem.nu
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        f = ca.Function("f", [xs, us], [model.casadi_step(xs, us)])
        X, U = ca.MX.sym("X", nx, H + 1), ca.MX.sym("U", nu, H + 1)
        x0, ref = ca.MX.sym("x0", nx), ca.MX.sym("ref", nx, H + 1)
        R, Q = ca.MX.sym("R", nx, nx), ca.MX.sym("Q", nu, nu)
        E = X - ref
        cost = ca.sum1(ca.sum2(E * ca.mtimes(R, E))) + ca.sum1(ca.sum2(U * ca.mtimes(Q, U)))
        g = [X[:, 0] - x0, ca.vec(f.map(H)(X[:, :H], U[:, :H]) - X[:, 1:])]
        params = [x0, ca.vec(ref), ca.vec(R), ca.vec(Q)]
        self.constraint_sizes = []
        for i, c in enumerate(problem.constraints):
            th = ca.SX.sym("theta", c.param_size)
            gc = ca.Function(f"g{i}", [xs, us, th], [c.casadi_param(xs, us, th)])
            theta = ca.MX.sym(f"theta{i}", c.param_size, H + 1)
            g.append(ca.vec(gc.map(H + 1)(X, U, theta)))
            params.append(ca.vec(theta))
            self.constraint_sizes.append(c.ng)
        self.n_eq = nx * (H + 1)
        self.n_ineq = sum(self.constraint_sizes) * (H + 1)
        nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "p": ca.vertcat(*params), "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("ipopt", "ipopt", nlp, opts)
        self.nx, self.nu, self.H = nx, nu, H
        self.lbg = np.concatenate([np.zeros(self.n_eq), np.full(self.n_ineq, -np.inf)])
        self.ubg = np.zeros(self.n_eq + self.n_ineq)

    def parameters(self, problem: Problem) -> np.ndarray:
        H = self.H
        parts = [problem.x0, problem.reference.T.ravel(order="F"), problem.state_weight.ravel(order="F"),
                 problem.input_weight.ravel(order="F")]
        for c in problem.constraints:
            parts.append(np.stack([c.params(t) for t in range(H + 1)], axis=1).ravel(order="F"))
        return np.concatenate(parts)

    def bounds(self, problem: Problem):
        n_x = self.nx * (self.H + 1)
        lbx = np.concatenate([np.full(n_x, -np.inf), np.tile(problem.u_min, self.H + 1)])
        ubx = np.concatenate([np.full(n_x, np.inf), np.tile(problem.u_max, self.H + 1)])
        return lbx, ubx

    def unpack(self, w: np.ndarray):
        n_x = self.nx * (self.H + 1)
        return w[:n_x].reshape(self.H + 1, self.nx), w[n_x:].reshape(self.H + 1, self.nu)

    def pack(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        return np.concatenate([states.ravel(), controls.ravel()])

    def shift_duals(self, lam_g: np.ndarray) -> np.ndarray:
        """The multipliers of the previous solve moved one step earlier, block by block."""
        blocks, start = [], 0
        for rows in [self.nx] + [s for s in self.constraint_sizes]:
            size = rows * (self.H + 1)
            blocks.append(shift(lam_g[start:start + size].reshape(self.H + 1, rows)).ravel())
            start += size
        return np.concatenate(blocks)


class Ipopt:
    """Gradient-based NMPC (the paper's "Optimization" baseline): direct multiple shooting
    (Bock and Plitt, 1984) over ``problem.model.casadi_step`` with CasADi (Andersson et al.,
    Math. Prog. Comp., 2019), solved by the interior-point method Ipopt (Waechter and
    Biegler, Math. Prog., 2006) with MUMPS, every constraint hard.

    The NLP is built once per (model, horizon, constraint structure): x0, the reference,
    the weights and each constraint's step data (``casadi_param``) are parameters, so a
    solve rebuilds nothing. Each solve is warm-started, primal and dual, from the previous
    solution shifted by one step when the problem carries a warm start; otherwise from
    the problem's warm start (or zero controls) rolled out through the model. By default
    only the primal point is warm-started and the barrier parameter is adaptive: on
    `overtake` that took 8-9 iterations per step at both H = 40 and H = 60, where the
    dual warm start (``dual_warm_start=True``, Ipopt's warm_start_init_point) took 3 at
    H = 40 but 10-25 at H = 60, and the monotone default 7-40.

    A solve that Ipopt does not report as successful returns its last iterate (or, if that
    is not finite, the shifted previous plan) with Ipopt's return status as the status;
    nothing is raised. Constraints must offer ``casadi_param`` (as
    `solvers.constraints.AffineFeatureConstraint` does).

    max_iter:      Ipopt iteration limit.
    max_cpu_time:  Ipopt's CPU-time limit (s); CPU, not wall-clock, time.
    tol:           Ipopt's convergence tolerance.
    hessian:       "exact" or "limited-memory" (L-BFGS).
    linear_solver: Ipopt's linear solver ("mumps"; "ma27" etc. only where HSL is installed).
    mu_strategy:   Ipopt's barrier-parameter update, "adaptive" or "monotone".
    dual_warm_start: warm-start the multipliers too (see above).
    verbose:       print Ipopt's iteration log.
    """

    def __init__(self, max_iter: int = 500, max_cpu_time: float = 60.0, tol: float = 1e-6, hessian: str = "exact",
                 linear_solver: str = "mumps", mu_strategy: str = "adaptive", dual_warm_start: bool = False,
                 verbose: bool = False):
        check_integer("ipopt", "max_iter", max_iter, 1)
        for key, value in (("max_cpu_time", max_cpu_time), ("tol", tol)):
            check_number("ipopt", key, value)
        if hessian not in ("exact", "limited-memory"):
            raise ValueError(f"ipopt: hessian must be 'exact' or 'limited-memory', got {hessian!r}")
        if not isinstance(linear_solver, str):
            raise ValueError(f"ipopt: linear_solver must be a string, got {linear_solver!r}")
        if mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(f"ipopt: mu_strategy must be 'adaptive' or 'monotone', got {mu_strategy!r}")
        self.max_iter, self.max_cpu_time, self.tol = int(max_iter), float(max_cpu_time), float(tol)
        self.hessian, self.linear_solver, self.verbose = hessian, linear_solver, bool(verbose)
        self.mu_strategy, self.dual_warm_start = mu_strategy, bool(dual_warm_start)
        self.name = stable_name("ipopt", Ipopt, max_iter=self.max_iter, max_cpu_time=self.max_cpu_time, tol=self.tol,
                                hessian=self.hessian, linear_solver=self.linear_solver, mu_strategy=self.mu_strategy,
                                dual_warm_start=self.dual_warm_start)
        self._nlps: dict = {}
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._last = None  # (structure key, w, lam_x, lam_g) of the previous solve

    def _options(self) -> dict:
        opts = {
            "ipopt.max_iter": self.max_iter,
            "ipopt.max_cpu_time": self.max_cpu_time,
            "ipopt.tol": self.tol,
            "ipopt.hessian_approximation": self.hessian,
            "ipopt.linear_solver": self.linear_solver,
            "ipopt.mu_strategy": self.mu_strategy,
            "ipopt.print_level": 5 if self.verbose else 0,
            "ipopt.sb": "yes",
            "print_time": self.verbose,
        }
        if self.dual_warm_start:  # start from the shifted multipliers too, barely pushed off the bounds
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6})
        return opts

    @staticmethod
    def _structure(problem: Problem):
        for i, c in enumerate(problem.constraints):
            if not hasattr(c, "casadi_param") or not hasattr(c, "params"):
                raise ValueError(f"ipopt: Problem.constraints[{i}] ({type(c).__name__}) offers no casadi_param/params")
        return (id(problem.model), problem.horizon, tuple((type(c), c.ng, c.param_size) for c in problem.constraints))

    def prepare(self, problem: Problem) -> None:
        """Build (untimed, once) the NLP for this problem's structure."""
        key = self._structure(problem)
        if key not in self._nlps:
            self._nlps[key] = (problem.model, _NLP(problem, self._options()))  # the model is kept so its id stays valid

    def plan(self, problem: Problem) -> Plan:
        key = self._structure(problem)
        self.prepare(problem)
        nlp = self._nlps[key][1]
        args = dict(p=nlp.parameters(problem), lbg=nlp.lbg, ubg=nlp.ubg)
        args["lbx"], args["ubx"] = nlp.bounds(problem)
        if self._last is not None and self._last[0] == key and problem.warm_start is not None:
            _, w, lam_x, lam_g = self._last
            states, controls = nlp.unpack(w)
            args["x0"] = nlp.pack(shift(states), shift(controls))
            if self.dual_warm_start:
                args["lam_x0"] = np.concatenate([shift(a.reshape(nlp.H + 1, -1)).ravel()
                                                 for a in np.split(lam_x, [nlp.nx * (nlp.H + 1)])])
                args["lam_g0"] = nlp.shift_duals(lam_g)
        else:
            controls = problem.warm_start if problem.warm_start is not None else np.zeros((problem.horizon + 1, problem.nu))
            controls = np.clip(controls, problem.u_min, problem.u_max)
            args["x0"] = nlp.pack(problem.rollout(controls), controls)
        sol = nlp.solver(**args)
        stats = nlp.solver.stats()
        return_status = stats.get("return_status", "unknown")
        w = np.array(sol["x"]).ravel()
        status = "ok" if stats.get("success", False) and return_status in SUCCESS else return_status
        states, controls = nlp.unpack(w)
        if not np.all(np.isfinite(controls)):
            controls = shift(problem.warm_start) if problem.warm_start is not None else np.zeros_like(controls)
            self._last = None
        else:
            self._last = (key, w, np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel())
        controls = np.clip(controls, problem.u_min, problem.u_max)
        return Plan.from_controls(problem, controls, status=status, iterations=int(stats.get("iter_count", -1)),
                                  ipopt_status=return_status, objective=float(sol["f"]),
                                  shooting_states=states)
