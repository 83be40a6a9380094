"""MPPI through the pytorch_mppi package: a thin adapter, the library does the algorithm."""
from __future__ import annotations

import functools

import numpy as np

from . import stable_name
from .base import Plan, Problem, check_integer, check_number, limit_rates, own_violation, project_rates


def limit_rates_torch(actions, u_min, u_max, du_max=None, u_prev=None):
    """`solvers.base.limit_rates` in torch (`project_rates` with torch.clamp): `actions`
    (..., T, nu) and every tensor in their dtype; returns a new tensor of their shape."""
    import torch

    return project_rates(actions, u_min, u_max, du_max, u_prev, torch.clamp,
                         lambda parts, axis: torch.stack(parts, dim=axis))


@functools.lru_cache(maxsize=None)
def _library_class():
    """pytorch_mppi's MPPI with its action bound (`_bound_action`) made the rate-limit
    projection `limit_rates_torch` against the `du_max` and `u_prev` tensors the planner
    sets on it before each solve (None for either: as `limit_rates`)."""
    from pytorch_mppi import MPPI as Library

    class RateLimitedMPPI(Library):
        du_max = None
        u_prev = None

        def _bound_action(self, action):
            # pytorch_mppi 0.9.1 calls this once per solve, in _compute_perturbed_action_and_noise,
            # on the K perturbed sequences U + noise (K, T, nu); what it returns is what the
            # rollouts cost (perturbed_action) and what the update averages: it sets
            # noise = perturbed_action - U and U += sum_k omega_k noise_k, so the new U is
            # sum_k omega_k perturbed_action_k (the omegas sum to 1). The box and the rate
            # limits (u_prev fixed) are convex, so that average of projected samples stays
            # within them, up to rounding.
            return limit_rates_torch(action, self.u_min, self.u_max, self.du_max, self.u_prev)

    return RateLimitedMPPI


