"""A second, independent plant: the multi-body model of the CommonRoad vehicle models.

``vehiclemodels.vehicle_dynamics_mb.vehicle_dynamics_mb`` (Althoff and Würsching,
"CommonRoad: Vehicle Models", 2020; PyPI ``commonroad-vehicle-models``, the ``[sim]``
extra) is called unmodified: 29 states (sprung mass in roll, pitch and heave, two
unsprung axles with their own roll, lateral and vertical motion, four wheel spins),
Pacejka tyres (the ADAMS handbook set) with combined slip and camber. Nothing of it is
shared with our own plant (``plant.py``) or with the controller.

What is ours, around it (:func:`mb_parameters` maps the vehicle file onto its parameters):

- the steering actuator (dead time, first-order lag, rate and range; the same model as
  ``plant.py``'s, at the steering wheel), whose road-wheel angle the model follows
  through its steering-velocity input;
- the powertrain: the driver's motor torque and brake force become the model's
  acceleration input, the road load (drag, rolling resistance, grade) subtracted from
  it (the model has none); drive on the axle ``drive_axle`` names (the model's T_se);
- integration: classic RK4 with substeps short enough for the stiffest mode, the wheel
  spin (R_w^2 K_x / (I_w u) grows as the speed falls): 1 ms at speed, shorter below.

Assumptions of the mapping (the vehicle file does not give them), each scaled from
the model's VW Vanagon set (its parameter set 3, the van of the three): suspension
rates and dampers keep the Vanagon's ride frequencies and damping at our sprung loads,
roll and pitch inertias its radii of gyration, the tyre's vertical rate its static
deflection, the unsprung roll inertias its radius of gyration; the anti-roll torsion
stiffness (K_ts) scales with the sprung mass; the tyres' lateral slip stiffness p_ky1 is
the file's total cornering stiffness per total static load (so each tyre's stiffness
follows its load: the model steers about neutrally at small lateral acceleration, where
the file's equal per-tyre values understeer); friction p_dy1 = mu, p_dx1 in the set's
ratio to it; no ply steer or conicity (p_hy1 = p_vy1 = 0: the package multiplies them by
sign(camber), a limit cycle on the straight, see :func:`mb_parameters`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

from .plant import G, ActuatorParams, PlantParams, PlantState, SteeringActuator, drive_force, plant_params

MB_SCALES = ("tyre_stiffness", "yaw_inertia", "steering_ratio", "dead_time", "lag", "rate", "mass",
             "front_stiffness", "rear_stiffness", "rolling_resistance", "drag")
_MAX_SUBSTEP_S = 1e-3


def _vehiclemodels():
    try:
        from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
        from vehiclemodels.vehicle_parameters import setup_vehicle_parameters
    except ImportError as exc:                  # the [sim] extra
        raise ImportError("the multi-body plant needs commonroad-vehicle-models (pip install 'pathtrackd[sim]')") from exc
    return vehicle_dynamics_mb, setup_vehicle_parameters


@dataclass(frozen=True)
class MbSetup:
    """What the adapter needs beside the model's own parameters."""

    drive_axle: str = "front"           # the euro_van: front drive (as plant.py)


