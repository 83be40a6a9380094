"""The planning contract: what a planner is given (`Problem`) and what it returns (`Plan`).

Shapes use fixed symbols, batch dimensions first: ``nx`` state size, ``nu`` input
size, ``H`` horizon, ``N`` samples. A `Problem` is one receding-horizon NMPC instance,
the paper's eq. (7):

    min  sum_{t=0}^{H} (x_t - r_t)' R (x_t - r_t) + u_t' Q u_t
    s.t. x_{t+1} = f(x_t, u_t),  g(x_t, u_t, t) <= 0,  u_min <= u_t <= u_max,

with ``R = state_weight`` and ``Q = input_weight`` (the paper's naming, which is swapped
against the usual one). Nothing here knows that the model is a car.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Model(Protocol):
    """Discrete-time dynamics ``x_{t+1} = f(x_t, u_t)`` with a sampling period ``dt`` (s).

    ``step`` is numpy and batched: ``(..., nx), (..., nu) -> (..., nx)``.
    ``casadi_step`` maps CasADi column symbols ``(nx, 1), (nu, 1) -> (nx, 1)``.
    ``torch_step`` maps torch tensors, batched like ``step``.
    """

    nx: int
    nu: int
    dt: float

    def step(self, x, u): ...

    def casadi_step(self, x, u): ...

    def torch_step(self, x, u): ...


@runtime_checkable
class Constraint(Protocol):
    """Inequality constraints ``g(x, u, t) <= 0`` (feasible when every entry is <= 0).

    ``t`` is the step inside the horizon, ``0..H``. The numpy form is batched:
    ``x (..., nx), u (..., nu)`` give ``(..., ng)``, and ``t`` may be an int or an integer
    array that broadcasts against the batch dimensions (``np.arange(H + 1)`` with
    ``x (N, H+1, nx)``). ``casadi`` takes column symbols and an int ``t`` and returns
    ``(ng, 1)``; ``torch`` is batched like the numpy form.
    """

    ng: int

    def __call__(self, x, u, t): ...

    def casadi(self, x, u, t): ...

    def torch(self, x, u, t): ...


def _as_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Problem.{name}: not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise ValueError(f"Problem.{name}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"Problem.{name}: contains non-finite values")
    arr.setflags(write=False)
    return arr


def _check_weight(name: str, w: np.ndarray) -> None:
    if not np.allclose(w, w.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"Problem.{name}: not symmetric")
    smallest = np.linalg.eigvalsh(w).min()
    if smallest < -1e-10 * max(1.0, np.abs(w).max()):
        raise ValueError(f"Problem.{name}: not positive semi-definite (smallest eigenvalue {smallest:.3g})")


@dataclass(frozen=True)
class Problem:
    """One receding-horizon NMPC instance (paper eq. 7). Validated on construction.

    model:        the prediction model (`Model`).
    x0:           (nx,) the state now.
    reference:    (H+1, nx) reference states r_0..r_H.
    state_weight: (nx, nx) R, symmetric positive semi-definite.
    input_weight: (nu, nu) Q, symmetric positive semi-definite.
    u_min, u_max: (nu,) control bounds, u_min <= u_max.
    constraints:  `Constraint` objects, each evaluated at t = 0..H.
    warm_start:   (H+1, nu) the previous plan shifted by one step, or None.
    u_prev:       (nu,) the control applied at the step before this one, within the bounds, or
                  None (none known).
    du_max:       (nu,) the largest change of each input from one step to the next,
                  |u_t - u_{t-1}| <= du_max for t = 1..H, and at t = 0 against u_prev when
                  it is given (an actuator's rate limit times dt: steering rate, jerk);
                  inf where an input's rate is free, None (the default) when every one is.
    """

    model: Model
    x0: np.ndarray
    reference: np.ndarray
    state_weight: np.ndarray
    input_weight: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    constraints: tuple = ()
    warm_start: np.ndarray | None = None
    u_prev: np.ndarray | None = None
    du_max: np.ndarray | None = None

    def __post_init__(self):
        model = self.model
        for attr in ("nx", "nu", "dt", "step"):
            if not hasattr(model, attr):
                raise ValueError(f"Problem.model: {type(model).__name__} has no attribute {attr!r}")
        nx, nu = int(model.nx), int(model.nu)
        ref = np.asarray(self.reference)
        if ref.ndim != 2 or ref.shape[0] < 2:
            raise ValueError(f"Problem.reference: shape {ref.shape}, expected (H+1, {nx}) with H >= 1")
        horizon = ref.shape[0] - 1
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731  (frozen dataclass)
        set_("x0", _as_array("x0", self.x0, (nx,)))
        set_("reference", _as_array("reference", self.reference, (horizon + 1, nx)))
        set_("state_weight", _as_array("state_weight", self.state_weight, (nx, nx)))
        set_("input_weight", _as_array("input_weight", self.input_weight, (nu, nu)))
        set_("u_min", _as_array("u_min", self.u_min, (nu,)))
        set_("u_max", _as_array("u_max", self.u_max, (nu,)))
        _check_weight("state_weight", self.state_weight)
        _check_weight("input_weight", self.input_weight)
        bad = np.flatnonzero(self.u_min > self.u_max)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"Problem.u_min: u_min[{i}] = {self.u_min[i]} > u_max[{i}] = {self.u_max[i]}")
        if self.warm_start is not None:
            set_("warm_start", _as_array("warm_start", self.warm_start, (horizon + 1, nu)))
        if self.u_prev is not None:
            set_("u_prev", _as_array("u_prev", self.u_prev, (nu,)))
            # an actuator's last control lies within its bounds; one outside them would make the
            # rate rows at t = 0 and the bounds infeasible together (`limit_rates` assumes it)
            out = np.flatnonzero((self.u_prev < self.u_min) | (self.u_prev > self.u_max))
            if out.size:
                i = int(out[0])
                raise ValueError(f"Problem.u_prev: u_prev[{i}] = {self.u_prev[i]} outside the bounds "
                                 f"[{self.u_min[i]}, {self.u_max[i]}]")
        if self.du_max is not None:
            try:
                du = np.array(self.du_max, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"Problem.du_max: not a numeric array ({exc})") from None
            if du.shape != (nu,):
                raise ValueError(f"Problem.du_max: shape {du.shape}, expected ({nu},)")
            bad = np.flatnonzero(~(du > 0))  # NaN and <= 0; inf is allowed (a free rate)
            if bad.size:
                i = int(bad[0])
                raise ValueError(f"Problem.du_max: du_max[{i}] = {du[i]}, expected > 0 (inf for a free rate)")
            du.setflags(write=False)
            set_("du_max", None if np.all(np.isinf(du)) else du)
        constraints = tuple(self.constraints)
        for i, c in enumerate(constraints):
            if not callable(c) or not isinstance(getattr(c, "ng", None), int):
                raise ValueError(f"Problem.constraints[{i}]: {type(c).__name__} is not a Constraint (needs ng and __call__)")
        set_("constraints", constraints)

    # --- derived -------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        """H: the number of steps predicted ahead (the reference has H + 1 points)."""
        return self.reference.shape[0] - 1

    @property
    def nx(self) -> int:
        return int(self.model.nx)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def ng(self) -> int:
        """Total number of constraint outputs per step (control bounds not included)."""
        return sum(c.ng for c in self.constraints)

    @property
    def binding(self) -> np.ndarray:
        """(H+1, ng) bool: which constraint outputs a plan must satisfy at each step t.

        Every output at t = 1..H; at t = 0 only those of constraints that depend on the
        input (`depends_on_input`): a constraint on the state alone cannot be changed at
        t = 0, so no planner imposes it there and `violation` does not count it. The same
        rule for every planner.
        """
        mask = np.ones((self.horizon + 1, self.ng), dtype=bool)
        col = 0
        for c in self.constraints:
            mask[0, col:col + c.ng] = depends_on_input(c)
            col += c.ng
        return mask

    @property
    def rate_limited(self) -> bool:
        """Whether some input's step-to-step change is bounded (`du_max`)."""
        return self.du_max is not None

    def control_changes(self, controls: np.ndarray) -> np.ndarray:
        """u_t - u_{t-1} for t = 0..H, with u_{-1} = u_prev (row 0 is 0 when u_prev is None):
        (..., H+1, nu) -> (..., H+1, nu)."""
        controls = np.asarray(controls)
        before = controls[..., :1, :] if self.u_prev is None else self.u_prev
        return np.concatenate([controls[..., :1, :] - before, np.diff(controls, axis=-2)], axis=-2)

    def rate_excess(self, controls: np.ndarray) -> np.ndarray:
        """|u_t - u_{t-1}| - du_max for t = 0..H ((..., H+1, nu) -> (..., H+1, nu)), feasible
        where <= 0; -inf where the rate is free and, without u_prev, at t = 0. An all -inf
        array when the problem has no rate limit."""
        controls = np.asarray(controls)
        if self.du_max is None:
            return np.full(controls.shape, -np.inf)
        with np.errstate(invalid="ignore"):  # inf - inf where a rate is free
            excess = np.abs(self.control_changes(controls)) - self.du_max
        excess = np.where(np.isinf(self.du_max), -np.inf, excess)
        if self.u_prev is None:
            excess[..., 0, :] = -np.inf
        return excess

    def rollout(self, controls: np.ndarray) -> np.ndarray:
        """States predicted by `model` from `x0`: controls (..., H+1, nu) -> states (..., H+1, nx).

        The last control u_H enters the cost only, as in eq. (7).
        """
        controls = np.asarray(controls)
        x = np.broadcast_to(self.x0.astype(controls.dtype, copy=False), controls.shape[:-2] + (self.nx,))
        states = [x]
        for t in range(self.horizon):
            x = self.model.step(x, controls[..., t, :])
            states.append(x)
        return np.stack(states, axis=-2)

    def cost(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """Eq. (7): sum_t (x_t - r_t)' R (x_t - r_t) + u_t' Q u_t. (..., H+1, nx), (..., H+1, nu) -> (...)."""
        e = np.asarray(states) - self.reference
        u = np.asarray(controls)
        return np.einsum("...ti,ij,...tj->...", e, self.state_weight, e) + np.einsum(
            "...ti,ij,...tj->...", u, self.input_weight, u
        )

    def constraint_values(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """g(x_t, u_t, t) of every constraint, stacked: (..., H+1, nx), (..., H+1, nu) -> (..., H+1, ng)."""
        states, controls = np.asarray(states), np.asarray(controls)
        t = np.arange(self.horizon + 1)
        batch = np.broadcast_shapes(states.shape[:-1], controls.shape[:-1])
        if not self.constraints:
            return np.zeros(batch + (0,))
        parts = [np.broadcast_to(c(states, controls, t), batch + (c.ng,)) for c in self.constraints]
        return np.concatenate(parts, axis=-1)

    def violation(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The largest positive part of every control bound, every rate limit (`du_max`) and
        every `binding` constraint output (state-only constraints are not counted at t = 0):
        -> (...), >= 0."""
        controls = np.asarray(controls)
        bounds = np.maximum(controls - self.u_max, self.u_min - controls).max(axis=(-1, -2))
        worst = np.maximum(bounds, 0.0)
        if self.du_max is not None:
            worst = np.maximum(worst, self.rate_excess(controls).max(axis=(-1, -2)))
        g = self.constraint_values(states, controls)
        if g.shape[-1]:
            g = np.where(self.binding, g, -np.inf)
            worst = np.maximum(worst, g.max(axis=(-1, -2)))
        return worst


@dataclass(frozen=True)
class Plan:
    """What a planner returns for one `Problem`.

    u:        (nu,) the control to apply now (controls[0]).
    controls: (H+1, nu) the planned controls.
    states:   (H+1, nx) the states they give under `problem.model`.
    cost:     `problem.cost(states, controls)`: the same formula for every planner.
    status:   "ok", or why not ("max_iter", "nan", "fallback", ...).
    info:     planner-specific diagnostics (iterations, ensemble spread, ...).
    """

    u: np.ndarray
    controls: np.ndarray
    states: np.ndarray
    cost: float
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_controls(cls, problem: Problem, controls: np.ndarray, status: str = "ok", states=None, **info) -> "Plan":
        """Build a plan from planned controls: roll them out (unless the planner passes their
        rollout under ``problem.model`` as `states`) and score them with the shared cost."""
        controls = np.asarray(controls, dtype=np.float64)
        states = problem.rollout(controls) if states is None else np.asarray(states, dtype=np.float64)
        cost = float(problem.cost(states, controls))
        if status == "ok" and not (np.all(np.isfinite(controls)) and np.all(np.isfinite(states)) and np.isfinite(cost)):
            status = "nan"
        return cls(u=controls[0].copy(), controls=controls, states=states, cost=cost, status=status, info=info)


@runtime_checkable
class Planner(Protocol):
    """A planner: ``reset`` builds and seeds (untimed), ``plan`` solves one `Problem` (timed).

    A planner may also define ``prepare(problem) -> None``: untimed work that depends only on
    a problem's structure (an NLP graph, compiled code). The closed loop calls it once
    before the first step. The status says what the planner itself found: "ok", or why
    not ("infeasible": its plan breaks a constraint; "nan"; a solver's return status). The
    closed loop records it but judges every plan by one rule of its own
    (`enkmp.closed_loop.judge`), whatever the status says.
    """

    name: str

    def reset(self, seed: int) -> None: ...

    def plan(self, problem: Problem) -> Plan: ...


def depends_on_input(constraint) -> bool:
    """Whether `constraint` may depend on u (its ``depends_on_input``; True when it does not say)."""
    return bool(getattr(constraint, "depends_on_input", True))


def check_integer(planner: str, key: str, value, low: int) -> int:
    """`value` as an int, or ValueError "<planner>: <key> must be an integer >= low"."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{planner}: {key} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_flag(planner: str, key: str, value) -> bool:
    """`value` as a bool, or ValueError "<planner>: <key> must be true or false": a flag is a
    bool (or 0/1, the store's canonical spelling), never a string such as "False", which
    `bool()` would silently read as True."""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
        return bool(value)
    raise ValueError(f"{planner}: {key} must be true or false, got {value!r}")


def check_number(planner: str, key: str, value, strict: bool = True) -> float:
    """`value` as a float, or ValueError unless it is finite and > 0 (>= 0 when not `strict`)."""
    bad = isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not np.isfinite(value)
    if bad or (value <= 0 if strict else value < 0):
        raise ValueError(f"{planner}: {key} must be a finite number {'>' if strict else '>='} 0, got {value!r}")
    return float(value)


RATE_ROUNDING = 1e-12
"""What `limit_rates` leaves past a rate limit: it sets u_t to u_{t-1} +- du_max, whose
difference can round a few ulps above du_max. Ignored where a sampling planner reads its own
plan's violation (`own_violation`; in the units of the inputs and of the constraints: far
below either's tolerance)."""


def own_violation(problem: Problem, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """`Problem.violation` of (batches of) states and controls, taken as 0 where a
    rate-limited problem's is at most `RATE_ROUNDING` (what `limit_rates` leaves): how a
    sampling planner tells whether its own plan meets the constraints."""
    violation = problem.violation(states, controls)
    if problem.rate_limited:
        violation = np.where(violation <= RATE_ROUNDING, 0.0, violation)
    return violation


def project_rates(actions, u_min, u_max, du_max, u_prev, clip, stack):
    """The rate projection of `limit_rates`, written once for numpy and torch: `actions`
    (..., T, nu) clipped to [u_min, u_max] and, with `du_max`, each u_t then clipped to
    [u_{t-1} - du_max, u_{t-1} + du_max] and again to the bounds, in order along t (u_{-1}
    = `u_prev`; at t = 0 without it, no rate limit). `clip(x, lo, hi)` and `stack(parts,
    axis)` are the array library's (np.clip and np.stack; torch.clamp and torch.stack)."""
    out = clip(actions, u_min, u_max)
    if du_max is None:
        return out
    steps, previous = [], u_prev
    for t in range(out.shape[-2]):
        u = out[..., t, :]
        if previous is not None:
            u = clip(clip(u, previous - du_max, previous + du_max), u_min, u_max)
        steps.append(u)
        previous = u
    return stack(steps, -2)


def limit_rates(problem: Problem, controls: np.ndarray) -> np.ndarray:
    """`controls` (..., H+1, nu) made to honour the bounds and the rate limits: each u_t is
    clipped to [u_{t-1} - du_max, u_{t-1} + du_max] (u_{-1} = u_prev; at t = 0 without it,
    no rate limit) and then to [u_min, u_max], in order along t (`project_rates`). The
    nearest such sequence step by step, not in norm; the identity (bar the bounds) without
    `du_max`. A sampling planner applies it to its samples, so that each one is a control
    sequence the car can follow. Feasible whenever u_prev lies within the bounds.
    """
    return project_rates(np.asarray(controls, dtype=np.float64), problem.u_min, problem.u_max, problem.du_max,
                         problem.u_prev, np.clip, lambda parts, axis: np.stack(parts, axis=axis))


def shift(controls: np.ndarray) -> np.ndarray:
    """The warm start for the next step: drop u_0 and repeat the last control. (H+1, nu) -> (H+1, nu)."""
    controls = np.asarray(controls)
    return np.concatenate([controls[1:], controls[-1:]], axis=0)
