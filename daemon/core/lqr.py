"""LQR baseline (the paper's comparison controller) on the same incremental error model.

Infinite-horizon discrete LQR on xi = [e_d, de_d, e_phi, de_phi, u(k-1)] with input du,
with the MPC's weights Q, R and their speed schedules (daemon/core/weights.py): du = -K xi, no curvature preview, no constraints inside
(the increment and angle are clipped afterwards). The gain depends on speed; it is
computed by the structured doubling algorithm and cached on a 0.1 m/s speed grid.
"""

from __future__ import annotations

import numpy as np

from .model import ErrorModel, LateralParams
from .params import MpcParams
from .types import Bounds, LateralResult
from .weights import r_scale, wheel_angle_weight_scale

SPEED_GRID_MPS = 0.1


def solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, tol: float = 1e-12,
               max_iter: int = 100) -> np.ndarray:
    """Stabilising solution X of X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q (doubling algorithm)."""
    n = a.shape[0]
    ak = a.copy()
    gk = b @ np.linalg.solve(r, b.T)
    hk = q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        w = eye + gk @ hk
        w_ak = np.linalg.solve(w, ak)           # (I + G H)^-1 A
        w_gk = np.linalg.solve(w, gk)           # (I + G H)^-1 G
        h_next = hk + ak.T @ hk @ w_ak
        gk = gk + ak @ w_gk @ ak.T
        ak = ak @ w_ak
        if np.linalg.norm(h_next - hk, 1) <= tol * max(1.0, np.linalg.norm(h_next, 1)):
            return 0.5 * (h_next + h_next.T)
        hk = h_next
    raise ArithmeticError("Riccati doubling did not converge")


def lqr_gain(a, b, q, r) -> np.ndarray:
    """K of du = -K xi for the discrete system (a, b) and weights (q, r)."""
    b = b.reshape(a.shape[0], -1)
    r = np.atleast_2d(r)
    x = solve_dare(a, b, q, r)
    return np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)


class LqrController:
    """du = -K(V) xi, K from the augmented model at the nominal mass."""

    def __init__(self, params: LateralParams, mpc_cfg: MpcParams, period_s: float):
        self.cfg = mpc_cfg
        self._model = ErrorModel(params, period_s)
        self.q = np.diag([mpc_cfg.q_lateral_error, mpc_cfg.q_lateral_error_rate, mpc_cfg.q_heading_error,
                          mpc_cfg.q_heading_error_rate, mpc_cfg.q_wheel_angle])
        self.r = np.array([[mpc_cfg.r_wheel_angle_increment]])
        self._cache: dict[tuple[int, float], np.ndarray] = {}

    def gain(self, mass_kg: float, speed_mps: float) -> np.ndarray:
        """LQR gain (1 x 5) at exactly this mass and speed (the MPC's speed schedules of the weights apply)."""
        m = self._model.build(mass_kg, speed_mps)
        q = self.q.copy()
        q[-1, -1] *= wheel_angle_weight_scale(self.cfg, speed_mps)
        return lqr_gain(m.ak, m.bk, q, self.r * r_scale(self.cfg, speed_mps))

    def solve(self, xi0: np.ndarray, model: ErrorModel, curvature: np.ndarray, bounds: Bounds,
              step_curvature: np.ndarray | None = None) -> LateralResult:
        """du = -K xi0 at the model's mass and speed (gridded); the curvatures are not used."""
        key = (max(1, int(round(model.speed_mps / SPEED_GRID_MPS))), model.mass_kg)
        k = self._cache.get(key)
        if k is None:
            k = self.gain(model.mass_kg, key[0] * SPEED_GRID_MPS)
            self._cache[key] = k
        du = float(-(k @ xi0)[0])
        du = min(max(du, -bounds.du_max), bounds.du_max)
        u_prev = float(xi0[-1])
        # same relaxation as the MPC: outside the angle bounds, head back at the rate limit
        lo = min(bounds.u_min, u_prev + bounds.du_max)
        hi = max(bounds.u_max, u_prev - bounds.du_max)
        u = min(max(u_prev + du, lo), hi)
        return LateralResult(u - u_prev, "lqr", 0, bool(np.isfinite(u)))

    def reset(self) -> None:
        """Nothing to reset: the gain holds no per-cycle state."""