def mb_parameters(base: PlantParams, vehicle, load_kg: float, mu: float, tyre_stiffness: float = 1.0,
                  drive_axle: str = "front"):
    """The model's parameter object for our vehicle file carrying ``load_kg`` on a road of ``mu``.

    ``base``: our own plant's parameters of the same run (mass, yaw inertia, CG heights
    and geometry come from the file through it, never from the controller)."""
    _, setup = _vehiclemodels()
    van = setup(vehicle_id=3)                         # VW Vanagon: the set our assumptions scale from
    p = copy.deepcopy(van)
    L = base.lf_m + base.lr_m
    m_u = vehicle.unsprung_mass_kg
    m = base.mass_kg
    m_s = m - m_u
    p.m, p.m_s = m, m_s
    p.m_uf = m_u * base.lr_m / L * 0.5 + m_u * 0.25      # [A] a little more than half at the front (driven axle)
    p.m_ur = m_u - p.m_uf
    p.a, p.b = base.lf_m, base.lr_m
    p.I_z = base.yaw_inertia_kgm2
    s_roll = m_s / van.m_s
    p.I_Phi_s = van.I_Phi_s * s_roll * (base.track_m / van.T_f) ** 2
    p.I_y_s = van.I_y_s * s_roll * (L / (van.a + van.b)) ** 2
    p.I_xz_s = 0.0
    # springs and dampers: the Vanagon's per-corner frequency and damping at our corner loads
    front_corner, rear_corner = m_s * p.b / L / 2.0, m_s * p.a / L / 2.0
    van_front, van_rear = van.m_s * van.b / (van.a + van.b) / 2.0, van.m_s * van.a / (van.a + van.b) / 2.0
    p.K_sf, p.K_sr = van.K_sf * front_corner / van_front, van.K_sr * rear_corner / van_rear
    p.K_sdf = van.K_sdf * math.sqrt(front_corner / van_front)
    p.K_sdr = van.K_sdr * math.sqrt(rear_corner / van_rear)
    p.T_f = p.T_r = base.track_m
    p.K_tsf, p.K_tsr = van.K_tsf * s_roll, van.K_tsr * s_roll
    p.K_ras = van.K_ras * m / van.m
    p.K_rad = van.K_rad * math.sqrt(m / van.m)
    p.K_zt = van.K_zt * m / van.m                      # the same static tyre deflection
    p.h_cg = base.cg_height_m
    p.h_s = base.sprung_cg_height_m
    p.h_raf = p.h_rar = max(base.sprung_cg_height_m - base.roll_arm_m, 0.0)
    p.R_w = base.wheel_radius_m
    p.I_uf = van.I_uf * (p.m_uf / van.m_uf) * (base.track_m / van.T_f) ** 2
    p.I_ur = van.I_ur * (p.m_ur / van.m_ur) * (base.track_m / van.T_r) ** 2
    p.I_y_w = vehicle.wheel_inertia_total_kgm2 / 4.0
    p.K_lt = van.K_lt * van.m / m
    p.T_se = 1.0 if drive_axle == "front" else 0.0
    p.steering.max, p.steering.min = 1.0, -1.0          # our actuator bounds the angle and rate
    p.steering.v_max, p.steering.v_min = 50.0, -50.0
    p.longitudinal.a_max, p.longitudinal.v_switch = 30.0, 60.0
    p.longitudinal.v_max, p.longitudinal.v_min = 60.0, 0.0
    total_stiffness = 2.0 * (vehicle.cornering_stiffness_front_npr + vehicle.cornering_stiffness_rear_npr)
    p.tire.p_ky1 = -tyre_stiffness * total_stiffness / (vehicle.mass_unladen_kg * G)
    p.tire.p_dx1 = van.tire.p_dx1 / van.tire.p_dy1 * mu
    p.tire.p_dy1 = mu
    # [A] a tyre without ply steer and conicity: the package's lateral formula multiplies these
    # two offsets by sign(camber), so they switch sides wherever the camber crosses zero, which
    # on a straight under a light longitudinal force it does all the time: a +-0.3 m/s^2 limit
    # cycle of lateral acceleration at ~2 Hz (open loop, wheel straight, 10 m/s, torque
    # <= 60 Nm; 0.0005 m/s^2 without them). The camber terms (p_hy3, p_vy3) are continuous and stay
    p.tire.p_hy1 = 0.0
    p.tire.p_vy1 = 0.0
    return p


def _init_state(p, x: float, y: float, psi: float, vx: float) -> list:
    """The model's state at rest on its springs (the package's init_mb, written for this set)."""
    g = 9.81                                             # the model's own gravity
    fzf = p.m_s * g * p.b / (p.a + p.b) + p.m_uf * g
    fzr = p.m_s * g * p.a / (p.a + p.b) + p.m_ur * g
    state = [x, y, 0.0, vx, psi, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
             0.0, 0.0, 0.0, fzf / (2 * p.K_zt), 0.0, 0.0, 0.0, 0.0, fzr / (2 * p.K_zt), 0.0]
    return state + [vx / p.R_w] * 4 + [0.0, 0.0]


