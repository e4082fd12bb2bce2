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
- Powertrain: motor torque through the total ratio and efficiency to the front wheels,
  regeneration (negative torque) back through them (front drive: the CG sits 64 % over the front axle; with rear drive the traction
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
from typing import NamedTuple

G = 9.80665                  # standard gravity (m/s^2): the simulator's one value (the controller has its own)
PAYLOAD_GYRATION_M = 1.0


def _magic_formula(alpha: float, fz: float, fx: float, mu: float, kb: float, inv_fz0: float,
                   c: float, e: float) -> float:
    """Pacejka lateral force (N) of one tyre at slip angle ``alpha`` (rad), load ``fz`` and
    longitudinal force ``fx`` (N). The load-dependent stiffness C_a0 (F_z/F_z0)(1 - 0.25
    (F_z/F_z0 - 1)) over C D = C mu F_z gives B = kb (1.25 - 0.25 F_z/F_z0), kb = C_a0 / (F_z0 C mu);
    the friction ellipse scales D = mu F_z sqrt(1 - (F_x / (mu F_z))^2)."""
    if fz <= 0.0:
        return 0.0
    dmax = mu * fz
    u = fx / dmax
    ellipse = 1.0 - u * u
    if ellipse <= 0.0:
        return 0.0
    ba = kb * (1.25 - 0.25 * fz * inv_fz0) * alpha
    return dmax * math.sqrt(ellipse) * math.sin(c * math.atan(ba - e * (ba - math.atan(ba))))


class _BodyConstants(NamedTuple):
    """The plant's run constants for :meth:`VehiclePlant._rhs` (SI; inverses precomputed)."""

    inv_m: float
    inv_m_rot: float            # 1 / (m + rotating-inertia mass)
    inv_iz: float
    lf: float
    lr: float
    half_t: float               # half track
    fzf_static: float           # static load per front tyre (N)
    fzr_static: float
    dfz_long_per_ax: float      # load moved per tyre per m/s^2 of a_x
    ltr_ay: float               # LTR = ltr_ay a_y - ltr_roll_acc roll'' + ltr_roll roll
    ltr_roll_acc: float
    ltr_roll: float
    lim: float                  # longitudinal force cap per N of load (0.98 mu)
    mu: float
    c: float                    # magic-formula C and E
    e: float
    kb_f: float                 # see _magic_formula
    kb_r: float
    inv_fz0_f: float
    inv_fz0_r: float
    drag: float                 # 0.5 rho C_d A
    rolling: float              # rolling resistance force (N)
    grade_force: float
    ms_hs: float
    roll_spring: float          # m_s g h_s - k (net roll stiffness, N m/rad, negative)
    roll_damp: float
    inv_ix: float


@dataclass(frozen=True)
class ActuatorParams:
    dead_time_s: float = 0.06
    lag_s: float = 0.08
    max_rate_radps: float = 8.0     # at the steering wheel
    max_angle_rad: float = 8.0      # at the steering wheel


class SteeringActuator:
    """The steering actuator at the steering wheel, the same for every plant: the command
    through a pure dead time (whole control periods), then a first-order lag, then the rate
    and angle limits (:meth:`substep`, per integration substep)."""

    def __init__(self, act: ActuatorParams, period_s: float, angle_rad: float = 0.0):
        self.act = act
        self._dead = deque([angle_rad] * int(round(act.dead_time_s / period_s)))

    def target(self, sw_cmd: float, current_rad: float) -> float:
        """This period's command out of the dead time (a non-finite command holds the last one)."""
        if self._dead:
            self._dead.append(sw_cmd if math.isfinite(sw_cmd) else self._dead[-1])
            return self._dead.popleft()
        return sw_cmd if math.isfinite(sw_cmd) else current_rad

    def limits(self, h: float) -> tuple[float, float, float]:
        """(lag blend, largest move, angle bound) for substeps of ``h`` s."""
        a = self.act
        return (1.0 - math.exp(-h / a.lag_s) if a.lag_s > 0 else 1.0), a.max_rate_radps * h, a.max_angle_rad

    @staticmethod
    def substep(sw: float, target: float, blend: float, max_step: float, max_angle: float) -> float:
        """The angle after one substep: the lag towards ``target``, then the rate and angle limits."""
        move = (target - sw) * blend
        move = max_step if move > max_step else (-max_step if move < -max_step else move)
        new = sw + move
        return max_angle if new > max_angle else (-max_angle if new < -max_angle else new)


def drive_force(p: "PlantParams", motor_torque_nm: float) -> float:
    """Tractive force (N) of a motor torque (Nm), within the motor's range, through the driveline.
    Driving, the driveline loses power on its way to the wheels (F = T G eta / r); regenerating
    (T < 0) the power flows back and the wheels carry the motor's torque and the losses too
    (F = T G / (eta r))."""
    torque = max(-p.max_motor_torque_nm, min(p.max_motor_torque_nm, motor_torque_nm))
    if torque >= 0.0:
        return torque * p.drive_ratio * p.efficiency / p.wheel_radius_m
    return torque * p.drive_ratio / (p.efficiency * p.wheel_radius_m)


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


PLANT_SCALES = {
    # name: what the factor multiplies (the plant's truth; the controller keeps its config)
    "front_stiffness": "cornering stiffness of each front tyre",
    "rear_stiffness": "cornering stiffness of each rear tyre",
    "tyre_stiffness": "cornering stiffness of every tyre (on top of the front and rear factors)",
    "yaw_inertia": "yaw inertia of the unladen vehicle",
    "cg_position": "CG to front axle distance l_f (l_r = wheelbase - l_f)",
    "steering_ratio": "steering-wheel to road-wheel ratio",
    "dead_time": "actuator dead time",
    "lag": "actuator lag time constant",
    "rate": "actuator rate limit",
    "mass": "unladen mass (payload comes on top)",
    "rolling_resistance": "rolling resistance coefficient (the road load the config does not know)",
    "drag": "aerodynamic drag area C_d A",
}


def parse_plant_scale(text: str | None) -> dict[str, float]:
    """``NAME=FACTOR,...`` (names of :data:`PLANT_SCALES`) as a dict; raises ValueError naming the bad item."""
    out: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in (text or "").split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in PLANT_SCALES:
            raise ValueError(f"plant scale {item!r}: expected NAME=FACTOR with NAME one of {', '.join(PLANT_SCALES)}")
        try:
            factor = float(value)
        except ValueError:
            raise ValueError(f"plant scale {item!r}: {value!r} is not a number") from None
        if not (math.isfinite(factor) and 0.05 <= factor <= 20.0):
            raise ValueError(f"plant scale {item!r}: factor must lie within 0.05..20")
        out[name] = factor
    return out


def _sprung_cg_height(vehicle, mass_kg: float) -> float:
    """The plant's own H_s (m): linear in payload between the file's unladen and laden
    heights (extrapolated above the rated payload). Written here, not taken from the
    controller's limiter: the truth shares no code with the controller."""
    v = vehicle
    if v.payload_max_kg <= 0:
        return v.sprung_cg_height_unladen_m
    frac = max(mass_kg - v.mass_unladen_kg, 0.0) / v.payload_max_kg
    return v.sprung_cg_height_unladen_m + frac * (v.sprung_cg_height_laden_m - v.sprung_cg_height_unladen_m)


def plant_params(vehicle, load_kg: float, mu: float, actuator: ActuatorParams | None = None,
                 grade_rad: float = 0.0, drive_ratio: float = 9.5, max_motor_torque_nm: float = 900.0,
                 scale: dict[str, float] | None = None) -> PlantParams:
    """The plant for a :class:`pathtrackd.daemon.config.VehicleConfig` carrying ``load_kg`` on a road of ``mu``.

    ``scale`` multiplies named parameters (:data:`PLANT_SCALES`), so the truth can differ
    from the file the controller is configured with."""
    v = vehicle
    f = {name: 1.0 for name in PLANT_SCALES}
    for name, factor in (scale or {}).items():
        if name not in PLANT_SCALES:
            raise ValueError(f"unknown plant scale {name!r}")
        f[name] = float(factor)
    act = actuator or ActuatorParams()
    act = ActuatorParams(dead_time_s=act.dead_time_s * f["dead_time"], lag_s=act.lag_s * f["lag"],
                         max_rate_radps=act.max_rate_radps * f["rate"], max_angle_rad=act.max_angle_rad)
    m_unladen = v.mass_unladen_kg * f["mass"]
    m = m_unladen + load_kg
    m_s = m - v.unsprung_mass_kg
    h_s_big = _sprung_cg_height(v, v.mass_unladen_kg + load_kg)
    cg_h = (m_s * h_s_big + v.unsprung_mass_kg * v.wheel_radius_m) / m
    wheelbase = v.cg_to_front_axle_m + v.cg_to_rear_axle_m
    lf = min(v.cg_to_front_axle_m * f["cg_position"], 0.9 * wheelbase)
    # roll: 5 deg/g roll gradient unladen, damping ratio 0.4 (assumptions for a van)
    m_s0 = m_unladen - v.unsprung_mass_kg
    k_roll = m_s0 * v.roll_arm_m / (math.radians(5.0) / G) + m_s0 * G * v.roll_arm_m
    i_roll = m_s * (0.7 ** 2 + v.roll_arm_m ** 2)
    c_roll = 2 * 0.4 * math.sqrt(max(k_roll - m_s * G * v.roll_arm_m, 1.0) * i_roll)
    rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * drive_ratio ** 2) / v.wheel_radius_m ** 2
    return PlantParams(
        mass_kg=m, mass_unladen_kg=m_unladen, sprung_mass_kg=m_s,
        yaw_inertia_kgm2=v.yaw_inertia_kgm2 * f["yaw_inertia"] + load_kg * PAYLOAD_GYRATION_M ** 2,
        lf_m=lf, lr_m=wheelbase - lf, track_m=v.track_width_m,
        cg_height_m=cg_h, sprung_cg_height_m=h_s_big, roll_arm_m=v.roll_arm_m,
        roll_inertia_kgm2=i_roll, roll_stiffness_nmprad=k_roll, roll_damping_nmsprad=c_roll,
        ca_front_npr=v.cornering_stiffness_front_npr * f["front_stiffness"] * f["tyre_stiffness"],
        ca_rear_npr=v.cornering_stiffness_rear_npr * f["rear_stiffness"] * f["tyre_stiffness"],
        mu=mu, wheel_radius_m=v.wheel_radius_m, drive_ratio=drive_ratio, efficiency=v.driveline_efficiency,
        rot_mass_kg=rot, drag_area_m2=v.drag_coefficient * v.frontal_area_m2 * f["drag"],
        air_density=v.air_density_kgpm3, rolling_resistance=v.rolling_resistance * f["rolling_resistance"],
        grade_rad=grade_rad, steering_ratio=v.steering_ratio * f["steering_ratio"],
        max_motor_torque_nm=max_motor_torque_nm, actuator=act,
    )


