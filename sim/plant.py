"""Nonlinear vehicle plant for closed-loop simulation (pure Python/numpy, deterministic).

Body axes ISO 8855 (x forward, y left, z up), map frame ENU. States: position X, Y,
yaw psi, body velocities v_x, v_y, yaw rate r, roll angle beta (right side down
positive) and roll rate, road-wheel angle of the steering actuator.

- Tyres: Pacejka magic formula per wheel, F_y = D sin(C atan(B a - E (B a - atan(B a)))),
  D = mu F_z scaled by the friction ellipse for the wheel's longitudinal force
  (combined slip), B from the wheel's cornering stiffness, which grows degressively
  with load: C_a(F_z) = C_a0 (F_z/F_z0) (1 - 0.25 (F_z/F_z0 - 1)), F_z0 the unladen
  static load. Both wheels of an axle share the axle's slip angle (single track) but
  carry their own loads (longitudinal and lateral load transfer).
- Roll: one degree of freedom, I_x beta'' = m_s h_s a_y + m_s g h_s beta - k beta - c beta';
  the load-transfer ratio is the paper's LTR of that roll state (so it is known exactly).
- Payload: added at the unladen CG's longitudinal position (l_f, l_r unchanged, the
  paper varies only the load), raising the sprung CG height (linear up to the rated
  payload) and the yaw inertia (payload radius of gyration 1.0 m).
- Powertrain: motor torque through the total ratio and efficiency to the front wheels
  (front drive: the CG sits 64 % over the front axle; with rear drive the traction
  limit at 3 m/s^2 takes the rear tyres' lateral force away), rotating inertia as an added longitudinal mass, drag, rolling
  resistance, road grade; service brake force on all wheels by load.
- Steering actuator: command at the steering wheel -> pure dead time (whole control
  periods) -> first-order lag -> rate and angle limits; road wheel = wheel / i_s.

Integration: Heun (RK2) with ``substeps`` per control period (default 10, 1 ms) for
the body; load transfer and the actuator lag use the previous substep's values, so the
scheme is first order overall: halving the 1 ms step moves a 4 s manoeuvre's state by
1.6e-4 (m, rad), halving again by half that (tests/test_sim.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

G = 9.80665
PAYLOAD_GYRATION_M = 1.0


@dataclass(frozen=True)
class ActuatorParams:
    dead_time_s: float = 0.06
    lag_s: float = 0.08
    max_rate_radps: float = 8.0     # at the steering wheel
    max_angle_rad: float = 8.0      # at the steering wheel


@dataclass(frozen=True)
class PlantParams:
    """True vehicle of one run (SI). Built from a VehicleConfig by :func:`plant_params`."""

    mass_kg: float
    mass_unladen_kg: float
    sprung_mass_kg: float
    yaw_inertia_kgm2: float
    lf_m: float
    lr_m: float
    track_m: float
    cg_height_m: float              # total CG height (for longitudinal transfer)
    sprung_cg_height_m: float       # H_s
    roll_arm_m: float               # h_s
    roll_inertia_kgm2: float
    roll_stiffness_nmprad: float
    roll_damping_nmsprad: float
    ca_front_npr: float             # per tyre, at the unladen static load
    ca_rear_npr: float
    mu: float
    wheel_radius_m: float
    drive_ratio: float
    efficiency: float
    rot_mass_kg: float
    drag_area_m2: float             # C_d A
    air_density: float
    rolling_resistance: float
    grade_rad: float
    steering_ratio: float
    max_motor_torque_nm: float
    actuator: ActuatorParams
    mf_c: float = 1.3
    mf_e: float = -0.5


def plant_params(vehicle, load_kg: float, mu: float, actuator: ActuatorParams | None = None,
                 grade_rad: float = 0.0, drive_ratio: float = 9.5, max_motor_torque_nm: float = 900.0) -> PlantParams:
    """The plant for a :class:`daemon.config.VehicleConfig` carrying ``load_kg`` on a road of ``mu``."""
    v = vehicle
    from daemon.core.limiter import sprung_cg_height

    m = v.mass_unladen_kg + load_kg
    m_s = m - v.unsprung_mass_kg
    h_s_big = sprung_cg_height(v, m)
    cg_h = (m_s * h_s_big + v.unsprung_mass_kg * v.wheel_radius_m) / m
    # roll: 5 deg/g roll gradient unladen, damping ratio 0.4 (assumptions for a van)
    m_s0 = v.mass_unladen_kg - v.unsprung_mass_kg
    k_roll = m_s0 * v.roll_arm_m / (math.radians(5.0) / G) + m_s0 * G * v.roll_arm_m
    i_roll = m_s * (0.7 ** 2 + v.roll_arm_m ** 2)
    c_roll = 2 * 0.4 * math.sqrt(max(k_roll - m_s * G * v.roll_arm_m, 1.0) * i_roll)
    rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * drive_ratio ** 2) / v.wheel_radius_m ** 2
    return PlantParams(
        mass_kg=m, mass_unladen_kg=v.mass_unladen_kg, sprung_mass_kg=m_s,
        yaw_inertia_kgm2=v.yaw_inertia_kgm2 + load_kg * PAYLOAD_GYRATION_M ** 2,
        lf_m=v.cg_to_front_axle_m, lr_m=v.cg_to_rear_axle_m, track_m=v.track_width_m,
        cg_height_m=cg_h, sprung_cg_height_m=h_s_big, roll_arm_m=v.roll_arm_m,
        roll_inertia_kgm2=i_roll, roll_stiffness_nmprad=k_roll, roll_damping_nmsprad=c_roll,
        ca_front_npr=v.cornering_stiffness_front_npr, ca_rear_npr=v.cornering_stiffness_rear_npr,
        mu=mu, wheel_radius_m=v.wheel_radius_m, drive_ratio=drive_ratio, efficiency=v.driveline_efficiency,
        rot_mass_kg=rot, drag_area_m2=v.drag_coefficient * v.frontal_area_m2, air_density=v.air_density_kgpm3,
        rolling_resistance=v.rolling_resistance, grade_rad=grade_rad, steering_ratio=v.steering_ratio,
        max_motor_torque_nm=max_motor_torque_nm, actuator=actuator or ActuatorParams(),
    )


@dataclass
class PlantState:
    x: float = 0.0
    y: float = 0.0
    psi: float = 0.0
    vx: float = 1.0
    vy: float = 0.0
    r: float = 0.0
    roll: float = 0.0
    roll_rate: float = 0.0
    sw_angle: float = 0.0          # actuator output at the steering wheel (rad)
    sw_rate: float = 0.0
    ax: float = 0.0                # last body-frame accelerations (for the sensors)
    ay: float = 0.0
    roll_acc: float = 0.0
    ltr: float = 0.0


class VehiclePlant:
    """Advance with :meth:`step` once per control period."""

    def __init__(self, params: PlantParams, period_s: float = 0.01, substeps: int = 10,
                 state: PlantState | None = None):
        self.p = params
        self.period_s = period_s
        self.substeps = substeps
        self.s = state or PlantState()
        n_dead = int(round(params.actuator.dead_time_s / period_s))
        self._dead = deque([self.s.sw_angle] * n_dead)
        p = params
        L = p.lf_m + p.lr_m
        m0 = p.mass_unladen_kg
        self._fz0_front = m0 * G * p.lr_m / L / 2.0
        self._fz0_rear = m0 * G * p.lf_m / L / 2.0

    # -------------------------------------------------------------- tyres
    def _fy(self, alpha: float, fz: float, fx: float, fz0: float, ca0: float) -> float:
        p = self.p
        if fz <= 0.0:
            return 0.0
        ratio = fz / fz0
        ca = ca0 * ratio * (1.0 - 0.25 * (ratio - 1.0))
        dmax = p.mu * fz
        ellipse = max(0.0, 1.0 - (fx / dmax) ** 2) if dmax > 0 else 0.0
        d = dmax * math.sqrt(ellipse)
        b = ca / (p.mf_c * dmax)
        ba = b * alpha
        return d * math.sin(p.mf_c * math.atan(ba - p.mf_e * (ba - math.atan(ba))))

    def _derivs(self, x, y, psi, vx, vy, r, roll, roll_rate, delta, drive_force, brake_force):
        """Time derivatives of the body states; also returns (a_x, a_y, ltr)."""
        p = self.p
        m, L = p.mass_kg, p.lf_m + p.lr_m
        vxs = max(vx, 0.5)
        alpha_f = delta - math.atan2(vy + p.lf_m * r, vxs)
        alpha_r = -math.atan2(vy - p.lr_m * r, vxs)
        # loads: static + longitudinal transfer (from the last a_x) + lateral (roll model LTR)
        ax_prev, ay_prev = self.s.ax, self.s.ay
        dfz_long = m * ax_prev * p.cg_height_m / L / 2.0
        fzf = m * G * p.lr_m / L / 2.0 - dfz_long
        fzr = m * G * p.lf_m / L / 2.0 + dfz_long
        ltr = (2.0 * p.sprung_mass_kg / (m * G * p.track_m)
               * (p.sprung_cg_height_m * (ay_prev - p.roll_arm_m * self.s.roll_acc) + G * p.roll_arm_m * roll))
        ltr = max(-1.0, min(1.0, ltr))
        # positive LTR (left turn) loads the right wheels
        fzfl, fzfr = fzf * (1.0 - ltr), fzf * (1.0 + ltr)
        fzrl, fzrr = fzr * (1.0 - ltr), fzr * (1.0 + ltr)
        # longitudinal forces: drive on the front, brake by load, each within 0.98 mu F_z
        fz_total = fzfl + fzfr + fzrl + fzrr
        b = brake_force / fz_total if vx > 0.05 else 0.0
        lim = 0.98 * p.mu
        fxfl = max(-lim * fzfl, min(lim * fzfl, 0.5 * drive_force - b * fzfl))
        fxfr = max(-lim * fzfr, min(lim * fzfr, 0.5 * drive_force - b * fzfr))
        fxrl = max(-lim * fzrl, -b * fzrl)
        fxrr = max(-lim * fzrr, -b * fzrr)
        fyfl = self._fy(alpha_f, fzfl, fxfl, self._fz0_front, p.ca_front_npr)
        fyfr = self._fy(alpha_f, fzfr, fxfr, self._fz0_front, p.ca_front_npr)
        fyrl = self._fy(alpha_r, fzrl, fxrl, self._fz0_rear, p.ca_rear_npr)
        fyrr = self._fy(alpha_r, fzrr, fxrr, self._fz0_rear, p.ca_rear_npr)
        cd, sd = math.cos(delta), math.sin(delta)
        fx_f, fy_f = fxfl + fxfr, fyfl + fyfr
        fx_r, fy_r = fxrl + fxrr, fyrl + fyrr
        fx_body = fx_f * cd - fy_f * sd + fx_r
        fy_body = fx_f * sd + fy_f * cd + fy_r
        resist = (0.5 * p.air_density * p.drag_area_m2 * vx * abs(vx)
                  + (p.rolling_resistance * m * G * math.cos(p.grade_rad) if vx > 0.05 else 0.0)
                  + m * G * math.sin(p.grade_rad))
        half_t = p.track_m / 2.0
        mz = (p.lf_m * (fx_f * sd + fy_f * cd) - p.lr_m * fy_r
              + half_t * ((fxfr - fxfl) * cd + (fxrr - fxrl)))
        dvx = (fx_body - resist) / (m + p.rot_mass_kg) + vy * r
        dvy = fy_body / m - vx * r
        dr = mz / p.yaw_inertia_kgm2
        a_x = dvx - vy * r                              # body-frame acceleration of the CG
        a_y = dvy + vx * r
        ms, hs = p.sprung_mass_kg, p.roll_arm_m
        droll_rate = (ms * hs * a_y + ms * G * hs * roll - p.roll_stiffness_nmprad * roll
                      - p.roll_damping_nmsprad * roll_rate) / p.roll_inertia_kgm2
        cp, sp = math.cos(psi), math.sin(psi)
        return ((vx * cp - vy * sp, vx * sp + vy * cp, r, dvx, dvy, dr, roll_rate, droll_rate), a_x, a_y, ltr)


    # -------------------------------------------------------------- actuator
    def _actuate(self, sw_cmd: float, h: float, target: float) -> None:
        a = self.p.actuator
        s = self.s
        if a.lag_s > 0:
            desired = s.sw_angle + (target - s.sw_angle) * (1.0 - math.exp(-h / a.lag_s))
        else:
            desired = target
        step = max(-a.max_rate_radps * h, min(a.max_rate_radps * h, desired - s.sw_angle))
        new = max(-a.max_angle_rad, min(a.max_angle_rad, s.sw_angle + step))
        s.sw_rate = (new - s.sw_angle) / h
        s.sw_angle = new

    # -------------------------------------------------------------- step
    def step(self, sw_cmd: float, motor_torque_nm: float, brake_force_n: float) -> None:
        """Advance one control period with a steering-wheel command (rad), motor torque (Nm)
        and service-brake force (N, >= 0). A non-finite command holds the last one."""
        p, s = self.p, self.s
        if self._dead:
            self._dead.append(sw_cmd if math.isfinite(sw_cmd) else self._dead[-1])
            target = self._dead.popleft()
        else:
            target = sw_cmd if math.isfinite(sw_cmd) else s.sw_angle
        torque = max(-p.max_motor_torque_nm, min(p.max_motor_torque_nm, motor_torque_nm))
        drive = torque * p.drive_ratio * p.efficiency / p.wheel_radius_m
        brake = max(brake_force_n, 0.0)
        h = self.period_s / self.substeps
        for _ in range(self.substeps):
            self._actuate(sw_cmd, h, target)
            delta = s.sw_angle / p.steering_ratio
            y0 = (s.x, s.y, s.psi, s.vx, s.vy, s.r, s.roll, s.roll_rate)
            k1, ax, ay, ltr = self._derivs(*y0, delta, drive, brake)
            y1 = tuple(a + h * b for a, b in zip(y0, k1))
            k2, ax2, ay2, ltr2 = self._derivs(*y1, delta, drive, brake)
            (s.x, s.y, s.psi, s.vx, s.vy, s.r, s.roll, s.roll_rate) = (
                a + 0.5 * h * (b + c) for a, b, c in zip(y0, k1, k2))
            if s.vx < 0.0 or (brake > 0.0 and s.vx < 0.05):   # no reversing: the brake holds it
                s.vx = 0.0
            s.ax, s.ay, s.ltr = 0.5 * (ax + ax2), 0.5 * (ay + ay2), 0.5 * (ltr + ltr2)
            s.roll_acc = 0.5 * (k1[7] + k2[7])