class MultiBodyPlant:
    """The multi-body model behind :class:`pathtrackd.sim.plant.VehiclePlant`'s interface:
    ``s`` (a :class:`PlantState`), ``p`` (our :class:`PlantParams` of the run: the driver's
    and the sensors' view) and :meth:`step` once per control period."""

    def __init__(self, params: PlantParams, vehicle, load_kg: float, mu: float, period_s: float = 0.01,
                 state: PlantState | None = None, tyre_stiffness: float = 1.0, setup: MbSetup = MbSetup()):
        self.f, _ = _vehiclemodels()
        self.p = params
        self.mb = mb_parameters(params, vehicle, load_kg, mu, tyre_stiffness, setup.drive_axle)
        mb = self.mb
        self._wheel_inertia_share = (mb.m + 4.0 * mb.I_y_w / mb.R_w ** 2) / mb.m
        self.period_s = period_s
        s = state or PlantState()
        self.s = s
        self.x = _init_state(self.mb, s.x, s.y, s.psi, s.vx)
        self.actuator = SteeringActuator(params.actuator, period_s, s.sw_angle)
        mb = self.mb
        # the wheel-spin mode's rate per unit speed: R_w^2 K_x / I_w, K_x = p_kx1 F_z (the heaviest tyre)
        fz = max(mb.m_s * 9.81 * mb.b / (mb.a + mb.b) / 2 + mb.m_uf * 9.81 / 2,
                 mb.m_s * 9.81 * mb.a / (mb.a + mb.b) / 2 + mb.m_ur * 9.81 / 2) * 1.6
        self._spin_rate = mb.R_w ** 2 * mb.tire.p_kx1 * fz / mb.I_y_w
        self._settle()

    def _settle(self) -> None:
        """Let the springs find their static deflection (0.5 s at standstill speed held)."""
        vx = self.x[3]
        for _ in range(int(0.5 / 1e-3)):
            self._rk4(0.0, 0.0, 1e-3)
            self.x[0], self.x[1], self.x[3], self.x[4], self.x[5] = self.s.x, self.s.y, vx, self.s.psi, 0.0
            self.x[2] = 0.0
        for i in (10, 15, 20):                           # no lateral drift left from settling
            self.x[i] = 0.0
        for i in range(23, 27):
            self.x[i] = vx / self.mb.R_w

    def _rk4(self, steer_rate: float, accel: float, h: float) -> None:
        f, p, x = self.f, self.mb, self.x
        u = [steer_rate, accel]
        k1 = f(list(x), u, p)
        k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], u, p)
        k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], u, p)
        k4 = f([a + h * b for a, b in zip(x, k3)], u, p)
        self.x = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        for i in range(23, 27):                           # no negative wheel spin (the model's own rule)
            if self.x[i] < 0.0:
                self.x[i] = 0.0

    def step(self, sw_cmd: float, motor_torque_nm: float, brake_force_n: float) -> None:
        """One control period with a steering-wheel command (rad), motor torque (Nm) and brake force (N >= 0)."""
        p, s = self.p, self.s
        actuator = self.actuator
        target = actuator.target(sw_cmd, s.sw_angle)
        drive = drive_force(p, motor_torque_nm)
        vx = max(self.x[3], 0.0)
        resist = (0.5 * p.air_density * p.drag_area_m2 * vx * vx + (p.rolling_resistance * p.mass_kg * G
                  * math.cos(p.grade_rad) if vx > 0.05 else 0.0) + p.mass_kg * G * math.sin(p.grade_rad))
        brake = max(brake_force_n, 0.0) if vx > 0.05 else 0.0
        # the model turns its acceleration input into wheel torques m R_w u and spins up its own
        # wheels (I_y_w) with them: its realised acceleration is u m / (m + J_w / R_w^2). So u is
        # scaled for the total to be F / (m + m_rot), the wheels counted once (they were counted
        # twice, in m_rot and in the model: +57 kg of apparent mass, +1.5 % on the estimator)
        accel = (drive - resist - brake) / (p.mass_kg + p.rot_mass_kg) * self._wheel_inertia_share
        n = max(1, math.ceil(self.period_s / min(_MAX_SUBSTEP_S, 2.0 * max(vx, 0.5) / self._spin_rate)))
        h = self.period_s / n
        blend, max_step, max_angle = actuator.limits(h)
        inv_ratio = 1.0 / p.steering_ratio
        sw = s.sw_angle
        vx0, vy0, r0 = self.x[3], self.x[10], self.x[5]
        for _ in range(n):
            new = actuator.substep(sw, target, blend, max_step, max_angle)
            s.sw_rate = (new - sw) / h
            sw = new
            self._rk4((sw * inv_ratio - self.x[2]) / h, accel, h)
            if self.x[3] < 0.0:
                self.x[3] = 0.0
        x = self.x
        T = self.period_s
        dvx, dvy = (x[3] - vx0) / T, (x[10] - vy0) / T
        r = x[5]
        s.x, s.y, s.psi, s.vx, s.vy, s.r = x[0], x[1], x[4], x[3], x[10], r
        s.roll, s.roll_rate, s.sw_angle = -x[6], -x[7], sw    # the model rolls about -x (see _ltr)
        s.ax, s.ay = dvx - 0.5 * (vy0 + x[10]) * 0.5 * (r0 + r), dvy + 0.5 * (vx0 + x[3]) * 0.5 * (r0 + r)
        s.ltr = self._ltr()

    def linear_understeer_gradient(self) -> float:
        """The model's linear K_us (rad per m/s^2) from its tyres alone at the static axle loads:
        K_us = m / L (l_r / C_af - l_f / C_ar), C = -p_ky1 F_z per axle (compliance and camber left out)."""
        p = self.mb
        L = p.a + p.b
        fzf = p.m_s * 9.81 * p.b / L + p.m_uf * 9.81
        fzr = p.m_s * 9.81 * p.a / L + p.m_ur * 9.81
        k = -p.tire.p_ky1
        return p.m / L * (p.b / (k * fzf) - p.a / (k * fzr))

    def _ltr(self) -> float:
        """Load-transfer ratio (F_z,right - F_z,left) / sum from the tyres' deflections (the model's F_z).

        The model names its wheels with y to the right (its "left" wheel is the one whose
        speed grows with a positive yaw rate, u_w = v_x + T r / 2) and rolls about that
        frame: its "left" is our right, and our ISO 8855 roll is minus its roll."""
        x, p = self.x, self.mb
        def fz(zu, roll, t, sign):
            return (zu + p.R_w * (math.cos(roll) - 1) + sign * 0.5 * t * math.sin(roll)) * p.K_zt
        left = fz(x[16], x[13], p.T_f, -1) + fz(x[21], x[18], p.T_r, -1)
        right = fz(x[16], x[13], p.T_f, 1) + fz(x[21], x[18], p.T_r, 1)
        total = left + right
        return (left - right) / total if total > 0 else 0.0       # the model's left is our right


