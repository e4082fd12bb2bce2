"""The simulated world of one run, built in one place: the plant (the truth), its sensors,
the speed driver and the true tracking errors against the scenario's path.

The closed-loop runner (``runner.py``), the virtual vehicle on the far side of a bus
(``virtual_vehicle.py``) and the cycle benchmark (``bench/cycle.py``) all drive a
:class:`Rig`: each period they read :meth:`Rig.measure` (what the vehicle's CAN frames
carry), give the steering-wheel command to :meth:`Rig.advance`, and judge the run with
:meth:`Rig.errors` and :func:`tracking_metrics`. The plant's parameters come from its own vehicle file (``plant_cfg``),
never from the controller's model.
"""

from __future__ import annotations

import math

import numpy as np

from pathtrackd.daemon.core.path import PathProjector
from pathtrackd.daemon.core.types import ChassisState, TrackingErrors

from .driver import SpeedDriver
from .plant import ActuatorParams, PlantState, VehiclePlant, linear_understeer_gradient, plant_params

PLANT_MODELS = ("own", "mb")        # our plant (plant.py), the CommonRoad multi-body model (plant_mb.py)
from .scenarios import Scenario
from .sensors import Sensors, sensor_params


class Rig:
    """Plant, sensors, driver and truth for ``scenario``, the plant placed at the path's start.

    ``plant_cfg``: the plant's vehicle config (its ``vehicle`` section and control period);
    ``load_kg``, ``mu``: payload and road friction (the scenario's defaults when None);
    ``actuator``: the steering actuator (dead time, lag, rate, range); ``plant_scale``:
    parameter factors (:data:`pathtrackd.sim.plant.PLANT_SCALES`); ``sensors``: the sensor
    profile (:data:`pathtrackd.sim.sensors.SENSOR_PROFILES`), drawn from ``seed``, with
    ``outlier_probability`` over the profile's (None: the profile's own); ``truth_window_m``:
    the true projection's search window behind and ahead (m; default the projector's);
    ``plant_model``: :data:`PLANT_MODELS` (``mb`` needs the ``[sim]`` extra); ``grade_pct``:
    the road's grade (%, uphill positive), which the INS pitch reports.
    """

    def __init__(self, plant_cfg, scenario: Scenario, load_kg: float | None = None, mu: float | None = None,
                 actuator: ActuatorParams | None = None, plant_scale: dict | None = None, sensors: str = "rtk",
                 seed: int = 0, outlier_probability: float | None = None, truth_window_m: tuple[float, float] | None = None,
                 plant_model: str = "own", grade_pct: float = 0.0):
        self.scenario = scenario
        self.load_kg = scenario.default_load_kg if load_kg is None else load_kg
        self.mu = scenario.default_mu if mu is None else mu
        self.period_s = plant_cfg.control.period_s
        p = scenario.path
        start = PlantState(x=float(p.x[0]), y=float(p.y[0]), psi=float(p.heading[0]), vx=scenario.profile.start_mps)
        grade = math.atan(grade_pct / 100.0)
        if plant_model == "mb":
            from .plant_mb import multibody_plant
            self.params, self.plant = multibody_plant(plant_cfg.vehicle, self.load_kg, self.mu,
                                                      actuator or ActuatorParams(), dict(plant_scale or {}),
                                                      self.period_s, start, grade_rad=grade)
        elif plant_model == "own":
            self.params = plant_params(plant_cfg.vehicle, self.load_kg, self.mu, actuator or ActuatorParams(),
                                       grade_rad=grade, scale=dict(plant_scale or {}))
            self.plant = VehiclePlant(self.params, self.period_s, state=start)
        else:
            raise ValueError(f"unknown plant model {plant_model!r} ({', '.join(PLANT_MODELS)})")
        self.plant_model = plant_model
        extra = {} if outlier_probability is None else {"outlier_probability": outlier_probability}
        self.sensors = Sensors(sensor_params(sensors, **extra), seed, self.period_s)
        self.driver = SpeedDriver(self.params, scenario.profile)
        self._truth_window = truth_window_m
        self.truth = PathProjector(p, *truth_window_m) if truth_window_m else PathProjector(p)
        self.steps = 0
        self.t = 0.0                      # s since the start: steps * period (no accumulated rounding)
        self.torque, self.brake, self.braking = 0.0, 0.0, False

    def linear_understeer_gradient(self) -> float:
        """The plant's linear understeer gradient (rad per m/s^2) at its static loads."""
        if self.plant_model == "mb":
            return self.plant.linear_understeer_gradient()
        return linear_understeer_gradient(self.params)

    def measure(self) -> ChassisState:
        """What the vehicle's sensors report now (with this period's noise and outliers)."""
        return self.sensors.measure(self.plant, self.torque, self.braking, self.params.drive_ratio)

    def errors(self) -> TrackingErrors:
        """The plant's true tracking errors against the path, now."""
        s = self.plant.s
        return self.truth.errors(s.x, s.y, s.psi, s.vx, s.r, s.vy)

    def replan(self, path) -> None:
        """The planner's path changed (the road did not): judge the truth against ``path`` from now on."""
        w = self._truth_window
        self.truth = PathProjector(path, *w) if w else PathProjector(path)

    def advance(self, steering_wheel_cmd_rad: float) -> None:
        """One period: the driver sets torque and brake for the speed profile, the plant steps
        with this steering-wheel command (rad, at the actuator's input)."""
        s = self.plant.s
        self.torque, self.brake, self.braking = self.driver.command(self.t, s.vx, self.period_s)
        self.plant.step(steering_wheel_cmd_rad, self.torque, self.brake)
        self.steps += 1
        self.t = self.steps * self.period_s


