"""Speed schedules of the lateral controllers' weights (shared by the MPC and LQR).

Both take the :class:`~pathtrackd.daemon.core.params.MpcParams` and the speed (m/s) and return the factor
on the configured weight at that speed.
"""

from __future__ import annotations

from .params import MpcParams


def wheel_angle_weight_scale(cfg: MpcParams, speed_mps: float) -> float:
    """Factor on q_wheel_angle: (max(V, V_min) / V_q)^2 with V_q = ``q_wheel_angle_speed_mps``
    (0 = 1) and V_min = ``q_wheel_angle_min_speed_mps``.

    Autoware weighs the steering input with V^2: at high speed the wheel is damped. Below
    V_min the weight stops falling: with V^2 all the way down, the 2 cm of a field INS's
    position noise swung the wheel +-0.36 rad at 5 m/s (rate rms 1.1 rad/s, against 0.35 at
    29 m/s); the error a given wheel angle corrects shrinks with V^2 there."""
    v_q = cfg.q_wheel_angle_speed_mps
    return (max(speed_mps, cfg.q_wheel_angle_min_speed_mps) / v_q) ** 2 if v_q > 0 else 1.0


def r_scale(cfg: MpcParams, speed_mps: float) -> float:
    """Factor on R: max(1, (V / V_s)^2) with V_s = ``r_schedule_speed_mps`` (0 = 1).

    Raising R by s is lowering all of Q by 1/s: above V_s the loop's gains fall with V^2,
    as the error dynamics' own gains (V e_phi, V^2 kappa) rise with it."""
    v_s = cfg.r_schedule_speed_mps
    return max(1.0, (speed_mps / v_s) ** 2) if v_s > 0 else 1.0