def multibody_plant(vehicle, load_kg: float, mu: float, actuator: ActuatorParams, scale: dict, period_s: float,
                    state: PlantState, grade_rad: float = 0.0) -> tuple[PlantParams, MultiBodyPlant]:
    """Our plant's parameters of the run (the driver's and sensors' view) and the multi-body plant.

    ``scale``: factors of :data:`MB_SCALES`; the model has one tyre for all four wheels,
    so the front and rear stiffness factors must be equal (they become ``tyre_stiffness``)."""
    scale = dict(scale or {})
    unknown = set(scale) - set(MB_SCALES)
    if unknown:
        raise ValueError(f"plant scale {', '.join(sorted(unknown))}: not supported by the multi-body plant "
                         f"({', '.join(MB_SCALES)})")
    front, rear = scale.pop("front_stiffness", 1.0), scale.pop("rear_stiffness", 1.0)
    if front != rear:
        raise ValueError("the multi-body plant has one tyre for all four wheels: front_stiffness and "
                         "rear_stiffness must be equal (or use tyre_stiffness)")
    tyre = scale.pop("tyre_stiffness", 1.0) * front
    params = plant_params(vehicle, load_kg, mu, actuator, grade_rad=grade_rad, scale=scale)
    return params, MultiBodyPlant(params, vehicle, load_kg, mu, period_s, state, tyre_stiffness=tyre)
