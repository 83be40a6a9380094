"""The linear-quadratic problem along a trajectory, solved as one banded KKT system.

A Gauss-Newton step of an NMPC objective 1/2 ||e(U)||^2 + 1/2 sum_t u_t' Q u_t over a
horizon, with the dynamics and the residuals linearised about a trajectory, is the
minimiser of

    1/2 sum_t [dx_t; du_t]' HtH_t [dx_t; du_t] + g_t' [dx_t; du_t] + 1/2 (u_t + du_t)' Q (u_t + du_t)
    s.t. dx_{t+1} = A_t dx_t + B_t du_t,  dx_0 = 0,

the problem the Kalman smoother of the linearised system solves (Bell, SIAM J. Control
Optim. 1994: the iterated Kalman smoother is Gauss-Newton). `solve` writes its KKT
conditions as one banded system for LAPACK's banded LU, with chosen control components
held at zero (an active set), and `gradient` gives the objective's gradient in the
controls by the adjoint recursion.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy.linalg import lapack

_GBSV = lapack.get_lapack_funcs("gbsv", dtype=np.float64)


@functools.lru_cache(maxsize=32)
def pattern(H: int, nx: int, nu: int):
    """The banded KKT matrix of `solve` in LAPACK's gbsv storage: (a template holding
    its constant entries (the I of every dx_{t+1} in its constraint), the flat positions of
    the other entries in the order of `solve`'s values, its half-bandwidth, the rows of
    du_0..du_H and of dx_1..dx_H, and its size)."""
    block = nu + 2 * nx  # (du_t, lambda_{t+1}, dx_{t+1}) for t < H, then du_H
    iu = block * np.arange(H + 1)  # du_t
    il = iu[:H] + nu  # lambda_{t+1}
    ix = np.concatenate([[-1], il + nx])  # dx_t, t >= 1 (dx_0 = 0 is not a variable)
    size = block * H + nu

    def at(r0, c0, a, b):
        rows = np.asarray(r0)[:, None, None] + np.arange(a)[None, :, None]
        cols = np.asarray(c0)[:, None, None] + np.arange(b)[None, None, :]
        rows, cols = np.broadcast_arrays(rows, cols)
        return rows.ravel(), cols.ravel()

    variable = [at(iu, iu, nu, nu), at(ix[1:], ix[1:], nx, nx), at(iu[1:], ix[1:], nu, nx),  # Hessian blocks
                at(ix[1:], iu[1:], nx, nu),
                at(il, iu[:H], nx, nu), at(iu[:H], il, nu, nx),  # -B_t and its transpose
                at(il[1:], ix[1:H], nx, nx), at(ix[1:H], il[1:], nx, nx)]  # -A_t (t >= 1) and its transpose
    i = np.arange(nx)
    l_rows, x_rows = (il[:, None] + i).ravel(), (ix[1:, None] + i).ravel()  # the I of lambda_{t+1} x dx_{t+1}
    rows = np.concatenate([r for r, _ in variable])
    cols = np.concatenate([c for _, c in variable])
    band = int(np.abs(np.concatenate([rows - cols, l_rows - x_rows])).max())
    # gbsv's storage: A[i, j] in ab[2 band + i - j, j], the first `band` rows for the LU's fill-in
    template = np.zeros((3 * band + 1, size))
    template[2 * band + l_rows - x_rows, x_rows] = 1.0
    template[2 * band + x_rows - l_rows, l_rows] = 1.0
    flat = (2 * band + rows - cols) * size + cols
    arrays = (template, flat, (iu[:, None] + np.arange(nu)).ravel(), x_rows)
    for array in arrays:
        array.setflags(write=False)  # cached: shared by every call
    template, flat, u_rows, x_rows = arrays
    return template, flat, band, u_rows, x_rows, size


def solve(AB: np.ndarray, HtH: np.ndarray, g: np.ndarray, U: np.ndarray, Q: np.ndarray,
          fixed: np.ndarray | None = None) -> np.ndarray:
    """du (H+1, nu) minimising 1/2 sum_t [dx_t; du_t]' HtH_t [dx_t; du_t] + g_t' [dx_t; du_t]
    + 1/2 (u_t + du_t)' Q (u_t + du_t) subject to dx_{t+1} = A_t dx_t + B_t du_t, dx_0 = 0.

    AB: (H, nx+nu, nx) the stacked [A_t B_t]'; HtH: (H+1, nx+nu, nx+nu); g: (H+1, nx+nu).
    The KKT conditions, ordered (du_0, lambda_1, dx_1, du_1, ...), form a banded system of
    half-bandwidth 2 nx + nu - 1, solved by LAPACK's banded LU (gbsv, partial pivoting) in
    O(H (nx+nu)^3): the work of a Riccati recursion without its Python loop. It is
    non-singular because Q is positive definite and every dx_{t+1} appears in its own
    constraint with coefficient I.

    fixed: (H+1, nu) bool, control components held at du = 0 (their rows of the KKT system
    replaced by the identity's: the step of the problem restricted to the other components,
    as in a projected Newton method's active set; Bertsekas, SIAM J. Control Optim. 1982)."""
    H, nu, nx = AB.shape[0], U.shape[1], AB.shape[2]
    template, flat, band, u_rows, x_rows, size = pattern(H, nx, nu)
    A, B = AB[:, :nx, :].transpose(0, 2, 1), AB[:, nx:, :].transpose(0, 2, 1)  # (H, nx, nx), (H, nx, nu)
    values = np.concatenate([(HtH[:, nx:, nx:] + Q).ravel(), HtH[1:, :nx, :nx].ravel(), HtH[1:, nx:, :nx].ravel(),
                             HtH[1:, :nx, nx:].ravel(), (-B).ravel(), (-AB[:, nx:, :]).ravel(),
                             (-A[1:]).ravel(), (-AB[1:, :nx, :]).ravel()])
    ab = template.copy()
    ab.reshape(-1)[flat] = values
    rhs = np.zeros(size)
    rhs[u_rows] = -(g[:, nx:] + U @ Q.T).ravel()
    rhs[x_rows] = -g[1:, :nx].ravel()
    if fixed is not None and fixed.any():
        _hold(ab, rhs, u_rows[fixed.ravel()], band, size)
    _, _, solution, info = _GBSV(band, band, ab, rhs, overwrite_ab=True, overwrite_b=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"lq: the Gauss-Newton step's KKT system is singular (gbsv info {info})")
    return solution[u_rows].reshape(H + 1, nu)


def _hold(ab: np.ndarray, rhs: np.ndarray, rows: np.ndarray, band: int, size: int) -> None:
    """Replace the KKT rows `rows` (in gbsv storage `ab`) by the identity's, with rhs 0: those
    unknowns become 0, and the other equations' terms in them vanish with them."""
    offsets = np.arange(-band, band + 1)
    cols = rows[:, None] + offsets  # A[r, c] sits at ab[2 band + r - c, c]
    inside = (cols >= 0) & (cols < size)
    r, c = np.broadcast_to(rows[:, None], cols.shape)[inside], cols[inside]
    ab[2 * band + r - c, c] = 0.0
    ab[2 * band, rows] = 1.0
    rhs[rows] = 0.0


def gradient(AB: np.ndarray, g: np.ndarray, U: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(H+1, nu): the gradient in du of `solve`'s objective at du = 0, i.e. of the nonlinear
    objective in the controls when g_t = [Hx_t' e_t; Hu_t' e_t] and AB the Jacobians at the
    trajectory. Adjoint recursion: lambda_H = g_x,H, lambda_t = g_x,t + A_t' lambda_{t+1},
    grad_t = g_u,t + Q u_t + B_t' lambda_{t+1} (dx_0 = 0, so g_x,0 does not enter)."""
    H, nx = AB.shape[0], AB.shape[2]
    grad = g[:, nx:] + U @ Q.T
    lam = g[H, :nx].copy()
    for t in range(H - 1, -1, -1):
        step = AB[t] @ lam  # [A_t' lambda_{t+1}; B_t' lambda_{t+1}]
        grad[t] += step[nx:]
        lam = g[t, :nx] + step[:nx]
    return grad