def axle_stiffness(p: PlantParams) -> tuple[float, float]:
    """(front, rear) axle cornering stiffness (N/rad, two tyres each) at the static loads:
    the load-dependent stiffness C_a0 (F_z/F_z0)(1 - 0.25 (F_z/F_z0 - 1)) of
    :func:`_magic_formula`, F_z0 the unladen static load."""
    def axle(ca0: float, load_ratio: float) -> float:
        return 2.0 * ca0 * load_ratio * (1.0 - 0.25 * (load_ratio - 1.0))
    ratio = p.mass_kg / p.mass_unladen_kg            # payload at the unladen CG: both axles alike
    return axle(p.ca_front_npr, ratio), axle(p.ca_rear_npr, ratio)


def linear_understeer_gradient(p: PlantParams) -> float:
    """The plant's linear K_us (rad per m/s^2) at its static axle loads:
    K_us = m / L (l_r / C_af - l_f / C_ar) with :func:`axle_stiffness`."""
    caf, car = axle_stiffness(p)
    return p.mass_kg / (p.lf_m + p.lr_m) * (p.lr_m / caf - p.lf_m / car)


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
        self.actuator = SteeringActuator(params.actuator, period_s, self.s.sw_angle)
        p = params
        L = p.lf_m + p.lr_m
        m0 = p.mass_unladen_kg
        self._fz0_front = m0 * G * p.lr_m / L / 2.0
        self._fz0_rear = m0 * G * p.lf_m / L / 2.0
        self._k = self._constants()

    # -------------------------------------------------------------- body
    def _rhs(self, state, cd, sd, delta, half_drive, brake_force, ax_prev, ay_prev, roll_acc_prev):
        """Time derivatives of the body states (x, y, psi, v_x, v_y, r, roll, roll rate) and
        (a_x, a_y, ltr), for a road-wheel angle ``delta`` (rad; its cos and sin passed in),
        half the drive force (N), the brake force (N) and the previous substep's a_x, a_y
        and roll acceleration (load transfer). The constants are :class:`_BodyConstants`,
        unpacked in their field order; it runs 20 times per control period, so it is
        written out flat."""
        (inv_m, inv_m_rot, inv_iz, lf, lr, half_t, fzf_static, fzr_static, dfz_long_per_ax,
         ltr_ay, ltr_roll_acc, ltr_roll, lim, mu, c, e, kb_f, kb_r, inv_fz0_f, inv_fz0_r,
         drag, rolling, grade_force, ms_hs, roll_spring, roll_damp, inv_ix) = self._k
        _, _, psi, vx, vy, r, roll, roll_rate = state
        vxs = vx if vx > 0.5 else 0.5
        alpha_f = delta - math.atan2(vy + lf * r, vxs)
        alpha_r = -math.atan2(vy - lr * r, vxs)
        # loads: static + longitudinal transfer (from the last a_x) + lateral (roll model LTR)
        dfz_long = dfz_long_per_ax * ax_prev
        fzf = fzf_static - dfz_long
        fzr = fzr_static + dfz_long
        ltr = ltr_ay * ay_prev - ltr_roll_acc * roll_acc_prev + ltr_roll * roll
        ltr = -1.0 if ltr < -1.0 else (1.0 if ltr > 1.0 else ltr)
        # positive LTR (left turn) loads the right wheels
        fzfl, fzfr = fzf * (1.0 - ltr), fzf * (1.0 + ltr)
        fzrl, fzrr = fzr * (1.0 - ltr), fzr * (1.0 + ltr)
        # longitudinal forces: drive on the front, brake by load, each within 0.98 mu F_z
        if brake_force > 0.0 and vx > 0.05:
            b = brake_force / (fzfl + fzfr + fzrl + fzrr)
            fxfl, fxfr, fxrl, fxrr = half_drive - b * fzfl, half_drive - b * fzfr, -b * fzrl, -b * fzrr
            fxrl = fxrl if fxrl > -lim * fzrl else -lim * fzrl
            fxrr = fxrr if fxrr > -lim * fzrr else -lim * fzrr
        else:
            fxfl = fxfr = half_drive
            fxrl = fxrr = 0.0
        cap = lim * fzfl
        fxfl = cap if fxfl > cap else (-cap if fxfl < -cap else fxfl)
        cap = lim * fzfr
        fxfr = cap if fxfr > cap else (-cap if fxfr < -cap else fxfr)
        fy_f = (_magic_formula(alpha_f, fzfl, fxfl, mu, kb_f, inv_fz0_f, c, e)
                + _magic_formula(alpha_f, fzfr, fxfr, mu, kb_f, inv_fz0_f, c, e))
        fy_r = (_magic_formula(alpha_r, fzrl, fxrl, mu, kb_r, inv_fz0_r, c, e)
                + _magic_formula(alpha_r, fzrr, fxrr, mu, kb_r, inv_fz0_r, c, e))
        fx_f = fxfl + fxfr
        front_lat = fx_f * sd + fy_f * cd
        fx_body = fx_f * cd - fy_f * sd + fxrl + fxrr
        resist = drag * vx * (vx if vx > 0.0 else -vx) + (rolling if vx > 0.05 else 0.0) + grade_force
        mz = lf * front_lat - lr * fy_r + half_t * ((fxfr - fxfl) * cd + (fxrr - fxrl))
        vy_r = vy * r
        vx_r = vx * r
        dvx = (fx_body - resist) * inv_m_rot + vy_r
        dvy = (front_lat + fy_r) * inv_m - vx_r
        a_x = dvx - vy_r                                # body-frame acceleration of the CG
        a_y = dvy + vx_r
        droll_rate = (ms_hs * a_y + roll_spring * roll - roll_damp * roll_rate) * inv_ix
        cp, sp = math.cos(psi), math.sin(psi)
        return ((vx * cp - vy * sp, vx * sp + vy * cp, r, dvx, dvy, mz * inv_iz, roll_rate, droll_rate),
                a_x, a_y, ltr)

    def _constants(self) -> "_BodyConstants":
        """Everything :meth:`_rhs` needs that does not change during a run."""
        p = self.p
        m, L = p.mass_kg, p.lf_m + p.lr_m
        ms, hs = p.sprung_mass_kg, p.roll_arm_m
        ltr_scale = 2.0 * ms / (m * G * p.track_m)
        c = p.mf_c
        return _BodyConstants(
            inv_m=1.0 / m, inv_m_rot=1.0 / (m + p.rot_mass_kg), inv_iz=1.0 / p.yaw_inertia_kgm2,
            lf=p.lf_m, lr=p.lr_m, half_t=p.track_m / 2.0,
            fzf_static=m * G * p.lr_m / L / 2.0, fzr_static=m * G * p.lf_m / L / 2.0,
            dfz_long_per_ax=m * p.cg_height_m / L / 2.0,
            ltr_ay=ltr_scale * p.sprung_cg_height_m, ltr_roll_acc=ltr_scale * p.sprung_cg_height_m * hs,
            ltr_roll=ltr_scale * G * hs, lim=0.98 * p.mu, mu=p.mu, c=c, e=p.mf_e,
            kb_f=p.ca_front_npr / (self._fz0_front * c * p.mu), kb_r=p.ca_rear_npr / (self._fz0_rear * c * p.mu),
            inv_fz0_f=1.0 / self._fz0_front, inv_fz0_r=1.0 / self._fz0_rear,
            drag=0.5 * p.air_density * p.drag_area_m2, rolling=p.rolling_resistance * m * G * math.cos(p.grade_rad),
            grade_force=m * G * math.sin(p.grade_rad), ms_hs=ms * hs, roll_spring=ms * G * hs - p.roll_stiffness_nmprad,
            roll_damp=p.roll_damping_nmsprad, inv_ix=1.0 / p.roll_inertia_kgm2)

    # -------------------------------------------------------------- step
    def step(self, sw_cmd: float, motor_torque_nm: float, brake_force_n: float) -> None:
        """Advance one control period with a steering-wheel command (rad), motor torque (Nm)
        and service-brake force (N, >= 0). A non-finite command holds the last one."""
        p, s = self.p, self.s
        actuator = self.actuator
        target = actuator.target(sw_cmd, s.sw_angle)
        drive = drive_force(p, motor_torque_nm)
        brake = max(brake_force_n, 0.0)
        h = self.period_s / self.substeps
        half_h = 0.5 * h
        half_drive = 0.5 * drive
        blend, max_step, max_angle = actuator.limits(h)
        substep = actuator.substep
        inv_ratio = 1.0 / p.steering_ratio
        rhs = self._rhs
        y0 = (s.x, s.y, s.psi, s.vx, s.vy, s.r, s.roll, s.roll_rate)
        sw, sw_rate = s.sw_angle, s.sw_rate
        ax, ay, roll_acc, ltr = s.ax, s.ay, s.roll_acc, s.ltr
        for _ in range(self.substeps):
            # actuator: first-order lag towards the dead-timed target, then rate and angle limits
            new = substep(sw, target, blend, max_step, max_angle)
            sw_rate = (new - sw) / h
            sw = new
            delta = sw * inv_ratio
            cd, sd = math.cos(delta), math.sin(delta)
            k1, ax1, ay1, ltr1 = rhs(y0, cd, sd, delta, half_drive, brake, ax, ay, roll_acc)
            y1 = (y0[0] + h * k1[0], y0[1] + h * k1[1], y0[2] + h * k1[2], y0[3] + h * k1[3],
                  y0[4] + h * k1[4], y0[5] + h * k1[5], y0[6] + h * k1[6], y0[7] + h * k1[7])
            k2, ax2, ay2, ltr2 = rhs(y1, cd, sd, delta, half_drive, brake, ax, ay, roll_acc)
            vx = y0[3] + half_h * (k1[3] + k2[3])
            if vx < 0.0 or (brake > 0.0 and vx < 0.05):   # no reversing: the brake holds it
                vx = 0.0
            y0 = (y0[0] + half_h * (k1[0] + k2[0]), y0[1] + half_h * (k1[1] + k2[1]),
                  y0[2] + half_h * (k1[2] + k2[2]), vx, y0[4] + half_h * (k1[4] + k2[4]),
                  y0[5] + half_h * (k1[5] + k2[5]), y0[6] + half_h * (k1[6] + k2[6]),
                  y0[7] + half_h * (k1[7] + k2[7]))
            ax, ay, ltr = 0.5 * (ax1 + ax2), 0.5 * (ay1 + ay2), 0.5 * (ltr1 + ltr2)
            roll_acc = 0.5 * (k1[7] + k2[7])
        (s.x, s.y, s.psi, s.vx, s.vy, s.r, s.roll, s.roll_rate) = y0
        s.sw_angle, s.sw_rate = sw, sw_rate
        s.ax, s.ay, s.roll_acc, s.ltr = ax, ay, roll_acc, ltr
