"""A base for constraints that are simple functions of features affine in (x, u).

    g(x, u, t) = psi([x; u]' F_t + f_t)

with per-step data F_t (nx+nu, q), f_t (q,) (obstacle poses, road anchors, ...) and psi
written once, in `from_features(q, xp)`, for numpy, CasADi and torch (`solvers.backend`).
Two things follow. A sampling planner that evaluates every constraint N x (H+1) times
per solve can stack the F_t of all such constraints into one matrix product
(`solvers.virtual_system.VirtualSystem` does). And a gradient solver can build its NLP
once and pass theta_t = [F_t; f_t] as a parameter (`casadi_param`).
"""
from __future__ import annotations

import numpy as np

from .backend import casadi_ops, numpy_ops, torch_ops


class AffineFeatureConstraint:
    """g(x, u, t) = from_features([x; u]' F[t] + f[t]) <= 0.

    F: (H+1, nx+nu, q) and f: (H+1, q): the affine features at each step t = 0..H.
    Subclasses set `ng` and define `from_features(q, xp)`: a feature block, (..., q) for
    numpy and torch or a column (q, 1) for CasADi, to the constraint block (..., ng) or
    (ng, 1). `part(q, a, b)` of the namespace slices features a..b in either layout.
    """

    ng: int = 0

    def __init__(self, F: np.ndarray, f: np.ndarray, nx: int):
        F, f = np.array(F, dtype=np.float64), np.array(f, dtype=np.float64)
        if F.ndim != 3 or f.shape != (F.shape[0], F.shape[2]):
            raise ValueError(f"{type(self).__name__}: F {F.shape} and f {f.shape} must be (H+1, nx+nu, q) and (H+1, q)")
        F.setflags(write=False)
        f.setflags(write=False)
        self.F, self.f, self.nx = F, f, int(nx)
        self._torch = {}

    @property
    def depends_on_input(self) -> bool:
        """False when no feature involves u: then g depends on the state alone and is not
        imposed at t = 0 (`solvers.Problem.binding`)."""
        return bool(np.any(self.F[:, self.nx:, :] != 0))

    @property
    def features(self) -> int:
        return self.F.shape[2]

    @property
    def param_size(self) -> int:
        """Size of theta_t = [F_t (row-major); f_t], the step data `casadi_param` takes."""
        return self.F.shape[1] * self.F.shape[2] + self.F.shape[2]

    def params(self, t: int) -> np.ndarray:
        return np.concatenate([self.F[t].ravel(), self.f[t]])

    # The attributes `from_features` reads besides the step data (F, f): a class that declares
    # them here (itself, not by inheritance) gets a cheap `structure_token`; any other falls
    # back to its symbolic graph, which names whatever it bakes in.
    baked: tuple[str, ...] | None = None

    def structure_token(self):
        """What `casadi_param`'s graph depends on, cheaply, or None when the class cannot say:
        the class itself and the values of the attributes it declares in its own `baked`
        (arrays by dtype, shape and bytes). Equal tokens mean the same parametric graph, so
        the solvers' build cache reuses the NLP; None makes it compare graphs instead. A
        subclass inherits no `baked`: it may read more than its parent in `from_features`."""
        baked = type(self).__dict__.get("baked")
        if baked is None:
            return None
        values = []
        for name in baked:
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                value = (value.dtype.str, value.shape, value.tobytes())
            values.append((name, value))
        token = (type(self), self.F.shape[1:], tuple(values))
        try:
            hash(token)
        except TypeError:  # an attribute that does not hash: let the graph decide
            return None
        return token

    def from_features(self, q, xp):
        raise NotImplementedError

    def __call__(self, x, u, t):
        x, u = np.asarray(x), np.asarray(u)
        F, nx = self.F[t], self.nx
        q = (x[..., None, :] @ F[..., :nx, :])[..., 0, :] + (u[..., None, :] @ F[..., nx:, :])[..., 0, :] + self.f[t]
        return self.from_features(q, numpy_ops)

    def casadi(self, x, u, t):
        import casadi

        return self.casadi_param(x, u, casadi.DM(self.params(int(t))))

    def casadi_param(self, x, u, theta):
        """The constraint with symbolic (or numeric) step data theta (param_size, 1) -> (ng, 1)."""
        import casadi

        n, q = self.F.shape[1], self.F.shape[2]
        Ft = casadi.reshape(theta[:n * q], q, n)  # column-major: entry (j, k) is F[k, j]
        feats = casadi.mtimes(Ft, casadi.vertcat(x, u)) + theta[n * q:]
        return self.from_features(feats, casadi_ops())

    def torch(self, x, u, t):
        import torch

        key = (x.dtype, x.device)
        if key not in self._torch:
            self._torch[key] = (torch.tensor(self.F.copy(), dtype=x.dtype, device=x.device),
                                torch.tensor(self.f.copy(), dtype=x.dtype, device=x.device))
        F, f = self._torch[key]
        F, f, nx = F[t], f[t], self.nx
        q = (x.unsqueeze(-2) @ F[..., :nx, :]).squeeze(-2) + (u.to(x.dtype).unsqueeze(-2) @ F[..., nx:, :]).squeeze(-2) + f
        return self.from_features(q, torch_ops())