REVERSAL_HYSTERESIS_RAD = 0.05      # steering-wheel angle (rad): a turning point counts past this


def turning_points(values, hysteresis: float = REVERSAL_HYSTERESIS_RAD) -> int:
    """How often ``values`` reverses direction by more than ``hysteresis`` (the first peak included)."""
    count, direction = 0, 0
    lo = hi = float(values[0])
    for v in map(float, values):
        if direction >= 0:
            if v > hi:
                hi = v
            elif v < hi - hysteresis:
                count += direction > 0
                direction, lo = -1, v
                continue
        if direction <= 0:
            if v < lo:
                lo = v
            elif v > lo + hysteresis:
                count += direction < 0
                direction, hi = 1, v
    return count


def step_metrics(scenario: Scenario, t, lateral_errors, steering_wheel) -> dict:
    """The path-step figures of a run with ``scenario.path_updates`` (the worst over its steps):
    ``step_overshoot_m``, how far the vehicle passes beyond the new path; ``step_settle_error_m``,
    the largest |e_d| from :data:`~pathtrackd.sim.scenarios.STEP_SETTLE_S` after a step to the next;
    ``step_reversals``, reversals of the steering wheel's direction after its first peak
    (turning points that it moves back from by more than :data:`REVERSAL_HYSTERESIS_RAD` or a tenth
    of the step's steering swing peak to peak, whichever is more: sensor noise and the small
    corrections after the manoeuvre do not count, an oscillation does)."""
    from .scenarios import STEP_SETTLE_S
    t, e, sw = (np.asarray(a, dtype=float) for a in (t, lateral_errors, steering_wheel))
    times = [u for u, _ in scenario.path_updates] + [float(t[-1]) + 1.0]
    over, settle, reversals = 0.0, 0.0, 0
    for t0, t1 in zip(times[:-1], times[1:]):
        win = (t >= t0) & (t < t1)
        if win.sum() < 3:
            continue
        ew = e[win]
        side = -math.copysign(1.0, ew[0])                 # the new path lies on this side of the vehicle
        over = max(over, float((ew * side).max()))
        late = win & (t >= t0 + STEP_SETTLE_S)
        if late.any():
            settle = max(settle, float(np.abs(e[late]).max()))
        swing = float(sw[win].max() - sw[win].min())           # peak to peak
        reversals = max(reversals, max(turning_points(sw[win], max(REVERSAL_HYSTERESIS_RAD, 0.1 * swing)) - 1, 0))
    return {"step_overshoot_m": max(over, 0.0), "step_settle_error_m": settle, "step_reversals": reversals}


def metric_window(scenario: Scenario, stations, from_station_m: float | None = None) -> np.ndarray:
    """The samples a run is judged on: station (m) within the scenario's metric range
    (from ``from_station_m`` when given); all samples when none lies in it."""
    st = np.asarray(stations, dtype=float)
    lo = scenario.metric_from_m if from_station_m is None else from_station_m
    win = (st >= lo) & (st <= scenario.metric_to_m)
    return win if win.any() else np.ones_like(st, dtype=bool)


def tracking_metrics(scenario: Scenario, stations, lateral_errors, heading_errors,
                     from_station_m: float | None = None) -> dict:
    """The true tracking figures of a run, over :func:`metric_window`: max and rms lateral
    error (m), max heading error (rad); None for a run with no samples. The closed-loop
    runner and the virtual vehicle report these, computed here once."""
    e, h = np.asarray(lateral_errors, dtype=float), np.asarray(heading_errors, dtype=float)
    if not e.size:
        return {"max_lateral_error_m": None, "rms_lateral_error_m": None, "max_heading_error_rad": None}
    win = metric_window(scenario, stations, from_station_m)
    return {"max_lateral_error_m": float(np.abs(e[win]).max()),
            "rms_lateral_error_m": float(np.sqrt(np.mean(e[win] ** 2))),
            "max_heading_error_rad": float(np.abs(h[win]).max())}
