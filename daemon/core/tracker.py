"""One cycle of lateral control, composed: the object the daemon loop and the simulator drive.

Per ``step``: mass estimate -> tracking errors -> error model at (mass, speed) ->
[propagation through the not-yet-applied commands] -> MPC or LQR with the rollover and
actuator bounds -> steering-delay compensation -> output gate -> steering-wheel command.
Pure: no clock, no I/O, no threads; all state lives in this object.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np

from .compensator import SteerCompensator
from .error_filter import ErrorStateFilter
from .delay import ActuatorDelayEstimator
from .estimator import make_mass_estimator
from .geometric import StanleyController
from .gate import OutputGate
from .limiter import RolloverLimiter
from .lqr import LqrController
from .monitor import LoopMonitor
from .model import NX, NXI, ErrorModel, LateralParams, steady_state_lateral_velocity
from .mpc import MpcController
from .params import MpcParams, TrackerParams
from .path import PathProjector, ReferencePath
from .types import (
    Bounds,
    ChassisState,
    Diagnostics,
    LateralController,
    Probe,
    SteerCommand,
    TrackingErrors,
    no_probe,
)
from .understeer import UndersteerEstimator


def lqr_weights(cfg: TrackerParams) -> MpcParams:
    """The LQR's weights: [mpc]'s with [lqr]'s own q_lateral_error, q_heading_error and q_wheel_angle,
    and its wheel-angle weight falling with V^2 all the way down, as it was tuned (the MPC's
    floor, q_wheel_angle_min_speed_mps, took the LQR's roundabout from 0.059 to 0.099 m)."""
    return replace(cfg.mpc, q_lateral_error=cfg.lqr.q_lateral_error, q_heading_error=cfg.lqr.q_heading_error,
                   q_wheel_angle=cfg.lqr.q_wheel_angle, q_wheel_angle_min_speed_mps=0.0)


def controller_model_params(mpc: MpcParams, vehicle: LateralParams) -> LateralParams:
    """The single-track parameters of the MPC's and LQR's model: the vehicle's, each axle's
    stiffness times ``mpc.model_*_stiffness_factor`` (the rollover limiter and the output
    gate keep the vehicle's own)."""
    return vehicle.with_stiffness_factors(mpc.model_front_stiffness_factor, mpc.model_rear_stiffness_factor)


class PathTracker:
    """Lateral path-tracking controller of the paper (MFFRLS + MPC) and its baselines.

    ``cfg.control.controller`` picks ``mffrls-mpc`` (model and rollover bound follow the
    estimated mass), ``mpc`` or ``lqr`` (both at ``nominal_mass_kg``). The estimator runs
    in every mode so its estimate is always reported.
    """

    def __init__(self, cfg: TrackerParams, probe: Probe = no_probe):
        """``cfg``: the parameters, built once from the config (``config.tracker_params``);
        ``probe(stage)`` is called as each stage of a cycle ends (a benchmark's timer)."""
        self.cfg = cfg
        self._probe = probe
        v = cfg.vehicle
        self.period_s = cfg.control.period_s
        vehicle_params = LateralParams.from_vehicle(v)          # the vehicle's own (limiter, gate)
        self.vehicle_params = vehicle_params
        self.params = controller_model_params(cfg.mpc, vehicle_params)
        self.model = ErrorModel(self.params, self.period_s, cfg.mpc.prediction_step_s)
        self.estimator = make_mass_estimator(v, cfg.estimator, cfg.control.nominal_mass_kg, self.period_s)
        self.controller: LateralController
        if cfg.control.controller == "lqr":
            self.controller = LqrController(self.params, lqr_weights(cfg), self.period_s)
        elif cfg.control.controller == "stanley":
            self.controller = StanleyController(cfg.geometric, vehicle_params, self.period_s)
        else:
            self.controller = MpcController(cfg.mpc, probe)
        self.uses_estimate = cfg.control.controller == "mffrls-mpc"
        # the learned tyres go to the MPCs; LQR, the paper's fixed baseline, keeps the config's (its gain on
        # the learned soft-front model lost the wet lane change: box 0.14 -> 0.29 m, docs/robustness.md)
        self.uses_learned_tyres = cfg.estimator.learn_understeer and cfg.control.controller not in ("lqr", "stanley")
        self.model_based = cfg.control.controller != "stanley"      # the geometric law: no prediction, no propagation
        # the runtime monitor, and the geometric law it falls back to (daemon/core/monitor.py)
        self.monitor = LoopMonitor(cfg.monitor, self.period_s, cfg.steering.max_steering_wheel_rate_radps)
        self.fallback_law = StanleyController(
            replace(cfg.geometric, yaw_rate_damping_s=cfg.monitor.fallback_yaw_rate_damping_s,
                    preview_s=cfg.monitor.fallback_preview_s), vehicle_params, self.period_s)
        self._fallback_du_max = cfg.monitor.fallback_max_steering_wheel_rate_radps / v.steering_ratio * self.period_s
        self._model_key: tuple | None = None            # (mass, weights, K_us, J) of the cached model
        self._model_params = self.params
        self.error_filter = ErrorStateFilter(cfg.error_filter, self.period_s) if cfg.error_filter.enabled else None
        self.understeer = UndersteerEstimator(cfg.estimator, vehicle_params.understeer_gradient(cfg.control.nominal_mass_kg),
                                              vehicle_params.steer_per_yaw_accel_s2(), vehicle_params.wheelbase_m,
                                              v.steering_ratio, self.period_s)
        st = cfg.steering
        self.compensator = SteerCompensator(st.compensator_kp, st.compensator_kd, st.compensation_max_rad)
        self.limiter = RolloverLimiter(v, vehicle_params, cfg.limiter.ltr_max)
        self.gate = OutputGate(st, cfg.gate, v, vehicle_params, self.period_s)
        self.ratio = v.steering_ratio
        self.actuator_bound_rad = st.max_steering_wheel_angle_rad / self.ratio
        self.du_max_rad = st.max_steering_wheel_rate_radps / self.ratio * self.period_s
        self.delay_steps = int(round(st.delay_propagation_s / self.period_s))
        lag = min(st.actuator_lag_s, st.delay_propagation_s)
        self.delay_learner = ActuatorDelayEstimator(cfg.estimator, self.period_s, st.delay_propagation_s - lag, lag,
                                                    st.max_steering_wheel_rate_radps)
        self.learns_delay = cfg.estimator.learn_delay and self.delay_steps > 0
        # wheel-angle decisions sent but not yet applied by the actuator (oldest first)
        self._pending: deque[float] = deque(maxlen=max(self.delay_steps, 1))
        self._xi = np.zeros(NXI)
        self._step_index = np.arange(cfg.mpc.prediction_horizon + 1, dtype=float)
        self._tick_index = np.arange(self.delay_steps + 1, dtype=float)
        self._stations = np.zeros(self.delay_steps + 1 + 3 * (cfg.mpc.prediction_horizon + 1))
        self._delay_curvature = np.zeros(self.delay_steps)
        self.projector: PathProjector | None = None
        self.u_prev_rad = 0.0          # controller's wheel-angle decision u(k-1), no u_f
        self.sw_prev_rad = 0.0         # last gated steering-wheel command
        self.fallbacks = 0
        self._plan_age: int | None = None   # control periods since the MPC's plan was solved (None: no plan)
        self._last_raw: TrackingErrors | None = None    # the last pose's projection on this path

    @property
    def controller_state(self) -> np.ndarray:
        """The augmented state xi = [e_d, de_d, e_phi, de_phi, u(k-1)] the controller got last
        cycle, after the delay propagation (a copy)."""
        return self._xi.copy()

    # ----------------------------------------------------------------- inputs
    def set_path(self, path: ReferencePath) -> None:
        """Follow a new path; its projection starts with a global, heading-aware search."""
        pc = self.cfg.path
        self.projector = PathProjector(path, pc.search_behind_m, pc.search_ahead_m, pc.max_heading_mismatch_rad)
        self._last_raw = None                # measured against the old path: the next pose projects afresh
        if self.error_filter is not None:
            self.error_filter.path_changed()
        self.monitor.path_changed()

    def engage(self, state: ChassisState) -> None:
        """Start (or restart) control from the measured steering: no step at engagement."""
        delta_meas = state.steering_wheel_angle_rad / self.ratio
        self.u_prev_rad = delta_meas
        self.sw_prev_rad = state.steering_wheel_angle_rad
        self._pending.clear()
        self._pending.extend([delta_meas] * self.delay_steps)
        self.compensator.reset()
        self.controller.reset()
        self._plan_age = None
        self.monitor.reset()

    def observe(self, state: ChassisState) -> bool:
        """Feed the mass estimator and the tyre learner (every cycle, in control or not).
        True if the mass estimate updated."""
        if self.cfg.estimator.learn_understeer:
            self.understeer.update(state)
        return self.estimator.update(state)

    @property
    def mass_from_estimate(self) -> bool:
        """True when the model is built with the estimated mass (MFFRLS+MPC, estimate confident)."""
        return self.uses_estimate and self.estimator.confident

    @property
    def mass_used_kg(self) -> float:
        return self.estimator.mass_kg if self.mass_from_estimate else self.cfg.control.nominal_mass_kg

    @property
    def understeer_learned(self) -> bool:
        """True when the model is built with the learned tyres alone (an MPC, K_us and J confident)."""
        return self.uses_learned_tyres and self.understeer.confident

    @property
    def mass_source(self) -> str:
        """Which mass the model uses: ``estimate`` or ``nominal``."""
        return "estimate" if self.mass_from_estimate else "nominal"

    @property
    def understeer_source(self) -> str:
        """Which tyres the model uses: ``learned`` (K_us and J, confident), ``learning`` (on the way
        from the config's towards the learned ones, :attr:`UndersteerEstimator.model_weights`) or
        ``config``."""
        if self.understeer_learned:
            return "learned"
        return "learning" if self.uses_learned_tyres and any(self.understeer.model_weights) else "config"

    def model_params(self, mass_kg: float) -> LateralParams:
        """The lateral parameters of this cycle's model, times the model's stiffness factors: the
        vehicle's, with the yaw inertia scaled by ``mass_kg`` / nominal (a payload spread like the
        vehicle's own mass keeps m / I_z), and (the MPCs) its K_us and J moved towards the
        learner's by the learner's :attr:`~UndersteerEstimator.model_weights`: both axles'
        stiffness then follow from that K_us and J at this mass. Rebuilt only when the mass or
        the learner moved."""
        ratio = mass_kg / self.cfg.control.nominal_mass_kg
        us = self.understeer
        wk, wj = us.model_weights if self.uses_learned_tyres else (0.0, 0.0)
        if ratio == 1.0 and wk == 0.0 and wj == 0.0:
            return self.params
        key = (mass_kg, wk, wj, us.k_us, us.j_s2) if wk or wj else (mass_kg,)
        if key != self._model_key:
            base = self.vehicle_params.with_yaw_inertia_for_mass(ratio)
            if wk or wj:
                k_us, j_s2 = base.understeer_gradient(mass_kg), base.steer_per_yaw_accel_s2()
                base = base.with_learned_tyres(k_us + wk * (us.k_us - k_us), j_s2 + wj * (us.j_s2 - j_s2), mass_kg)
            self._model_params = controller_model_params(self.cfg.mpc, base)
            self._model_key = key
        return self._model_params

    def curvature_ahead(self, station_m: float, speed_mps: float, step_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The path's curvature over the prediction, from where this cycle's decision first reaches
        the wheel (``delay_steps`` periods ahead at this speed): the mean over one prediction
        step around each of the N_p + 1 step boundaries (the reference) and over each step
        (the path yaw rate), in 1/m. Means, not point values: a published curvature step
        becomes the ramp a vehicle covering it turns through."""
        n, d = self.cfg.mpc.prediction_horizon, self.delay_steps
        ds, tick = speed_mps * step_s, speed_mps * self.period_s
        st = self._stations                    # [delay ticks' edges (d + 1), step edges (n + 1), step centres -+ ds/2]
        np.multiply(self._tick_index, tick, out=st[: d + 1])
        edges = st[d + 1: d + n + 2]
        np.multiply(self._step_index, ds, out=edges)
        edges += d * tick
        np.subtract(edges, 0.5 * ds, out=st[d + n + 2: d + 2 * n + 3])
        np.add(edges, 0.5 * ds, out=st[d + 2 * n + 3:])
        st += station_m
        k = self.projector.path.curvature_integral(st)      # one evaluation for every mean below
        self._delay_curvature = np.diff(k[: d + 1]) / tick if d else k[:0]
        k_edges = k[d + 1: d + n + 2]
        around = (k[d + 2 * n + 3:] - k[d + n + 2: d + 2 * n + 3]) / ds
        return around, np.diff(k_edges) / ds

    @property
    def delay_propagation_s(self) -> float:
        """The delay (s) the MPC's state is propagated through now: the configured one, moved
        towards the learned (or restored) dead time + the lag as a delay by the weight prior
        var / (prior var + its var) (:mod:`daemon.core.delay`; before ``delay_min_samples`` the
        configured one). The lag enters as the delay of its phase at ``delay_equivalent_hz``,
        atan(omega tau) / omega: the whole tau overshot a slow actuator (lag 160 ms: propagating
        0.22 s gave 0.146 m in the lane change, 0.18 s 0.034 m, the configured 0.14 s 0.074 m)."""
        cfg = self.cfg.steering
        learner = self.delay_learner
        if self.delay_source == "config":
            return cfg.delay_propagation_s
        std = learner.usable_std_s
        prior = self.cfg.estimator.delay_prior_std_s ** 2
        w = prior / (prior + std ** 2)
        omega = 2.0 * math.pi * self.cfg.estimator.delay_equivalent_hz
        lag_as_delay = math.atan(omega * learner.lag_s) / omega
        return (1.0 - w) * cfg.delay_propagation_s + w * (learner.dead_time_s + lag_as_delay)

    @property
    def delay_source(self) -> str:
        """``learned`` when the learner's estimate enters the propagation (learning on, and a
        learned or restored std), else ``config``."""
        return "learned" if self.learns_delay and math.isfinite(self.delay_learner.usable_std_s) else "config"

    def adopt_learned_delay(self) -> None:
        """Whole periods of propagation; moved only when the target is 0.75 period away (no
        flapping at a half)."""
        target = min(self.delay_propagation_s, 0.5) / self.period_s
        if abs(target - self.delay_steps) > 0.75:
            self._set_delay_steps(int(round(target)))

    def _set_delay_steps(self, n: int) -> None:
        """Resize the propagation to ``n`` periods, keeping the newest decisions pending."""
        old = list(self._pending)
        self.delay_steps = n
        self._pending = deque(maxlen=max(n, 1))
        if n:
            fill = old[0] if old else self.u_prev_rad
            self._pending.extend(([fill] * max(n - len(old), 0) + old)[-n:])
        self._tick_index = np.arange(n + 1, dtype=float)
        self._stations = np.zeros(n + 1 + 3 * (self.cfg.mpc.prediction_horizon + 1))
        self._delay_curvature = np.zeros(n)

    @property
    def on_fallback_law(self) -> bool:
        """True while the monitor has the geometric law steer in place of the MPC or LQR (until
        the next :meth:`engage`)."""
        return self.monitor.fallback and self.model_based

    def _tell_monitor_the_prediction(self, step_s: float, delay_ticks: int) -> None:
        """The e_d the MPC's plan predicts ``monitor.prediction_ahead_s`` ahead, to the monitor."""
        n = self.cfg.mpc.prediction_horizon
        j = min(max(int(round(self.cfg.monitor.prediction_ahead_s / step_s)), 1), n)
        predicted = self.controller.predicted_lateral_error(j)
        if predicted is not None:
            self.monitor.predict(delay_ticks + int(round(j * step_s / self.period_s)), predicted)

    def front_wheel_bound(self, mass_kg: float, speed_mps: float) -> float:
        """The tightest of the actuator's, the output gate's lateral-acceleration bound and (if
        enabled) the rollover bound, rad of front wheel. The gate's is the controller's too: a
        plan through angles the gate then clips is not the path driven (the paper's steep lane
        change overshot by 0.23 m against the gate's clamp it did not know of)."""
        bound = min(self.actuator_bound_rad, self.gate.lateral_accel_bound(speed_mps) / self.ratio)
        if not self.cfg.limiter.enabled:
            return bound
        return min(bound, self.limiter.front_wheel_bound(mass_kg, speed_mps))

    # ------------------------------------------------------------------- step
    def measure(self, state: ChassisState, state_is_new: bool = True) -> TrackingErrors:
        """Tracking errors of this state against the path (advances the path progress);
        ``state_is_new`` False when no pose frame came since the last cycle: the error
        filter then predicts without measuring the same pose again (``ErrorStateFilter.coast``)."""
        if self.projector is None:
            raise RuntimeError("PathTracker.measure called before set_path")
        if not state_is_new and self.error_filter is not None and self._last_raw is not None:
            return self.error_filter.coast(self._last_raw, state.speed_mps)
        if self.error_filter is None:
            v_y = steady_state_lateral_velocity(self.params, self.mass_used_kg, state.speed_mps, state.yaw_rate_radps)
            return self.projector.errors(state.pos_x_m, state.pos_y_m, state.heading_rad,
                                         state.speed_mps, state.yaw_rate_radps, v_y)
        raw = self.projector.errors(state.pos_x_m, state.pos_y_m, state.heading_rad,
                                    state.speed_mps, state.yaw_rate_radps, 0.0)
        self._last_raw = raw
        return self.error_filter.update(raw, state.speed_mps, state.yaw_rate_radps, state.lat_accel_mps2)

    def step(self, state: ChassisState) -> tuple[SteerCommand, Diagnostics]:
        """One control cycle: :meth:`measure` then :meth:`control`. Requires ``set_path`` and ``engage``."""
        return self.control(state, self.measure(state))

    def control(self, state: ChassisState, err: TrackingErrors, inputs_fresh: bool = True,
                state_is_new: bool = True) -> tuple[SteerCommand, Diagnostics]:
        """One control cycle from this cycle's state and its tracking errors; ``inputs_fresh``
        False when the state is the last good one of stale inputs (the monitor waits);
        ``state_is_new`` False when no pose frame came since the last cycle (the state is the
        one already acted on): the MPC then follows its last plan instead of re-solving
        from it (``MpcController.planned_increment``), the steering as the plan foresaw."""
        mark = self._probe
        updated = self.observe(state)
        mark("estimator")
        mass = self.mass_used_kg
        speed = max(state.speed_mps, self.cfg.mpc.min_speed_mps)
        params = self.model_params(mass)
        model = self.model
        model.follow(mass, speed, params, self.cfg.mpc.model_rebuild_tolerance)
        on_fallback = self.on_fallback_law
        model_based = self.model_based and not on_fallback
        d = self.delay_steps if model_based else 0
        if model_based:
            ahead, step_curvature = self.curvature_ahead(err.station_m, speed, model.prediction_step_s)
        else:
            preview = err.station_m + speed * (self.fallback_law if on_fallback else self.controller).cfg.preview_s
            ahead, step_curvature = self.projector.path.curvature_at(np.array([preview])), None

        xi = self._xi
        xi[0], xi[1] = err.lateral_error_m, err.lateral_error_rate_mps
        xi[2], xi[3] = err.heading_error_rad, err.heading_error_rate_radps
        if d:  # the wheel will first see this cycle's decision after d periods
            xi[:NX] = model.propagate(xi[:NX], list(self._pending), speed * self._delay_curvature)
        xi[NX] = self.u_prev_rad
        mark("model_build")

        bound = self.front_wheel_bound(mass, speed)
        mark("compensator_limiter")
        planning = model_based and isinstance(self.controller, MpcController)
        if planning and not state_is_new and self._plan_age is not None:
            self._plan_age += 1
            res = self.controller.planned_increment(self._plan_age)
        elif on_fallback:
            self._plan_age = None
            res = self.fallback_law.solve(xi, model, ahead, Bounds(-bound, bound, self._fallback_du_max))
        else:
            res = self.controller.solve(xi, model, ahead, Bounds(-bound, bound, self.du_max_rad), step_curvature)
            self._plan_age = 0 if planning and res.ok else None
            if res.ok and self.monitor.cfg.enabled and isinstance(self.controller, MpcController):
                self._tell_monitor_the_prediction(model.prediction_step_s, d)
        fallback = not res.ok
        if fallback:                       # hold the previous decision (Autoware)
            self.fallbacks += 1
            du = 0.0
        else:
            du = res.du
        u = self.u_prev_rad + du

        delta_meas = state.steering_wheel_angle_rad / self.ratio
        u_f = self.compensator.update(self.u_prev_rad, delta_meas)
        request = self.ratio * (u + u_f)
        sw, acted = self.gate.apply(request, self.sw_prev_rad, state.speed_mps)
        front = sw / self.ratio
        if acted:                          # keep the model's u(k-1) what was really sent
            u = front - u_f if math.isfinite(u_f) else front
        if not math.isfinite(u):
            u = front
        self.u_prev_rad = u
        self.sw_prev_rad = sw
        if self.delay_steps and self.model_based:
            self._pending.append(u)              # on the fallback law too: the MPC resumes with them
        self.monitor.update(err.lateral_error_m, sw, state.steering_wheel_angle_rad, state.speed_mps, inputs_fresh)
        if self.learns_delay:
            self.delay_learner.update(sw, state.steering_wheel_angle_rad, inputs_fresh)
            self.adopt_learned_delay()

        diag = Diagnostics(
            lateral_error=err.lateral_error_m,
            heading_error=err.heading_error_rad,
            front_wheel_angle_cmd=front,
            compensation=u_f,
            mass_estimate=self.estimator.mass_kg,
            mass_variance=self.estimator.variance_kg2,
            mass_used=mass,
            mass_source=self.mass_source,
            understeer_gradient=params.understeer_gradient(mass),
            understeer_variance=self.understeer.variance,
            understeer_source=self.understeer_source,
            front_wheel_angle_limit=bound,
            speed=state.speed_mps,
            qp_status=res.status,
            qp_iterations=res.iterations,
            qp_stage=res.stage,
            solver_fallback=fallback,
            estimator_updated=updated,
            gate_activations=acted,
            monitor=self.monitor.reason or "",
            dead_time=self.delay_learner.dead_time_s,
            dead_time_std=self.delay_learner.dead_time_std_s,
            actuator_lag=self.delay_learner.lag_s,
            delay_propagation=self.delay_steps * self.period_s,
            delay_source=self.delay_source,
        )
        mark("compensator_limiter")
        return SteerCommand(sw, front), diag