class MPPI:
    """Model Predictive Path Integral control (Williams et al., "Information Theoretic MPC
    for Model-Based Reinforcement Learning", ICRA 2017), as implemented by the
    ``pytorch_mppi`` package (0.9.1), over ``problem.model.torch_step`` and
    ``Constraint.torch``.

    The running cost of the step into x_{t+1} under u_t is the problem's stage cost
    (x_{t+1} - r_{t+1})' R (x_{t+1} - r_{t+1}) + u_t' Q u_t plus `penalty` times the sum of
    the positive parts of every constraint at t+1; the library adds its own
    control-perturbation cost. Each perturbed sample is projected onto the bounds and the
    rate limits (``problem.du_max``, u_0 against ``problem.u_prev``) before it is rolled out
    (`limit_rates_torch`, in the library's action-bounding hook): the library's update
    averages the projected samples, so with rate limits its nominal sequence stays within
    them (without, the projection is the library's own clamp to the bounds). The plan is
    the nominal sequence with u_H = 0 appended (only the cost sees u_H), passed through
    `limit_rates` (the bounds; with rate limits u_H goes towards 0 as far as they let it,
    and rounding is cleaned up); its states and cost come from ``problem.rollout`` and
    ``problem.cost`` like every other planner's. The status is "infeasible" when that plan's
    own prediction breaks a constraint (the penalty makes them soft; ``info["violation"]``
    says by how much), "ok" otherwise. Consecutive solves keep the library's
    controller, so its own shift warm-starts them; a problem without a warm start starts
    from zero controls. With rate limits, the nominal sequence a solve starts from (shifted,
    the problem's warm start, or zeros) is first projected against this problem's u_prev.
    pytorch_mppi draws from torch's global generator: each solve runs inside
    ``torch.random.fork_rng`` seeded from this planner's numpy generator, so it is
    deterministic for a seed and leaves the caller's torch state alone.

    ensemble:    K, the number of sampled control sequences.
    temperature: the library's lambda_.
    noise:       std of the control perturbations, as a fraction of each input's range
                 (u_max - u_min); a number or one per input.
    penalty:     weight on constraint violation in the running cost.
    dtype:       "float64" (default, as every enkmp planner: equal arithmetic for all) or
                 "float32" (the library's usual; faster).
    """

    stochastic = True  # plans depend on the seed of `reset`

    def __init__(self, ensemble: int = 200, temperature: float = 1.0, noise=0.03, penalty: float = 1e4,
                 dtype: str = "float64"):
        check_integer("mppi", "ensemble", ensemble, 1)
        check_number("mppi", "temperature", temperature)
        check_number("mppi", "penalty", penalty, strict=False)
        noise_arr = np.atleast_1d(np.asarray(noise, dtype=float))
        if not np.all(np.isfinite(noise_arr)) or np.any(noise_arr <= 0):
            raise ValueError(f"mppi: noise must be > 0, got {noise!r}")
        if dtype not in ("float32", "float64"):
            raise ValueError(f"mppi: dtype must be 'float32' or 'float64', got {dtype!r}")
        self.ensemble, self.temperature, self.noise = int(ensemble), float(temperature), noise
        self.penalty, self.dtype = float(penalty), dtype
        self.name = stable_name("mppi", MPPI, ("ensemble",), ensemble=self.ensemble, temperature=self.temperature,
                                noise=self.noise, penalty=self.penalty, dtype=self.dtype)
        self.reset(0)

    @staticmethod
    def key_options(options: dict) -> dict:
        """One spelling for a results key: a noise given per input with one value for
        every input is that value (it runs the same)."""
        noise = options.get("noise")
        if isinstance(noise, (list, tuple, np.ndarray)) and len(noise) and np.all(np.asarray(noise) == noise[0]):
            options["noise"] = float(noise[0])
        return options

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._ctrl, self._key, self._fresh = None, None, True

    def _controller(self, problem: Problem, torch):
        Library = _library_class()
        dtype = getattr(torch, self.dtype)
        H, nu = problem.horizon, problem.nu
        span = problem.u_max - problem.u_min
        std = np.broadcast_to(np.atleast_1d(np.asarray(self.noise, dtype=float)), (nu,)) * span
        state = {"problem": problem}

        def dynamics(x, u):
            return problem.model.torch_step(x, u)

        def running_cost(x, u, t):
            p = state["problem"]
            tensors = state["tensors"]
            e = x - tensors["reference"][t + 1]
            cost = ((e @ tensors["R"]) * e).sum(-1) + ((u @ tensors["Q"]) * u).sum(-1)
            for c in p.constraints:
                cost = cost + self.penalty * torch.clamp(c.torch(x, u, t + 1), min=0).sum(-1)
            return cost

        ctrl = Library(dynamics, running_cost, problem.nx, noise_sigma=torch.diag(torch.as_tensor(std ** 2, dtype=dtype)),
                       num_samples=self.ensemble, horizon=H, lambda_=self.temperature,
                       u_min=torch.tensor(problem.u_min, dtype=dtype), u_max=torch.tensor(problem.u_max, dtype=dtype),
                       U_init=torch.zeros(H, nu, dtype=dtype), step_dependent_dynamics=True)
        # pytorch_mppi 0.9.1 passes t to the running cost only with step_dependent_dynamics;
        # the dynamics themselves do not depend on t
        ctrl._dynamics_fn = lambda x, u, t: dynamics(x, u)
        ctrl._running_cost_fn = running_cost
        return ctrl, state

    def prepare(self, problem: Problem) -> None:
        """Build the library's controller and warm torch up on the model (untimed)."""
        import torch

        self._ensure(problem, torch)
        x = torch.zeros(self.ensemble, problem.nx, dtype=getattr(torch, self.dtype))
        with torch.no_grad():
            problem.model.torch_step(x, torch.zeros(self.ensemble, problem.nu, dtype=x.dtype))

    def _ensure(self, problem: Problem, torch) -> bool:
        """The controller for this problem's structure; True when it was just built."""
        key = (id(problem.model), problem.horizon, problem.nu)
        if self._ctrl is not None and self._key == key:
            return False
        self._ctrl, self._state = self._controller(problem, torch)
        self._key, self._fresh = key, True
        return True

    def plan(self, problem: Problem) -> Plan:
        import torch

        dtype = getattr(torch, self.dtype)
        self._ensure(problem, torch)
        fresh, self._fresh = self._fresh, False
        ctrl, state = self._ctrl, self._state
        state["problem"] = problem
        state["tensors"] = {"reference": torch.tensor(problem.reference, dtype=dtype),  # copies: the problem's
                            "R": torch.tensor(problem.state_weight, dtype=dtype),   # arrays are read-only
                            "Q": torch.tensor(problem.input_weight, dtype=dtype)}
        # this problem's limits, read afresh each solve: the controller outlives the problem,
        # and u_prev is the control last applied, which need not be the last plan's u_0
        # (a fallback, a rejected plan)
        ctrl.du_max = None if problem.du_max is None else torch.tensor(problem.du_max, dtype=dtype)
        ctrl.u_prev = None if problem.u_prev is None else torch.tensor(problem.u_prev, dtype=dtype)
        if problem.warm_start is None:
            ctrl.U = torch.zeros(problem.horizon, problem.nu, dtype=dtype)
        elif fresh:
            ctrl.U = torch.tensor(problem.warm_start[:problem.horizon], dtype=dtype)
        else:
            ctrl.shift_nominal_trajectory()  # the library's shift: drop u_0, u_init (0) at the end
        if problem.du_max is not None:
            # centre the samples on a sequence that starts from this u_prev and keeps the rates
            # (the shifted one ends in 0 and was planned from the last plan's u_0, which a
            # fallback may not have applied), not one that the projection would cut at t = 0
            # for most samples; the update's feasibility does not need it (it averages
            # projected samples)
            ctrl.U = limit_rates_torch(ctrl.U, ctrl.u_min, ctrl.u_max, ctrl.du_max, ctrl.u_prev)
        with torch.random.fork_rng(), torch.no_grad():
            torch.manual_seed(int(self._rng.integers(2 ** 62)))
            ctrl.command(torch.tensor(problem.x0, dtype=dtype), shift_nominal_trajectory=False)
        U = ctrl.U.detach().to(torch.float64).numpy()
        controls = limit_rates(problem, np.vstack([U, np.zeros((1, problem.nu))]))
        states = problem.rollout(controls)
        # the penalty makes constraints soft: say so when the plan breaks one ("infeasible", as
        # random shooting does); the closed loop judges every plan by its own rule regardless
        violation = float(own_violation(problem, states, controls))
        return Plan.from_controls(problem, controls, status="ok" if violation <= 0 else "infeasible", states=states,
                                  samples=self.ensemble, violation=violation)
