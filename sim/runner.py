"""Closed-loop runs: the control core (the daemon's own PathTracker) against the plant.

The errors reported are the TRUE ones (plant pose against the reference path), not
the controller's view through the noisy sensors.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pathtrackd.daemon.config import Config, config_from_dict, load_config, tracker_params
from pathtrackd.daemon.core.tracker import PathTracker

from .plant import G, ActuatorParams, linear_understeer_gradient
from .rig import Rig, metric_window, step_metrics, tracking_metrics
from .scenarios import Scenario, make_scenario

CONTROLLERS = ("lqr", "mpc", "mffrls-mpc", "stanley")
MASS_TOLERANCE = 0.02          # mass_converged_s: first time after which the error stays within 2 %


@dataclass
class RunOptions:
    scenario: str
    controller: str = "mffrls-mpc"
    estimator: str = "joint"           # the daemon's default; "mffrls" is the paper's
    load_kg: float | None = None
    mu: float | None = None
    speed_kmh: float | None = None
    delay_ms: float = 60.0             # actuator dead time
    lag_ms: float = 80.0
    seed: int = 0
    shape: str = "iso"
    outlier_probability: float = 0.01
    overrides: dict = field(default_factory=dict)   # config overrides, TOML-shaped
    plant_file: str | None = None      # vehicle file of the plant (default: the controller's)
    plant_scale: dict = field(default_factory=dict)  # plant parameter factors, see sim.plant.PLANT_SCALES
    plant_model: str = "own"           # sim.rig.PLANT_MODELS: our plant or the CommonRoad multi-body model
    sensors: str = "rtk"               # sensor profile, see sim.sensors.SENSOR_PROFILES
    constant_speed: bool = False       # start at the target speed (no acceleration phase)
    geometry: str = "points"           # sim.scenarios.PATH_GEOMETRY: path heading/curvature derived, or published exactly
    input_age_ticks: int = 0           # the controller sees the sensors this many periods late (the bus's phase)
    grade_pct: float = 0.0             # the road's grade (%, uphill positive; the INS pitch reports it)
    accel_mps2: float | None = None    # the drive cycle's pulls (scenario "drive"; None: its default)
    record: str | None = None          # FILE.mcap: the run in the recorder's layout, truth included
    learned_delay: tuple | None = None  # (dead time s, its std s, lag s) restored before the run (RunResult.learned_delay)
    learned_tyres: tuple | None = None  # (K_us, its variance, J, its variance) restored before the run, as the
    #                                    daemon restores its state file (RunResult.learned_tyres of an earlier drive)


@dataclass
class RunResult:
    metrics: dict
    traces: dict
    scenario: Scenario
    learned_tyres: tuple = ()          # the tyre learner at the end: (K_us, its variance, J, its variance)
    learned_delay: tuple = ()          # the delay learner at the end: (dead time s, its usable std s, lag s)


def _config(base: Config, opts: RunOptions) -> Config:
    data = {section: model.model_dump() for section, model in base}
    data["control"]["controller"] = opts.controller
    data["control"]["nominal_mass_kg"] = base.vehicle.mass_unladen_kg
    data["estimator"]["method"] = opts.estimator
    for section, values in opts.overrides.items():
        data.setdefault(section, {}).update(values)
    return config_from_dict(data, environ={})


def estimator_metrics(sc: Scenario, tr: dict, est, true_mass: float, true_road_load_n: float,
                      period_s: float) -> dict:
    """The estimator's figures: confidence, the road load (the estimate m g f + dF against the
    plant's f m g, N), the excited time (s of updates) until the mass stays within 2 %, and
    the drift over the scenario's unexcited tail (``notes['unexcited_from_s']``, % of the true mass)."""
    t, mass = tr["t"], tr["mass"]
    converged = mass_converged_time(t, mass, true_mass)
    excited_s = None
    if converged is not None:
        k = min(int(round(converged / period_s)), t.size - 1)
        excited_s = float(tr["mass_updates"][k] * period_s)
    drift = None
    if "unexcited_from_s" in sc.notes:
        tail = mass[t >= sc.notes["unexcited_from_s"]]
        drift = float(100.0 * np.abs(tail - tail[0]).max() / true_mass)
    return {
        "mass_confident": bool(est.confident),
        "mass_std_kg": float(math.sqrt(est.variance_kg2)),
        "mass_excited_to_2pct_s": excited_s,
        "mass_unexcited_drift_pct": drift,
        "road_load_true_n": float(true_road_load_n),
        "road_load_n": float(est.road_load_n),
        "road_load_std_n": float(math.sqrt(est.road_load_variance_n2)),
        "road_load_confident": bool(est.road_load_confident),
        "road_load_error_pct": float(100.0 * (est.road_load_n / true_road_load_n - 1.0)) if true_road_load_n else None,
    }


