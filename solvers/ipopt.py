"""Gradient NMPC: multiple shooting with CasADi and Ipopt, the strongest honest baseline.

`Shooting` (the multiple-shooting layout, its stage functions and its warm start) is shared
with the real-time-iteration planner `solvers.sqp_rti`.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_flag, check_integer, check_number, shift

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
WARM_MATCH = 1e-9  # a warm start within this of the last plan shifted continues it (`Shooting.continues`)
# Where a gradient planner starts after the closed loop rejected its plan: from the plan that
# was applied instead ("applied", the closed loop's warm start), or from its own last solution
# ("own"), as a solver whose iterate is never reset continues (acados' RTI without a reset)
AFTER_REJECTION = ("applied", "own")
CACHE_SIZE = 8  # NLPs kept per planner; only constraints without casadi_param make more than one per problem
BUILDS = ("sx", "mx", "codegen")  # how the model's stage enters the NLP (`Ipopt`'s ``build``)
CODEGEN_FLAGS = ("-O2", "-shared", "-fPIC")  # -O1 ran 2.2x slower than -O2 (no vectorisation); -O3 gained nothing


def is_parametric(constraint) -> bool:
    """Whether `constraint` offers its per-step data as a parameter (``casadi_param``,
    ``params``, ``param_size``, as `solvers.constraints.AffineFeatureConstraint` does)."""
    return all(hasattr(constraint, a) for a in ("casadi_param", "params", "param_size"))


def structure_key(problem: Problem) -> tuple:
    """What a CasADi build for `problem` depends on: the model, H and each constraint's
    form. A parametric constraint is named by its `structure_token` when it gives one (the
    class and the attributes it declares baked: cheap, computed inside the timed step), else by its
    symbolic graph (so constants baked into it, such as a safety margin, are part of the key);
    any other constraint by its identity, since its numeric per-step `casadi` form carries
    its data. With rate limits (`Problem.du_max`) also which inputs are limited and whether
    u_0 is bound to u_prev: those decide the rate rows (`Shooting`), whose limits and u_prev
    are data. Without them the key is the one it was before rate limits existed."""
    import casadi as ca

    parts = []
    for c in problem.constraints:
        token = c.structure_token() if is_parametric(c) and hasattr(c, "structure_token") else None
        if token is not None:
            parts.append(("param", c.ng, c.param_size, token))
        elif is_parametric(c):
            xs, us = ca.SX.sym("x", problem.nx), ca.SX.sym("u", problem.nu)
            parts.append(("param", c.ng, c.param_size, str(c.casadi_param(xs, us, ca.SX.sym("theta", c.param_size)))))
        else:
            parts.append(("fixed", id(c)))
    key = (id(problem.model), problem.horizon, tuple(parts))
    if problem.du_max is None:
        return key
    return key + (("rates", tuple(rate_inputs(problem).tolist()), problem.u_prev is not None),)


def rate_inputs(problem: Problem) -> np.ndarray:
    """The indices of the inputs whose step-to-step change `problem.du_max` bounds (finite)."""
    if problem.du_max is None:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.isfinite(problem.du_max))


class BuildCache:
    """What `build(problem)` made, kept per `structure_key` (the last CACHE_SIZE used), with
    the problem's model and constraints, so that the ids in the key stay valid."""

    def __init__(self, build, tag=None):
        self._build, self._items, self._tag = build, OrderedDict(), tag

    def get(self, problem: Problem):
        """-> (structure key, the build for problem's structure), built on first use. A
        `tag` (what the planner's builds also depend on, e.g. whether constraints are
        slacked) is part of the key."""
        key = structure_key(problem) if self._tag is None else (structure_key(problem), self._tag)
        if key not in self._items:
            self._items[key] = (problem.model, problem.constraints, self._build(problem))
            while len(self._items) > CACHE_SIZE:
                self._items.popitem(last=False)
        self._items.move_to_end(key)
        return key, self._items[key][2]


def check_after_rejection(planner: str, value) -> str:
    """`value` if it is one of `AFTER_REJECTION`, else a ValueError naming the field."""
    if not isinstance(value, str) or value not in AFTER_REJECTION:
        raise ValueError(f"{planner}: after_rejection must be one of {', '.join(map(repr, AFTER_REJECTION))}, "
                         f"got {value!r}")
    return value


