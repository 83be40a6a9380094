"""The kinematic single-track (bicycle) model: the plant, and the data the NN model learns."""
from __future__ import annotations

from dataclasses import dataclass

from solvers.backend import casadi_ops, components, numpy_ops, torch_ops


@dataclass(frozen=True)
class BicycleModel:
    """Kinematic bicycle model referenced at the centre of gravity (Rajamani, *Vehicle
    Dynamics and Control*, 2nd ed., sec. 2.2), integrated by RK4 over `substeps` per step.

        beta = atan(lr / (lf + lr) * tan(delta))        slip angle at the CG
        px'  = v cos(psi + beta),  py' = v sin(psi + beta)
        psi' = v / lr * sin(beta), v'  = a

    x = [px (m), py (m), psi (rad), v (m/s)], u = [a (m/s^2), delta (rad)].

    lf, lr:   distances from the CG to the front and rear axles (m).
    dt:       sampling period (s).
    substeps: RK4 steps per sampling period.
    """

    lf: float = 1.35
    lr: float = 1.35
    dt: float = 0.1
    substeps: int = 4
    nx: int = 4
    nu: int = 2

    def derivative(self, x, u, xp=numpy_ops):
        """Continuous-time f(x, u) in namespace `xp` (see `solvers.backend`)."""
        _, _, psi, v = components(x, xp)
        a, delta = components(u, xp)
        beta = xp.arctan(self.lr / (self.lf + self.lr) * xp.tan(delta))
        return xp.stack([v * xp.cos(psi + beta), v * xp.sin(psi + beta), v / self.lr * xp.sin(beta), a])

    def _rk4(self, x, u, xp):
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = self.derivative(x, u, xp)
            k2 = self.derivative(x + h / 2 * k1, u, xp)
            k3 = self.derivative(x + h / 2 * k2, u, xp)
            k4 = self.derivative(x + h * k3, u, xp)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def step(self, x, u):
        """Batched numpy step: (..., 4), (..., 2) -> (..., 4)."""
        return self._rk4(x, u, numpy_ops)

    def casadi_step(self, x, u):
        return self._rk4(x, u, casadi_ops())

    def torch_step(self, x, u):
        return self._rk4(x, u, torch_ops())