def mass_converged_time(t: np.ndarray, estimate: np.ndarray, true_mass: float) -> float | None:
    """First time after which |estimate / true - 1| stays within MASS_TOLERANCE (None: never)."""
    bad = np.nonzero(np.abs(estimate / true_mass - 1.0) > MASS_TOLERANCE)[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == t.size - 1:
        return None
    return float(t[bad[-1] + 1])


def oscillation(t: np.ndarray, e_d: np.ndarray, window_s: float = 10.0, floor_m: float = 0.02,
                min_period_s: float = 0.2, max_period_s: float = 5.0, periodicity: float = 0.5) -> bool:
    """A sustained (or growing) oscillation at the end of a run.

    Over the last ``window_s``: the lateral error's peak in the second half exceeds
    ``floor_m`` and is at least half the first half's (not decaying), and the error is
    periodic: its autocorrelation, past its first zero, comes back to ``periodicity`` or
    more at a lag of ``min_period_s`` .. ``max_period_s``. Sensor noise and the INS's
    slow wander are not periodic (their autocorrelation only decays), a limit cycle is."""
    win = t >= t[-1] - window_s
    tw, e = t[win], e_d[win]
    late = tw >= tw[-1] - window_s / 2
    peak_late = float(np.abs(e[late]).max())
    if peak_late <= floor_m or peak_late < 0.5 * float(np.abs(e[~late]).max() if (~late).any() else 0.0):
        return False
    e = e - e.mean()
    ac = np.correlate(e, e, "full")[e.size - 1:]
    if ac[0] <= 0.0:
        return False
    ac = ac / ac[0]
    dt = float(tw[1] - tw[0])
    negative = np.flatnonzero(ac < 0.0)
    if negative.size == 0:
        return False
    lo = max(int(negative[0]), int(min_period_s / dt))
    hi = min(int(max_period_s / dt), ac.size)
    return bool(lo < hi and ac[lo:hi].max() >= periodicity)


def rig_for(opts: RunOptions, base: Config, sc: Scenario) -> Rig:
    """The run's world: the plant from its own vehicle file (or the controller's), scaled by
    ``opts.plant_scale``, the actuator and sensors of ``opts``."""
    plant_cfg = load_config(opts.plant_file, environ={}) if opts.plant_file else base
    st = plant_cfg.steering
    act = ActuatorParams(dead_time_s=opts.delay_ms / 1000.0, lag_s=opts.lag_ms / 1000.0,
                         max_rate_radps=st.max_steering_wheel_rate_radps, max_angle_rad=st.max_steering_wheel_angle_rad)
    pc = base.path
    return Rig(plant_cfg, sc, opts.load_kg, opts.mu, act, opts.plant_scale, opts.sensors, opts.seed,
               opts.outlier_probability, truth_window_m=(pc.search_behind_m, pc.search_ahead_m),
               plant_model=opts.plant_model, grade_pct=opts.grade_pct)


TRUTH_SCHEMA = {"type": "object", "description": "the plant's true state after the cycle's measurement (SI "
                                                "units, map frame; e_d, e_phi against the path)",
                "properties": {k: {"type": "number"} for k in ("x", "y", "psi", "vx", "vy", "r", "sw_angle", "e_d",
                                                               "e_phi", "ltr", "mass_kg")}}


def _recorder(opts: RunOptions, cfg: Config, rig: Rig, sc):
    """An MCAP recorder writing exactly ``opts.record`` (the daemon's layout, plus /truth)."""
    from pathlib import Path

    from pathtrackd.daemon.daemon import make_recorder
    target = Path(opts.record)
    if target.exists():
        raise FileExistsError(f"sim --record {target}: the file exists")
    meta = {"source": "sim", "scenario": sc.name, "controller": opts.controller, "sensors": opts.sensors,
            "seed": str(opts.seed), "plant_mass_kg": repr(rig.params.mass_kg), "plant_scale": repr(opts.plant_scale),
            "plant_understeer_gradient": repr(rig.linear_understeer_gradient()), "plant_model": opts.plant_model}
    return make_recorder(cfg, str(target.parent), first_name=target.name, extra_schemas={"/truth": TRUTH_SCHEMA},
                         metadata=meta)


def _record_step(recorder, k: int, t: float, meas, command: float, tracker, path, s, err, mass_kg: float) -> None:
    """One simulated cycle as the loop records one: /path at the start, /cycle, and /truth."""
    t_ns = int(round(t * 1e9))
    if k == 0:
        recorder.record("/path", t_ns, {"seq": 0, "x": path.x, "y": path.y, "heading": path.heading_unwrapped,
                                        "curvature": path.curvature})
    est = tracker.estimator
    recorder.cycle(t_ns, k, t, "control", True, k == 0, 0 if k == 0 else None, meas, command, True, est.mass_kg,
                   est.variance_kg2, "ACTIVE")
    recorder.record("/truth", t_ns, {"x": s.x, "y": s.y, "psi": s.psi, "vx": s.vx, "vy": s.vy, "r": s.r,
                                     "sw_angle": s.sw_angle, "e_d": err.lateral_error_m, "e_phi": err.heading_error_rad,
                                     "ltr": s.ltr, "mass_kg": mass_kg})
    recorder.flush()


def run(opts: RunOptions, base: Config | None = None) -> RunResult:
    base = base or Config()
    cfg = _config(base, opts)
    sc = make_scenario(opts.scenario, opts.speed_kmh, opts.shape, geometry=opts.geometry, accel_mps2=opts.accel_mps2)
    if opts.constant_speed:
        sc.profile.start_mps = sc.profile.target_mps
    period = cfg.control.period_s
    rig = rig_for(opts, base, sc)
    pp, load, mu, plant = rig.params, rig.load_kg, rig.mu, rig.plant
    path = sc.path
    tracker = PathTracker(tracker_params(cfg))
    tracker.set_path(path)
    if opts.learned_tyres:
        k_us, var, j, var_j = opts.learned_tyres
        tracker.understeer.restore(k_us, var, j_s2=j, variance_j=var_j)      # the state file's floors
    if opts.learned_delay:
        tracker.delay_learner.restore(*opts.learned_delay)
        tracker.adopt_learned_delay()

    n = int(round(sc.duration_s / period))
    tr = {k: np.zeros(n) for k in ("t", "x", "y", "station", "e_d", "e_phi", "sw_cmd", "sw_meas", "mass",
                                   "ltr", "speed", "compute_s", "compensation", "limit", "mass_used",
                                   "e_d_seen", "e_phi_seen", "k_us", "v_y", "k_us_learner", "k_us_learned",
                                   "mass_updates")}
    recorder = _recorder(opts, cfg, rig, sc) if opts.record else None
    wall0 = time.perf_counter()
    fallbacks = 0
    monitor_at = None                  # (s, finding) of the runtime monitor's first finding
    updates = list(sc.path_updates)
    late = deque(maxlen=opts.input_age_ticks + 1)
    for k in range(n):
        t = k * period
        while updates and t >= updates[0][0] - 1e-9:       # the planner re-plans: the road stays
            _, new_path = updates.pop(0)
            tracker.set_path(new_path)
            rig.replan(new_path)
        meas = rig.measure()
        if opts.input_age_ticks:
            late.append(meas)
            meas = late[0]
        if k == 0:
            tracker.engage(meas)
        c0 = time.perf_counter()
        cmd, diag = tracker.step(meas)
        tr["compute_s"][k] = time.perf_counter() - c0
        fallbacks += diag.solver_fallback
        if diag.monitor and monitor_at is None:
            monitor_at = (t, diag.monitor)
        s = plant.s
        err = rig.errors()
        tr["t"][k], tr["x"][k], tr["y"][k], tr["station"][k] = t, s.x, s.y, err.station_m
        tr["e_d"][k], tr["e_phi"][k] = err.lateral_error_m, err.heading_error_rad
        tr["sw_cmd"][k], tr["sw_meas"][k] = cmd.steering_wheel_angle_rad, s.sw_angle
        tr["mass"][k], tr["ltr"][k], tr["speed"][k] = diag.mass_estimate, s.ltr, s.vx
        tr["compensation"][k], tr["limit"][k] = diag.compensation, diag.front_wheel_angle_limit
        tr["mass_used"][k], tr["k_us"][k], tr["v_y"][k] = diag.mass_used, diag.understeer_gradient, s.vy
        tr["e_d_seen"][k], tr["e_phi_seen"][k] = diag.lateral_error, diag.heading_error
        tr["mass_updates"][k] = tracker.estimator.updates
        tr["k_us_learner"][k], tr["k_us_learned"][k] = tracker.understeer.k_us, diag.understeer_source == "learned"
        if recorder is not None:
            _record_step(recorder, k, t, meas, cmd.steering_wheel_angle_rad, tracker, path, s, err, pp.mass_kg)
        rig.advance(cmd.steering_wheel_angle_rad)
    wall = time.perf_counter() - wall0
    if recorder is not None:
        recorder.close()
        if recorder.dropped or recorder.errors:
            raise OSError(f"sim --record {opts.record}: {recorder.dropped} records dropped, {recorder.errors} "
                          f"lost to write errors")

    win = metric_window(sc, tr["station"])
    rate = np.diff(tr["sw_meas"]) / period
    cmd_rate = np.diff(tr["sw_cmd"]) / period
    true_mass = pp.mass_kg
    est = tr["mass"][-1]
    metrics = {
        "scenario": sc.name,
        "controller": opts.controller,
        "estimator": opts.estimator,
        "load_kg": load,
        "mu": mu,
        "speed_kmh": round(sc.profile.target_mps / (1 / 3.6), 3),
        "delay_ms": opts.delay_ms,
        **tracking_metrics(sc, tr["station"], tr["e_d"], tr["e_phi"]),
        "path_peak_lat_accel_mps2": float(sc.profile.target_mps ** 2 * np.abs(path.curvature).max()),
        "friction_limit_mps2": float(mu * G),
        "max_ltr": float(np.abs(tr["ltr"]).max()),
        "steering_rate_rms": float(np.sqrt(np.mean(rate[win[1:]] ** 2))),
        "steering_cmd_rate_rms": float(np.sqrt(np.mean(cmd_rate[win[1:]] ** 2))),
        "oscillation": oscillation(tr["t"], tr["e_d"]),
        "monitor": monitor_at[1] if monitor_at else "",          # the runtime monitor's first finding
        "monitor_at_s": monitor_at[0] if monitor_at else None,
        **(step_metrics(sc, tr["t"], tr["e_d"], tr["sw_meas"]) if sc.path_updates else {}),
        "plant_understeer_gradient": float(rig.linear_understeer_gradient()),
        "plant_model": opts.plant_model,
        "understeer_gradient": float(tr["k_us_learner"][-1]),
        "understeer_std": float(math.sqrt(tracker.understeer.variance)),
        "model_understeer_gradient": float(tr["k_us"][-1]),
        "mass_used_kg": float(tr["mass_used"][-1]),
        "mass_true_kg": float(true_mass),
        "mass_estimate_kg": float(est),
        "mass_error_pct": float(100.0 * (est / true_mass - 1.0)),
        "mass_converged_s": mass_converged_time(tr["t"], tr["mass"], true_mass),
        # the road load the config does not know: the plant's rolling resistance less the file's
        # (at the true mass, level road; issue 22)
        "road_load_unknown_n": float((pp.rolling_resistance - cfg.vehicle.rolling_resistance) * true_mass * G),
        **estimator_metrics(sc, tr, tracker.estimator, true_mass, pp.rolling_resistance * true_mass * G, period),
        # the steering actuator's delay: the plant's against the learner's (issue 22)
        "delay_plant_dead_time_s": float(pp.actuator.dead_time_s),
        "delay_plant_lag_s": float(pp.actuator.lag_s),
        "delay_dead_time_s": float(tracker.delay_learner.dead_time_s),
        "delay_dead_time_std_s": float(tracker.delay_learner.dead_time_std_s),
        "delay_lag_s": float(tracker.delay_learner.lag_s),
        "delay_confident": bool(tracker.delay_learner.confident),
        "delay_samples": int(tracker.delay_learner.samples),
        "delay_propagation_s": float(tracker.delay_steps * period),
        "solver_fallbacks": int(fallbacks),
        "compute_time_p99_ms": float(np.percentile(tr["compute_s"], 99) * 1e3),
        "sim_time_s": float(n * period),
        "wall_time_s": float(wall),
        "seed": opts.seed,
    }
    if not math.isfinite(metrics["max_lateral_error_m"]):
        raise ArithmeticError("simulation produced a non-finite lateral error")
    us = tracker.understeer
    dl = tracker.delay_learner
    return RunResult(metrics, tr, sc, (us.k_us, us.variance, us.j_s2, us.variance_j),
                     (dl.dead_time_s, dl.usable_std_s, dl.lag_s))
