"""The geometric baseline: Stanley's front-axle law with curvature feedforward (Hoffmann et
al. 2007, "Autonomous automobile trajectory tracking for off-road driving"; Snider 2009 §2.3).

    delta = delta_ff - chi - atan(k e_f / (V + v_soft)) - k_r (r - r_path)

with chi = asin(de_d / V) the course error (the CG velocity's angle to the path: the heading
error plus the sideslip, so steady cornering's sideslip does not leave a lateral offset)

with e_f = e_d + (l_f + V t_p) sin(chi) the lateral error of the point ``preview_s`` = t_p
ahead of the front axle along the heading (m, vehicle left of the path positive: the delay
of the actuator, looked over), delta_ff = (L + K_us V^2) kappa
the steady cornering angle of the curvature t_p ahead, and the yaw-rate
damping k_r on r - V kappa (= de_phi). Sign convention: front-wheel angle left positive.
What a user would pick instead of the MPC: no model beyond the steady-state lever, no
prediction, no delay propagation. Rate- and angle-bounded like the MPC's decision.
"""

from __future__ import annotations

import math

import numpy as np

from .model import NX, ErrorModel, LateralParams
from .params import GeometricParams
from .types import Bounds, LateralResult


class StanleyController:
    """``solve`` returns this cycle's increment towards Stanley's wheel angle, within the bounds."""

    def __init__(self, cfg: GeometricParams, vehicle: LateralParams, period_s: float):
        self.cfg = cfg
        self.vehicle = vehicle
        self.period_s = period_s

    def target(self, xi0: np.ndarray, model: ErrorModel, curvature_ahead: float) -> float:
        """Stanley's front-wheel angle (rad) for the errors in ``xi0`` at the model's speed and mass."""
        c, v = self.cfg, model.speed_mps
        e_d, de_d, de_phi = float(xi0[0]), float(xi0[1]), float(xi0[3])
        course = math.asin(min(max(de_d / max(v, 0.1), -1.0), 1.0))      # the CG velocity's angle to the path
        e_front = e_d + (self.vehicle.lf_m + v * c.preview_s) * math.sin(course)
        lever = self.vehicle.steady_state_lever_m(model.mass_kg, v)
        return (lever * curvature_ahead - course - math.atan(c.gain * e_front / (v + c.softening_speed_mps))
                - c.yaw_rate_damping_s * de_phi)

    def solve(self, xi0: np.ndarray, model: ErrorModel, curvature: np.ndarray, bounds: Bounds,
              step_curvature: np.ndarray | None = None) -> LateralResult:
        """``curvature[0]``: the path's curvature where the preview looks (1/m); ``xi0``: the
        measured errors (the tracker does not propagate them for this controller)."""
        u_prev = float(xi0[NX])
        goal = min(max(self.target(xi0, model, float(curvature[0])), bounds.u_min), bounds.u_max)
        du = min(max(goal - u_prev, -bounds.du_max), bounds.du_max)
        return LateralResult(du, "solved", 0, True, "geometric")

    def reset(self) -> None:
        """Nothing to forget: the law is static."""
