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

import numpy as np

from pathtrackd.daemon.core.path import PathProjector
from pathtrackd.daemon.core.types import ChassisState, TrackingErrors

from .driver import SpeedDriver
from .plant import ActuatorParams, PlantState, VehiclePlant, plant_params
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
    the true projection's search window behind and ahead (m; default the projector's).
    """

    def __init__(self, plant_cfg, scenario: Scenario, load_kg: float | None = None, mu: float | None = None,
                 actuator: ActuatorParams | None = None, plant_scale: dict | None = None, sensors: str = "rtk",
                 seed: int = 0, outlier_probability: float | None = None, truth_window_m: tuple[float, float] | None = None):
        self.scenario = scenario
        self.load_kg = scenario.default_load_kg if load_kg is None else load_kg
        self.mu = scenario.default_mu if mu is None else mu
        self.period_s = plant_cfg.control.period_s
        self.params = plant_params(plant_cfg.vehicle, self.load_kg, self.mu, actuator or ActuatorParams(),
                                   scale=dict(plant_scale or {}))
        p = scenario.path
        self.plant = VehiclePlant(self.params, self.period_s,
                                  state=PlantState(x=float(p.x[0]), y=float(p.y[0]), psi=float(p.heading[0]),
                                                   vx=scenario.profile.start_mps))
        extra = {} if outlier_probability is None else {"outlier_probability": outlier_probability}
        self.sensors = Sensors(sensor_params(sensors, **extra), seed, self.period_s)
        self.driver = SpeedDriver(self.params, scenario.profile)
        self.truth = PathProjector(p, *truth_window_m) if truth_window_m else PathProjector(p)
        self.steps = 0
        self.t = 0.0                      # s since the start: steps * period (no accumulated rounding)
        self.torque, self.brake, self.braking = 0.0, 0.0, False

    def measure(self) -> ChassisState:
        """What the vehicle's sensors report now (with this period's noise and outliers)."""
        return self.sensors.measure(self.plant, self.torque, self.braking, self.params.drive_ratio)

    def errors(self) -> TrackingErrors:
        """The plant's true tracking errors against the path, now."""
        s = self.plant.s
        return self.truth.errors(s.x, s.y, s.psi, s.vx, s.r, s.vy)

    def advance(self, steering_wheel_cmd_rad: float) -> None:
        """One period: the driver sets torque and brake for the speed profile, the plant steps
        with this steering-wheel command (rad, at the actuator's input)."""
        s = self.plant.s
        self.torque, self.brake, self.braking = self.driver.command(self.t, s.vx, self.period_s)
        self.plant.step(steering_wheel_cmd_rad, self.torque, self.brake)
        self.steps += 1
        self.t = self.steps * self.period_s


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