class Shooting:
    """The direct multiple-shooting layout (Bock and Plitt, 1984) of one problem structure
    and its CasADi stage functions, built once.

    Decision vector w = [vec(X) (nx, H+1); vec(U) (nu, H+1)], column-major (one column per
    step), i.e. ``[states.ravel(); controls.ravel()]`` for states (H+1, nx), controls (H+1, nu).
    Constraint rows, in this order:

        x0 row        X_0 - x0                              (nx)
        dynamics rows f(X_t, U_t) - X_{t+1}, t = 0..H-1     (nx H)
        constraint c  vec(G_c), G_c[:, t] = g_c(X_t, U_t)   (ng_c (H+1)) for each c

    and, where the problem limits rates (`Problem.du_max`), the rate rows, which the NLP and
    the QP place after these (`_NLP`, `solvers.sqp_rti._QP`):

        rate rows     U_t[i] - U_{t-1}[i] in [-du_max[i], du_max[i]]   (n_rate)

    for each limited input i (`rate_inputs`, finite du_max), step-major (t, then i), at
    t = 1..H, and at t = 0 against U_{-1} = u_prev when the problem gives u_prev
    (``rate_first``). ``n_rate`` = len(rate_inputs) (H + rate_first), 0 without du_max.

    step:        Function (nx, 1), (nu, 1) -> (nx, 1), the model's ``casadi_step``, built from
                 SX symbols (`build` "sx": every matrix product unrolled into scalar
                 operations) or from MX symbols ("mx": the products kept as matrix operations).
    step_jac:    (with `jacobians`) Function mapped over H stages, in MX:
                 X (nx, H), U (nu, H) -> f (nx, H), [A_t B_t] stacked (nx, H (nx+nu)).
    step_hess:   (with `hessians`) Function mapped over H stages, in MX: X (nx, H), U (nu, H),
                 M (nx, H) -> d^2 (m_t' f(x_t, u_t)) / d(x_t, u_t)^2 stacked (nx+nu, H (nx+nu)).
    constraint_hessians: (with `hessians`) per constraint, Function X, U, Theta, L (ng_c, H+1)
                 -> d^2 (l_t' g_c,t) / d(x_t, u_t)^2 stacked (nx+nu, (H+1)(nx+nu)).
    constraints: per constraint, Function X (nx, H+1), U (nu, H+1), Theta (p_c, H+1) ->
                 G_c (ng_c, H+1) [and, with `jacobians`, dG_c/d(x_t, u_t) stacked
                 (ng_c, (H+1)(nx+nu))]. A parametric constraint is one mapped SX function of
                 its step data theta (p_c = param_size); any other is built from its numeric
                 ``casadi(x, u, t)`` at each t (p_c = 0), so its data is baked in.
    """

    def __init__(self, problem: Problem, jacobians: bool = False, build: str = "sx", hessians: bool = False):
        import casadi as ca

        if build not in ("sx", "mx"):
            raise ValueError(f"Shooting: build must be 'sx' or 'mx', got {build!r}")
        H, nx, nu = problem.horizon, problem.nx, problem.nu
        self.H, self.nx, self.nu = H, nx, nu
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        z = ca.vertcat(xs, us)
        outputs = (lambda g: [g, ca.jacobian(g, z)]) if jacobians else (lambda g: [g])
        if build == "sx":
            fx = problem.model.casadi_step(xs, us)
            self.step = ca.Function("f", [xs, us], [fx])
        else:
            xm, um = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
            self.step = ca.Function("f", [xm, um], [problem.model.casadi_step(xm, um)])
        if jacobians:
            # One stage's Jacobian in MX, mapped over the horizon: MX keeps a network's layers as
            # matrix products, where SX unrolls them into scalar operations (with the 2 x 128 NN,
            # ~240k instructions a stage, ~5x slower to evaluate), and the stage map avoids the
            # Jacobian of the whole mapped graph (~1.5x slower).
            xm, um = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
            fm = problem.model.casadi_step(xm, um)
            self.step_jac = ca.Function("fJ", [xm, um], [fm, ca.jacobian(fm, ca.vertcat(xm, um))]).map(H)
        if hessians:  # the stage's curvature weighted by multipliers mu (nx), as step_jac in MX
            xm, um, mu = ca.MX.sym("x", nx), ca.MX.sym("u", nu), ca.MX.sym("mu", nx)
            zm = ca.vertcat(xm, um)
            self.step_hess = ca.Function("fH", [xm, um, mu],
                                         [ca.hessian(ca.dot(mu, problem.model.casadi_step(xm, um)), zm)[0]]).map(H)
            self.constraint_hessians = []
        self.constraints, self.param_sizes, self.constraint_sizes = [], [], []
        for i, c in enumerate(problem.constraints):
            lam = ca.SX.sym("lam", c.ng) if hessians else None
            curvature = lambda g: [ca.hessian(ca.dot(lam, g), z)[0]]  # noqa: E731
            if is_parametric(c):
                th = ca.SX.sym("theta", c.param_size)
                fun = ca.Function(f"g{i}", [xs, us, th], outputs(c.casadi_param(xs, us, th))).map(H + 1)
                if hessians:
                    self.constraint_hessians.append(ca.Function(f"gH{i}", [xs, us, th, lam],
                                                                curvature(c.casadi_param(xs, us, th))).map(H + 1))
                size = c.param_size
            else:
                X, U = ca.SX.sym("X", nx, H + 1), ca.SX.sym("U", nu, H + 1)
                stages = [ca.Function(f"g{i}_{t}", [xs, us], outputs(c.casadi(xs, us, t))).call([X[:, t], U[:, t]])
                          for t in range(H + 1)]
                fun = ca.Function(f"g{i}", [X, U, ca.SX.sym("theta", 0, H + 1)],
                                  [ca.horzcat(*[s[k] for s in stages]) for k in range(len(stages[0]))])
                if hessians:
                    Lam = ca.SX.sym("Lam", c.ng, H + 1)
                    blocks = [ca.Function(f"gH{i}_{t}", [xs, us, lam], curvature(c.casadi(xs, us, t)))(
                        X[:, t], U[:, t], Lam[:, t]) for t in range(H + 1)]
                    self.constraint_hessians.append(ca.Function(f"gH{i}", [X, U, ca.SX.sym("theta", 0, H + 1), Lam],
                                                                [ca.horzcat(*blocks)]))
                size = 0
            if fun.size_out(0) != (c.ng, H + 1):
                raise ValueError(f"Problem.constraints[{i}]: {type(c).__name__}.casadi gives {fun.size_out(0)[0]} "
                                 f"outputs per step, ng = {c.ng}")
            self.constraints.append(fun)
            self.param_sizes.append(size)
            self.constraint_sizes.append(c.ng)
        self.n_eq = nx * (H + 1)
        self.n_ineq = sum(self.constraint_sizes) * (H + 1)
        self.rate_inputs = rate_inputs(problem)
        self.rate_first = bool(self.rate_inputs.size) and problem.u_prev is not None
        self.n_rate = self.rate_inputs.size * (H + self.rate_first)

    # --- numeric data ---------------------------------------------------------------------
    def theta(self, problem: Problem) -> list[np.ndarray]:
        """Each constraint's step data, (p_c, H+1)."""
        H = self.H
        return [np.stack([c.params(t) for t in range(H + 1)], axis=1) if size else np.zeros((0, H + 1))
                for c, size in zip(problem.constraints, self.param_sizes)]

    def constraint_upper(self, problem: Problem) -> np.ndarray:
        """(n_ineq,) the upper bound of every constraint row: 0 where `problem.binding`,
        +inf where not (state-only constraints at t = 0), in the row layout above."""
        binding, parts, col = problem.binding, [], 0
        for ng in self.constraint_sizes:
            parts.append(np.where(binding[:, col:col + ng].ravel(), 0.0, np.inf))
            col += ng
        return np.concatenate(parts) if parts else np.zeros(0)

    def constraint_rows(self, problem: Problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """(n_ineq,) every constraint row's value g_c(X_t, U_t) at (states (H+1, nx), controls
        (H+1, nu)), by the CasADi functions the NLP uses, in the row layout above."""
        X, U, parts = states.T, controls.T, []
        for fun, theta in zip(self.constraints, self.theta(problem)):
            out = fun(X, U, theta)
            parts.append(np.array(out[0] if isinstance(out, (tuple, list)) else out).T.ravel())
        return np.concatenate(parts) if parts else np.zeros(0)

    def slack_start(self, problem: Problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """(n_ineq,) the slacks that make (states, controls) feasible for the slacked rows
        g <= s, s >= 0: max(g, 0) on binding rows, 0 on the others (their slacks are pinned)."""
        return np.where(np.isinf(self.constraint_upper(problem)), 0.0,
                        np.maximum(self.constraint_rows(problem, states, controls), 0.0))

    def rate_limits(self, problem: Problem) -> np.ndarray:
        """(n_rate,) du_max of each rate row, in the rows' layout."""
        return np.tile(problem.du_max[self.rate_inputs], self.H + self.rate_first) if self.n_rate else np.zeros(0)

    def rate_changes(self, problem: Problem, controls: np.ndarray) -> np.ndarray:
        """(n_rate,) each rate row's value U_t[i] - U_{t-1}[i] at controls (H+1, nu)
        (U_{-1} = ``problem.u_prev``), in the rows' layout."""
        if not self.n_rate:
            return np.zeros(0)
        return problem.control_changes(controls)[0 if self.rate_first else 1:, self.rate_inputs].ravel()

    def shift_rate_rows(self, values: np.ndarray) -> np.ndarray:
        """(n_rate,) per-row values of the rate rows of the last solve (their multipliers)
        moved one step earlier, the last step repeated."""
        return shift(values.reshape(-1, self.rate_inputs.size)).ravel() if self.n_rate else np.zeros(0)

    def shift_rows(self, values: np.ndarray, problem: Problem) -> np.ndarray:
        """(n_ineq,) per-row values of the last solve (constraint multipliers, slacks and their
        bound multipliers) moved one step earlier, per constraint, the last step repeated;
        0 on the rows not binding in `problem`."""
        blocks, start, H = [], 0, self.H
        for ng in self.constraint_sizes:
            size = ng * (H + 1)
            blocks.append(shift(values[start:start + size].reshape(H + 1, ng)).ravel())
            start += size
        if not blocks:
            return np.zeros(0)
        out = np.concatenate(blocks)
        out[np.isinf(self.constraint_upper(problem))] = 0.0
        return out

    def unpack(self, w: np.ndarray):
        """w -> states (H+1, nx), controls (H+1, nu)."""
        n_x = self.nx * (self.H + 1)
        return w[:n_x].reshape(self.H + 1, self.nx), w[n_x:].reshape(self.H + 1, self.nu)

    @staticmethod
    def pack(states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        return np.concatenate([states.ravel(), controls.ravel()])

    # --- warm start -----------------------------------------------------------------------
    def initial_guess(self, problem: Problem, previous=None):
        """The point a solve starts from: states (H+1, nx), controls (H+1, nu).

        With `previous` = (states, controls) of the last solve, that solution shifted by one
        step: controls as `shift`, states X_{t+1} at t with X_0 = ``problem.x0`` (the
        measured state, not the old prediction) and the new last state f(X_H, U_H), so the
        tail obeys the model. Otherwise ``problem.warm_start`` (or zero controls), clipped
        to the bounds and rolled out from x0.
        """
        if previous is not None:
            states, controls = previous
            last = np.asarray(problem.model.step(states[-1], controls[-1]), dtype=np.float64)
            return np.vstack([problem.x0, states[2:], last]), shift(controls)
        controls = problem.warm_start if problem.warm_start is not None else np.zeros((self.H + 1, self.nu))
        controls = np.clip(controls, problem.u_min, problem.u_max)
        return problem.rollout(controls), controls

    @staticmethod
    def continues(problem: Problem, controls: np.ndarray | None, after_rejection: str = "applied") -> bool:
        """Whether `problem` continues the plan `controls` (H+1, nu) of the last solve: its
        warm start is that plan (clipped to the bounds) shifted, as the closed loop passes
        it when the plan was applied. After a fallback it passes the previous applied plan
        shifted (or none, after the brake): with `after_rejection` "applied" (the default) a
        planner then starts from what was applied, not from its own rejected solution and its
        multipliers; with "own" it continues its own plan whatever the warm start."""
        if controls is None:
            return False
        if after_rejection == "own":
            return True
        if problem.warm_start is None:
            return False
        expected = shift(np.clip(controls, problem.u_min, problem.u_max))
        return expected.shape == problem.warm_start.shape and np.allclose(problem.warm_start, expected, rtol=0,
                                                                          atol=WARM_MATCH)

    def shift_duals(self, lam_g: np.ndarray, problem: Problem) -> np.ndarray:
        """The multipliers of the constraint rows of the last solve, moved one step earlier
        for the next problem.

        Write mu_t for the multiplier of the row that pins X_t with coefficient -1: the
        dynamics row t-1 holds mu_t, and the x0 row, which has coefficient +1, holds -mu_0.
        Stationarity in X_t then reads dJ/dX_t - mu_t + A_t' mu_{t+1} + ... = 0 at every t,
        and the next problem's mu'_t = mu_{t+1}: its x0 row gets -mu_1 (minus the old first
        dynamics row), its dynamics row t the old row t+1, the last repeated. Constraint
        rows shift per step, the last repeated; rows not `binding` in the next problem get 0.
        `lam_g` may end with the rate rows' multipliers (`_NLP`'s layout): those shift per
        step too (`shift_rate_rows`).
        """
        nx, H = self.nx, self.H
        mu = lam_g[:self.n_eq].reshape(H + 1, nx).copy()
        mu[0] = -mu[0]
        mu = shift(mu)
        mu[0] = -mu[0]
        split = self.n_eq + self.n_ineq
        parts = [mu.ravel(), self.shift_rows(lam_g[self.n_eq:split], problem)]
        if lam_g.size > split:
            parts.append(self.shift_rate_rows(lam_g[split:]))
        return np.concatenate(parts)

    def shift_control_duals(self, lam_u: np.ndarray) -> np.ndarray:
        """The multipliers of the control bounds, (nu (H+1),), moved one step earlier."""
        return shift(lam_u.reshape(self.H + 1, self.nu)).ravel()


def cache_dir() -> Path:
    """Where compiled code is kept between runs: ``$ENKMP_CACHE``, else
    ``$XDG_CACHE_HOME/enkmp``, else ``~/.cache/enkmp``."""
    if os.environ.get("ENKMP_CACHE"):
        return Path(os.environ["ENKMP_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "enkmp"


def compiled_nlp(solver) -> Path | None:
    """The NLP functions of CasADi `solver` (the NLP ``nlp`` itself, and its objective,
    constraints and their derivatives: ``nlp_f``, ``nlp_g``, ``nlp_grad_f``, ``nlp_jac_g``,
    ``nlp_hess_l``) as C from CasADi's code generator, compiled by the system C compiler
    (``$CC``, else gcc; `CODEGEN_FLAGS`) into a shared library that ``nlpsol`` loads by its
    path.

    The library is kept in ``cache_dir()/ipopt`` under the sha256 of the source, the
    compiler's path, version and flags, so a machine compiles each NLP structure once
    (~3 s at H = 40 for the NN model's MX graph), and two processes that compile at once
    each rename a whole file into place. None, with a warning, where there is no compiler
    or the compile fails."""
    import casadi as ca

    compiler = shutil.which(os.environ.get("CC") or "gcc")
    if compiler is None:
        warnings.warn(f"ipopt: build='codegen' found no C compiler ({os.environ.get('CC') or 'gcc'}); "
                      "using build='mx'", RuntimeWarning, stacklevel=4)
        return None
    generator = ca.CodeGenerator("enkmp_nlp.c")
    generator.add(solver.oracle())  # "nlp": what nlpsol loads the library by
    for name in solver.get_function():
        generator.add(solver.get_function(name))
    source = generator.dump()
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
        key = hashlib.sha256("\0".join([compiler, version, *CODEGEN_FLAGS, source]).encode()).hexdigest()
        target = cache_dir() / "ipopt" / f"nlp_{key[:32]}.so"
        if target.is_file():
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent, prefix=".build-") as tmp:
            c_file, library = Path(tmp) / "nlp.c", Path(tmp) / "nlp.so"
            c_file.write_text(source)
            subprocess.run([compiler, *CODEGEN_FLAGS, str(c_file), "-o", str(library)], check=True,
                           capture_output=True, text=True, timeout=900)
            os.replace(library, target)
        return target
    except subprocess.CalledProcessError as exc:
        why = f"{compiler} failed: {(exc.stderr or '').strip()[-500:]}"
    except (OSError, subprocess.SubprocessError) as exc:
        why = f"{type(exc).__name__}: {exc}"
    warnings.warn(f"ipopt: build='codegen' could not compile the NLP ({why}); using build='mx'", RuntimeWarning,
                  stacklevel=4)
    return None


class _NLP:
    """The multiple-shooting NLP of one problem structure, built once; everything that
    changes between solves is a parameter:

        min  sum_t (x_t - r_t)' R (x_t - r_t) + u_t' Q u_t
        s.t. x_0 = x0,  x_{t+1} = f(x_t, u_t),  g_c(x_t, u_t, theta_c,t) <= 0 where binding,
             u_min <= u_t <= u_max

    w and the rows as in `Shooting`; parameters p = [x0; vec(ref); vec(R); vec(Q);
    vec(Theta_1); ...; u_prev (with rate limits, below); w (with slacks, below)]. `build` as
    `Ipopt`'s; ``self.build`` is the one made ("mx" where "codegen" could not compile).

    With rate limits (`Problem.du_max`), the rate rows of `Shooting` come last in g, hard
    (never slacked):

        -du_max[i] <= u_t[i] - u_{t-1}[i] <= du_max[i]   (t = 1..H; t = 0 with u_{-1} = u_prev)

    du_max enters through their bounds lbg, ubg (`bounds`, per solve) and u_prev, of the
    limited inputs, as the parameter after the constraints' (before the slack weight), so
    one build serves every step of an episode. Without du_max: no rate rows, no u_prev
    parameter, the NLP of before.

    With `slack` = w > 0 (and constraints), the L1 exact penalty

        min  ... + w sum(s)   s.t. g_c(x_t, u_t, theta_c,t) <= s_c,t where binding,  s >= 0,

    with one slack per constraint row, in the rows' layout. The decision vector takes them
    as sigma = w s, each row's penalty in the cost's units (cost + sum(sigma), rows
    g - sigma / w <= 0, sigma >= 0): the same NLP, but its gradient in sigma is 1 rather
    than w, for which Ipopt's gradient scaling would shrink the whole objective (w > 100).
    On `overtake` at step 40 with the ego 20 m behind the slow vehicle (its lane as the
    reference, H = 20) that took 8-9 Ipopt iterations for w = 1e2-1e4 where s itself took
    15-77 (the hard NLP 9; 17 m behind: 14-68 against 22-57, hard 32); for OSQP the scaling
    decides more (`solvers.sqp_rti._QP`). sigma is appended to w; the slacks of rows not
    binding are pinned to 0, and w is the last parameter (so one compiled library serves
    every weight). ``n_w`` is the size of (X, U), ``n_s`` the slacks' (0 when hard: then the
    NLP above, unchanged).
    """

    def __init__(self, problem: Problem, opts: dict, warm_opts: dict | None = None, build: str = "sx",
                 slack: float = 0.0):
        import casadi as ca

        self.shooting = sh = Shooting(problem, build="sx" if build == "sx" else "mx")
        H, nx, nu = sh.H, sh.nx, sh.nu
        self.slack, self.n_w, self.n_s = float(slack), (nx + nu) * (H + 1), sh.n_ineq if slack > 0 else 0
        X, U = ca.MX.sym("X", nx, H + 1), ca.MX.sym("U", nu, H + 1)
        x0, ref = ca.MX.sym("x0", nx), ca.MX.sym("ref", nx, H + 1)
        R, Q = ca.MX.sym("R", nx, nx), ca.MX.sym("Q", nu, nu)
        E = X - ref
        cost = ca.sum1(ca.sum2(E * ca.mtimes(R, E))) + ca.sum1(ca.sum2(U * ca.mtimes(Q, U)))
        g = [X[:, 0] - x0, ca.vec(sh.step.map(H)(X[:, :H], U[:, :H]) - X[:, 1:])]
        params = [x0, ca.vec(ref), ca.vec(R), ca.vec(Q)]
        w, slacks = [ca.vec(X), ca.vec(U)], []
        weight = ca.MX.sym("slack_weight") if self.n_s else None
        for i, (fun, size) in enumerate(zip(sh.constraints, sh.param_sizes)):
            theta = ca.MX.sym(f"theta{i}", size, H + 1)
            rows = ca.vec(fun(X, U, theta))
            if self.n_s:
                slacks.append(ca.MX.sym(f"sigma{i}", rows.shape[0]))
                rows = rows - slacks[-1] / weight
            g.append(rows)
            params.append(ca.vec(theta))
        if sh.n_rate:  # linear rows, never slacked: with u_prev within the bounds, u_t = u_prev meets them
            Ur = U[sh.rate_inputs.tolist(), :]
            changes = Ur[:, 1:] - Ur[:, :-1]
            if sh.rate_first:
                u_prev = ca.MX.sym("u_prev", sh.rate_inputs.size)
                changes = ca.horzcat(Ur[:, 0] - u_prev, changes)
                params.append(u_prev)
            g.append(ca.vec(changes))
        if self.n_s:
            cost = cost + ca.sum1(ca.vertcat(*slacks))
            w += slacks
            params.append(weight)
        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(*params), "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("ipopt", "ipopt", nlp, opts)
        self.build = build
        if build == "codegen":  # the same functions, compiled: both solver objects load one library
            library = compiled_nlp(self.solver)
            if library is None:
                self.build = "mx"
            else:
                nlp = str(library)
                self.solver = ca.nlpsol("ipopt", "ipopt", nlp, opts)
        # Ipopt's warm_start_init_point is fixed per solver object; started from zero
        # multipliers (a cold start) it took 52 iterations where the plain start took 19
        self.warm_solver = ca.nlpsol("ipopt_warm", "ipopt", nlp, warm_opts) if warm_opts is not None else None
        self.lbg = np.concatenate([np.zeros(sh.n_eq), np.full(sh.n_ineq, -np.inf)])

    def parameters(self, problem: Problem) -> np.ndarray:
        """p for `problem`, in the order of the class's docstring."""
        sh = self.shooting
        parts = [problem.x0, problem.reference.ravel(), problem.state_weight.ravel(order="F"),
                 problem.input_weight.ravel(order="F")]
        parts += [th.ravel(order="F") for th in sh.theta(problem)]
        if sh.rate_first:
            parts.append(problem.u_prev[sh.rate_inputs])
        if self.n_s:
            parts.append(np.array([self.slack]))
        return np.concatenate(parts)

    def bounds(self, problem: Problem) -> dict:
        """lbx, ubx, lbg, ubg for `problem`: the control bounds, the slacks' (with `slack`),
        0 on the equality rows, the constraint rows' `Shooting.constraint_upper` and the rate
        rows' -du_max, du_max."""
        sh = self.shooting
        n_x = sh.nx * (sh.H + 1)
        upper = sh.constraint_upper(problem)
        lbx = [np.full(n_x, -np.inf), np.tile(problem.u_min, sh.H + 1)]
        ubx = [np.full(n_x, np.inf), np.tile(problem.u_max, sh.H + 1)]
        if self.n_s:  # sigma >= 0; pinned to 0 on the rows not binding (their rows are free anyway)
            lbx.append(np.zeros(self.n_s))
            ubx.append(np.where(np.isinf(upper), 0.0, np.inf))
        lbg, ubg = self.lbg, np.concatenate([np.zeros(sh.n_eq), upper])
        if sh.n_rate:
            du = sh.rate_limits(problem)
            lbg, ubg = np.concatenate([lbg, -du]), np.concatenate([ubg, du])
        return dict(lbx=np.concatenate(lbx), ubx=np.concatenate(ubx), lbg=lbg, ubg=ubg)

    def initial_point(self, problem: Problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The decision vector at (states, controls): with slacks, s = max(g, 0) on binding rows
        (`Shooting.slack_start`), the least that makes the point feasible for the slacked
        rows, as sigma = w s."""
        w = self.shooting.pack(states, controls)
        if not self.n_s:
            return w
        return np.concatenate([w, self.slack * self.shooting.slack_start(problem, states, controls)])


class Ipopt:
    """Gradient-based NMPC (the paper's "Optimization" baseline): direct multiple shooting
    (Bock and Plitt, 1984) over ``problem.model.casadi_step`` with CasADi (Andersson et al.,
    Math. Prog. Comp., 2019), solved by the interior-point method Ipopt (Waechter and
    Biegler, Math. Prog., 2006) with MUMPS, every binding constraint hard (`Problem.binding`:
    state-only constraints are not imposed at t = 0).

    The NLP is built once per structure (`structure_key`): x0, the reference, the weights
    and each parametric constraint's step data (``casadi_param``) are parameters, so a
    solve rebuilds nothing. A constraint with only the numeric ``casadi(x, u, t)`` form is
    built into the NLP with its data, so a problem with a new such constraint object costs
    a new NLP build (~0.5 s with the NN model; the last few are cached by identity).

    Rate limits (`Problem.du_max`) are hard linear rows -du_max <= u_t - u_{t-1} <= du_max
    of the inputs they limit, at t = 1..H and, when the problem gives u_prev, at t = 0
    against it (`_NLP`, as acados' and CasADi users write them); du_max and u_prev are data
    of the solve, while which inputs are limited and whether u_prev is given are part of
    the structure. ``slack`` leaves them hard.

    Each solve starts from the previous solution shifted by one step (x_0 the measured
    state; `Shooting.initial_guess`) when the problem's warm start is that solution's plan
    shifted (`Shooting.continues`: the plan was applied), otherwise, with
    ``after_rejection="applied"`` (the default), a cold start from the problem's warm
    start (the plan that was applied instead, or zero controls after the brake) rolled out
    through the model. With
    ``dual_warm_start`` (the default) the multipliers are shifted too
    (`Shooting.shift_duals`) and Ipopt starts from them (warm_start_init_point, barely
    pushed off the bounds); a cold start uses Ipopt's own initialisation. Over 150 steps of
    `overtake` that took 2.2 iterations per warm step (at most 4) against 7.7 (at most
    10-12) with the primal start alone, at both H = 40 and 60, for the same closed-loop
    cost (to 1e-9); the barrier parameter is adaptive.

    A solve that Ipopt does not report as successful returns its last iterate (or, if that
    is not finite, the problem's warm start) with Ipopt's return status as the status;
    nothing is raised.

    With ``slack`` = w > 0 the constraints are softened by the L1 exact penalty (as acados'
    slacks with linear weights zl = zu = w): every binding output becomes g <= s, s >= 0,
    with w sum(s) added to the objective (`_NLP`); the control bounds and the rate limits
    stay hard. For w above the constraints' largest multiplier the solution is the hard one
    wherever that is feasible (Han and Mangasarian, Math. Prog., 1979); where it is not, the
    minimiser of cost + w sum(s) (close to the least violation for w large against the
    cost's pull) instead of a failed solve.

    max_iter:      Ipopt iteration limit.
    max_cpu_time:  Ipopt's CPU-time limit (s); CPU, not wall-clock, time.
    tol:           Ipopt's convergence tolerance.
    hessian:       "exact" or "limited-memory" (L-BFGS).
    linear_solver: Ipopt's linear solver ("mumps"; "ma27" etc. only where HSL is installed).
    mu_strategy:   Ipopt's barrier-parameter update, "adaptive" or "monotone".
    dual_warm_start: warm-start the multipliers too (see above); False: the primal point only.
    after_rejection: where a solve starts after the closed loop rejected the last plan:
                   "applied" (the default) a cold start from the plan applied instead (the
                   problem's warm start: the previous applied plan shifted, or zero controls
                   after the brake; with ``free_start`` the constraint-free solve first);
                   "own" from the last iterate it kept, shifted (with ``dual_warm_start``
                   its multipliers too), as if its plan had been applied: a solver that is
                   never reset. It keeps the last finite iterate, that of a failed solve too
                   (at its CPU cap, say); after a non-finite one it starts cold either way.
                   The two differ only after a rejected plan (docs/planners.md).
    free_start:    on a cold start (no solution of its own to continue), first solve the NLP
                   without its inequality constraints (the dynamics and bounds kept) and start
                   the constrained solve from there, as `sqp_rti`'s constraint-free steps do:
                   from the zero-control rollout through the traffic, `s_bend` at H = 60
                   ended in a local optimum of cost 3937.7 after 90 iterations, from the
                   free solution in 151.8 (the optimum `sqp_rti` and `ieks` find) after 31 + 7.
                   Since obstacles out of the ego's reach drop out of the constraint
                   (`scenarios.Scenario.within_reach`) the plain start reaches 151.8 there
                   too, and still ends in poor optima on `s_bend` at H = 40 (270.8 against
                   150.9) and `overtake` at H = 60 (713.1 against 151.4); the other
                   families' first steps reach the same optima either way.
    verbose:       print Ipopt's iteration log.
    slack:         the L1 penalty weight w of slacked constraints (above), in the cost's
                   units per unit of constraint violation; 0 (the default): hard
                   constraints, the NLP without slacks. Suggested: 1e4 (docs/planners.md).
                   ``Plan.info["max_slack"]`` then holds the largest slack.
    build:         how the model's stage enters the NLP, for the same NLP and the same
                   exact Hessian (default "codegen", the fastest: `benchmarks.ipopt_build`):
                   "sx", its ``casadi_step`` on SX symbols (the 2 x 128 NN
                   unrolled into ~53,000 scalar operations a stage, and its derivatives
                   likewise); "mx", on MX symbols, the matrix products kept as matrix
                   operations, mapped over the horizon (serially) in the same MX NLP
                   (constraints stay SX); "codegen", the "mx" NLP's functions generated as
                   C and compiled once per machine in `prepare` (`compiled_nlp`; "mx" with a
                   warning where no C compiler works). At H = 40 on `overtake`'s warm step:
                   ~0.42 s with "sx", ~0.12 s with "mx", ~0.10 s with "codegen", the same
                   iterates to ~1e-10; the build itself ~0.5 s, ~0.06 s and ~3.5 s (0.2 s
                   once compiled).
    """

    stochastic = False  # no random numbers: one run stands for every seed

    def __init__(self, max_iter: int = 500, max_cpu_time: float = 60.0, tol: float = 1e-6, hessian: str = "exact",
                 linear_solver: str = "mumps", mu_strategy: str = "adaptive", dual_warm_start: bool = True,
                 verbose: bool = False, build: str = "codegen", free_start: bool = True, slack: float = 0.0,
                 after_rejection: str = "applied"):
        check_integer("ipopt", "max_iter", max_iter, 1)
        for key, value in (("max_cpu_time", max_cpu_time), ("tol", tol)):
            check_number("ipopt", key, value)
        if hessian not in ("exact", "limited-memory"):
            raise ValueError(f"ipopt: hessian must be 'exact' or 'limited-memory', got {hessian!r}")
        if not isinstance(linear_solver, str):
            raise ValueError(f"ipopt: linear_solver must be a string, got {linear_solver!r}")
        if mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(f"ipopt: mu_strategy must be 'adaptive' or 'monotone', got {mu_strategy!r}")
        if not isinstance(build, str) or build not in BUILDS:
            raise ValueError(f"ipopt: build must be one of {', '.join(map(repr, BUILDS))}, got {build!r}")
        self.max_iter, self.max_cpu_time, self.tol = int(max_iter), float(max_cpu_time), float(tol)
        self.hessian, self.linear_solver, self.verbose = hessian, linear_solver, check_flag("ipopt", "verbose", verbose)
        self.mu_strategy, self.build = mu_strategy, build
        self.dual_warm_start = check_flag("ipopt", "dual_warm_start", dual_warm_start)
        self.free_start = check_flag("ipopt", "free_start", free_start)
        self.slack = check_number("ipopt", "slack", slack, strict=False)
        self.after_rejection = check_after_rejection("ipopt", after_rejection)
        self.name = stable_name("ipopt", Ipopt, max_iter=self.max_iter, max_cpu_time=self.max_cpu_time, tol=self.tol,
                                hessian=self.hessian, linear_solver=self.linear_solver, mu_strategy=self.mu_strategy,
                                dual_warm_start=self.dual_warm_start, build=self.build, free_start=self.free_start,
                                slack=self.slack, after_rejection=self.after_rejection)
        self._nlps = BuildCache(lambda problem: _NLP(problem, self._options(False),
                                                     self._options(True) if self.dual_warm_start else None,
                                                     self._build_for(problem), self.slack),
                                tag=("slack", self.slack) if self.slack > 0 else None)
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._last = None  # (structure key, states, controls, lam_x, lam_g) of the previous solve

    @staticmethod
    def key_options(options: dict) -> dict:
        """A results key without ``verbose``: Ipopt's log changes no number; ``slack`` as a
        float (0 and 0.0 are the same hard NLP)."""
        options.pop("verbose", None)
        return _float_slack(options)

    def _build_for(self, problem: Problem) -> str:
        """The build for `problem`'s NLP: "codegen" compiles (seconds) once per structure, so
        a problem with a constraint that is not parametric, whose every new object is a new
        NLP built inside the timed `plan`, gets "mx" instead."""
        if self.build == "codegen" and not all(is_parametric(c) for c in problem.constraints):
            return "mx"
        return self.build

    def _options(self, warm: bool) -> dict:
        """Ipopt's options; `warm`: for a start from shifted multipliers."""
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
        if warm:  # start from the shifted multipliers too, barely pushed off the bounds
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6})
        return opts

    def _nlp(self, problem: Problem):
        return self._nlps.get(problem)

    def prepare(self, problem: Problem) -> None:
        """Build (untimed, once) the NLP for this problem's structure."""
        self._nlp(problem)

    def _continuing(self, problem: Problem, key, sh) -> bool:
        """Whether this solve continues the last one: its plan was applied
        (`Shooting.continues`), or ``after_rejection="own"`` continues it whatever was applied."""
        return self._last is not None and self._last[0] == key and sh.continues(problem, self._last[2],
                                                                               self.after_rejection)

    def start(self, problem: Problem, key, nlp: _NLP) -> dict:
        """The initial point of the solve of `problem`: x0, and with ``dual_warm_start``
        lam_x0 and lam_g0 (the previous solve's, shifted)."""
        sh = nlp.shooting
        warm = self._continuing(problem, key, sh)
        states, controls = sh.initial_guess(problem, self._last[1:3] if warm else None)
        args = {"x0": nlp.initial_point(problem, states, controls)}
        if warm and self.dual_warm_start:
            lam_x, lam_g = self._last[3:]
            n_x = sh.nx * (sh.H + 1)
            lam = [np.zeros(n_x), sh.shift_control_duals(lam_x[n_x:nlp.n_w])]
            if nlp.n_s:  # the slacks' bound multipliers, per row as the constraint rows'
                lam.append(sh.shift_rows(lam_x[nlp.n_w:], problem))
            args["lam_x0"] = np.concatenate(lam)
            args["lam_g0"] = sh.shift_duals(lam_g, problem)
        return args

    def plan(self, problem: Problem) -> Plan:
        key, nlp = self._nlp(problem)
        sh = nlp.shooting
        start = self.start(problem, key, nlp)
        solver = nlp.warm_solver if "lam_g0" in start else nlp.solver
        bounds, free_iterations = nlp.bounds(problem), 0
        cold = "lam_g0" not in start and not self._continuing(problem, key, sh)
        self._last = None  # until this solve gives a finite iterate: a raised solve leaves nothing to continue
        if cold and self.free_start and sh.n_ineq:  # the rate rows stay: feasible with u_prev in the bounds
            free = dict(bounds, ubg=np.concatenate([bounds["ubg"][:sh.n_eq], np.full(sh.n_ineq, np.inf),
                                                    bounds["ubg"][sh.n_eq + sh.n_ineq:]]))
            if nlp.n_s:  # the slacks pinned to 0: the hard NLP's free solve
                free["ubx"] = np.concatenate([bounds["ubx"][:nlp.n_w], np.zeros(nlp.n_s)])
                start = dict(start, x0=np.concatenate([start["x0"][:nlp.n_w], np.zeros(nlp.n_s)]))
            first = nlp.solver(p=nlp.parameters(problem), **free, **start)
            free_iterations = int(nlp.solver.stats().get("iter_count", 0))
            if np.all(np.isfinite(np.array(first["x"]))):
                start = {"x0": nlp.initial_point(problem, *sh.unpack(np.array(first["x"]).ravel()[:nlp.n_w]))}
        sol = solver(p=nlp.parameters(problem), **bounds, **start)
        stats = solver.stats()
        return_status = stats.get("return_status", "unknown")
        status = "ok" if stats.get("success", False) and return_status in SUCCESS else return_status
        w = np.array(sol["x"]).ravel()
        states, controls = sh.unpack(w[:nlp.n_w])
        slacks = {"max_slack": float(w[nlp.n_w:].max(initial=0.0)) / self.slack} if self.slack > 0 else {}
        lam_x, lam_g = np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel()
        if np.all(np.isfinite(controls)) and np.all(np.isfinite(states)):
            if np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g)):  # else nothing to continue from
                self._last = (key, states, controls, lam_x, lam_g)
        else:
            controls = problem.warm_start if problem.warm_start is not None else np.zeros_like(controls)
        controls = np.clip(controls, problem.u_min, problem.u_max)
        return Plan.from_controls(problem, controls, status=status, iterations=int(stats.get("iter_count", -1)),
                                  ipopt_status=return_status, objective=float(sol["f"]),
                                  shooting_states=states, cold_start=cold, free_iterations=free_iterations,
                                  **slacks)


def _float_slack(options: dict) -> dict:
    """`options` with a numeric ``slack`` as a float: one spelling of one weight in a key."""
    value = options.get("slack")
    if isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
        options["slack"] = float(value)
    return options
