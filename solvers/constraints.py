"""A base for constraints written once for numpy, CasADi and torch, with per-step data.

Subclasses give `expression(x, u, theta, xp)`: lists of scalar components of the state,
the input and the step's data vector ``theta = data[t]`` in, a list of ``ng`` constraint
values out, in array namespace `xp` (see `solvers.backend`). The base turns that into
the three forms of the `Constraint` contract, plus `casadi_param`, which evaluates on a
symbolic data vector so a gradient solver can build its NLP once and pass `data[t]` as a
parameter at every solve.
"""
from __future__ import annotations

import numpy as np

from .backend import casadi_ops, components, numpy_ops, torch_ops


class StepDataConstraint:
    """g(x_t, u_t, t) = expression(x_t, u_t, data[t]) <= 0.

    data: (H+1, p) the data every horizon step t = 0..H needs (obstacle poses, road
          anchors, ...); `param_size` is p.
    """

    ng: int = 0

    def __init__(self, data: np.ndarray):
        data = np.array(data, dtype=np.float64)
        if data.ndim != 2:
            raise ValueError(f"{type(self).__name__}.data: shape {data.shape}, expected (H+1, p)")
        data.setflags(write=False)
        self.data = data
        self._torch = {}

    @property
    def param_size(self) -> int:
        return self.data.shape[1]

    def expression(self, x, u, theta, xp) -> list:
        raise NotImplementedError

    def __call__(self, x, u, t):
        x, u = np.asarray(x), np.asarray(u)
        theta = components(self.data[t], numpy_ops)
        return numpy_ops.stack(self.expression(components(x, numpy_ops), components(u, numpy_ops), theta, numpy_ops))

    def casadi(self, x, u, t):
        import casadi

        return self.casadi_param(x, u, casadi.DM(self.data[int(t)]))

    def casadi_param(self, x, u, theta):
        """The constraint with symbolic (or numeric) step data theta (p, 1) -> (ng, 1)."""
        xp = casadi_ops()
        return xp.stack(self.expression(components(x, xp), components(u, xp), components(theta, xp), xp))

    def torch(self, x, u, t):
        import torch

        key = (x.dtype, x.device)
        if key not in self._torch:
            self._torch[key] = torch.tensor(self.data.copy(), dtype=x.dtype, device=x.device)
        xp = torch_ops()
        theta = components(self._torch[key][t], xp)
        return xp.stack(self.expression(components(x, xp), components(u, xp), theta, xp))
