"""Speed schedules of the lateral controllers' weights (shared by the MPC and LQR).

Both take the :class:`~pathtrackd.daemon.core.params.MpcParams` and the speed (m/s) and return the factor
on the configured weight at that speed.
"""

from __future__ import annotations

from .params import MpcParams


def wheel_angle_weight_scale(cfg: MpcParams, speed_mps: float) -> float:
    """Factor on q_wheel_angle: (V / V_q)^2 with V_q = ``q_wheel_angle_speed_mps`` (0 = 1).

    Autoware weighs the steering input with V^2: at low speed the controller may leave the
    feedforward angle freely, at high speed the wheel is damped."""
    v_q = cfg.q_wheel_angle_speed_mps
    return (speed_mps / v_q) ** 2 if v_q > 0 else 1.0


def r_scale(cfg: MpcParams, speed_mps: float) -> float:
    """Factor on R: max(1, (V / V_s)^2) with V_s = ``r_schedule_speed_mps`` (0 = 1).

    Raising R by s is lowering all of Q by 1/s: above V_s the loop's gains fall with V^2,
    as the error dynamics' own gains (V e_phi, V^2 kappa) rise with it."""
    v_s = cfg.r_schedule_speed_mps
    return max(1.0, (speed_mps / v_s) ** 2) if v_s > 0 else 1.0
