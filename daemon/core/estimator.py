"""Online vehicle-mass estimation (paper 3.1, docs/design.md §5).

Longitudinal regression per sample (small grade; the accelerometer reads dV/dt + g alpha):

    y   = T_tq G eta / r - 0.5 C_d A rho V^2 - m_rot(G) a_x      (N; G = i_0 i_g from CAN)
    phi = a_x + g f                                              (m/s^2)
    y   = m phi + residual

m_rot(G) = (J_wheels + J_motor G^2) / r^2 is the apparent mass of the rotating parts;
without it the estimate converges to m + m_rot (2-3 % high). Every excited sample
(one per 10 ms cycle) is one update:

    gamma = y - phi m;  w = 1 if |gamma| <= h else h/|gamma|  (MFFRLS; w = 1 for plain RLS)
    K = P phi / (lambda + phi P phi);  m += K w gamma;  P = (1 - K w phi) P / lambda

The baseline "rls" keeps the forgetting factor and drops the M-estimation weight, so a
comparison isolates what Huber weighting does. Beyond the paper: updates only while the
data excite the model (drive torque, no brake, moving, gear engaged, small steering,
a_x + g f above a threshold), P clamped to its prior value (no wind-up), the estimate
clamped to [mass_min_kg, mass_max_kg], a non-finite sample skipped and a non-finite
state reset to the prior. Variance = residual_std_n^2 * P (kg^2).

Update rate, measured (tests/test_estimator.py, synthetic 20 s drive, 5 % gross
outliers): the paper's lambda = 0.98 is a 0.5 s memory per 10 ms sample (max error
after 10 s 1.8 %); lambda = 0.998 per sample (5 s memory, = 0.98 per 100 ms) gave
0.3 % clean and 0.14 % with outliers (plain RLS 4.4 %). Averaging 10 samples into one
update at lambda = 0.98 was as good clean but worse with outliers (0.5 %): a block
mean smears an outlier into good data before Huber can weigh it. Default: 0.998.
"""

from __future__ import annotations

import math
from collections import deque

from .params import EstimatorParams, VehicleParams
from .types import ChassisState

GRAVITY_MPS2 = 9.80665
MEDIAN_WINDOW = 5           # samples of the joint estimator's spike filter
JERK_WINDOW_S = 0.1         # s over which the joint estimator judges phi's rate
MAX_GROUPS = 24             # groups of phi the joint estimator keeps
BLOCK_S = 0.5               # s of consecutive samples the joint estimator averages into one block
GAP_SAMPLES = 3             # refused samples in a row that make a gap for the joint estimator (fewer: skipped)


class MassEstimator:
    """Recursive mass estimate; ``update`` once per control cycle with that cycle's inputs."""

    def __init__(self, vehicle: VehicleParams, cfg: EstimatorParams, prior_mass_kg: float):
        self.vehicle = vehicle
        self.cfg = cfg
        self.robust = cfg.method != "rls"
        self.prior_mass_kg = float(prior_mass_kg)
        self._noise_var = cfg.residual_std_n ** 2
        self._p_max = cfg.initial_variance_kg2 / self._noise_var
        self.mass_kg = self.prior_mass_kg
        self.p = self._p_max
        self.updates = 0
        self.last_weight = 1.0
        self._excited_run = 0              # consecutive excited samples so far

    @property
    def variance_kg2(self) -> float:
        return self._noise_var * self.p

    @property
    def confident(self) -> bool:
        """True once the variance is below ``confident_variance_kg2``."""
        return self.variance_kg2 <= self.cfg.confident_variance_kg2

    def restore(self, mass_kg: float, variance_kg2: float) -> None:
        """Start from a persisted estimate: clamped to the physical range, its variance within
        [restore_variance_kg2, prior] (docs/interfaces.md §5: a starting point, not a certainty; a
        variance of 0 would freeze the estimator)."""
        v = self.vehicle
        self.mass_kg = min(max(float(mass_kg), v.mass_min_kg), v.mass_max_kg)
        floor = min(self.cfg.restore_variance_kg2, self._p_max * self._noise_var)
        self.p = min(max(float(variance_kg2), floor) / self._noise_var, self._p_max)

    def reset(self) -> None:
        self.mass_kg = self.prior_mass_kg
        self.p = self._p_max

    # the road load: the scalar methods take the config's (see MassRoadLoadEstimator)
    road_load_extra_n = 0.0
    road_load_variance_n2 = 0.0
    road_load_confident = False

    @property
    def road_load_n(self) -> float:
        """The rolling-type road load at the estimated mass (N): m g f + the learned extra."""
        return self.mass_kg * GRAVITY_MPS2 * self.vehicle.rolling_resistance + self.road_load_extra_n

    @staticmethod
    def inputs_finite(s: ChassisState) -> bool:
        """True when every signal the regression and its gates read is finite."""
        return (math.isfinite(s.motor_torque_nm) and math.isfinite(s.long_accel_mps2)
                and math.isfinite(s.speed_mps) and math.isfinite(s.gear_ratio)
                and math.isfinite(s.lat_accel_mps2) and math.isfinite(s.yaw_rate_radps))

    def longitudinal_model_holds(self, s: ChassisState) -> bool:
        """The gates every method shares: no brake, a gear, moving, straight enough (steering,
        lateral acceleration, yaw rate), a plausible longitudinal acceleration."""
        c = self.cfg
        return (not s.brake_active
                and s.gear_ratio > 0.0
                and s.speed_mps >= c.min_speed_mps
                and abs(s.steering_wheel_angle_rad) <= c.max_steering_wheel_angle_rad
                and abs(s.lat_accel_mps2) <= c.max_lat_accel_mps2
                and abs(s.yaw_rate_radps) <= c.max_yaw_rate_radps
                and abs(s.long_accel_mps2) <= c.max_long_accel_mps2)

    def excited(self, s: ChassisState) -> bool:
        """True when this sample may enter the regression (the model holds and is excited)."""
        c, v = self.cfg, self.vehicle
        return (self.longitudinal_model_holds(s)
                and s.motor_torque_nm >= c.min_drive_torque_nm
                and s.long_accel_mps2 + GRAVITY_MPS2 * v.rolling_resistance >= c.min_excitation_mps2)

    def regression_sample(self, s: ChassisState) -> tuple[float, float]:
        """(y in N, phi in m/s^2) of one sample. The drive force is T G eta / r, and T G / (eta r)
        while the motor regenerates (T < 0: the power flows back through the driveline). The
        rotating parts take m_rot dV/dt, and the
        accelerometer reads dV/dt + g sin(grade): the grade from the INS pitch (nose down
        positive, so uphill is a negative pitch) comes off it there (at +4 % with m_rot 80 kg,
        31 N, 1 % of the force at 0.8 m/s^2)."""
        v = self.vehicle
        r = v.wheel_radius_m
        g = s.gear_ratio
        m_rot = (v.wheel_inertia_total_kgm2 + v.motor_inertia_kgm2 * g * g) / (r * r)
        pitch = s.pitch_rad if math.isfinite(s.pitch_rad) and abs(s.pitch_rad) <= 0.5 else 0.0
        dv_dt = s.long_accel_mps2 + GRAVITY_MPS2 * math.sin(pitch)
        torque = s.motor_torque_nm
        drive = (torque * g * v.driveline_efficiency / r if torque >= 0.0
                 else torque * g / (v.driveline_efficiency * r))     # regenerating: the losses on the wheels' side
        y = (drive
             - 0.5 * v.drag_coefficient * v.frontal_area_m2 * v.air_density_kgpm3 * s.speed_mps ** 2
             - m_rot * dv_dt)
        phi = s.long_accel_mps2 + GRAVITY_MPS2 * v.rolling_resistance
        return y, phi

    def update(self, s: ChassisState) -> bool:
        """Feed one cycle; returns True when an RLS update was made."""
        if not self.inputs_finite(s):
            self._excited_run = 0
            return False
        if not self.excited(s):
            self._excited_run = 0
            return False
        self._excited_run += 1
        if self._excited_run < self.cfg.min_excited_samples:
            return False
        self._rls(*self.regression_sample(s))
        return True

    def _rls(self, y: float, phi: float) -> None:
        lam = self.cfg.forgetting_factor
        gamma = y - phi * self.mass_kg
        h = self.cfg.huber_threshold_n
        w = 1.0 if (not self.robust or abs(gamma) <= h) else h / abs(gamma)
        k = self.p * phi / (lam + phi * self.p * phi)
        step = self.cfg.max_step_kg
        mass = self.mass_kg + min(max(k * w * gamma, -step), step)
        p = (1.0 - k * w * phi) * self.p / lam
        if not (math.isfinite(mass) and math.isfinite(p)):
            self.reset()
            return
        v = self.vehicle
        self.mass_kg = min(max(mass, v.mass_min_kg), v.mass_max_kg)
        self.p = min(max(p, 0.0), self._p_max)
        self.last_weight = w
        self.updates += 1


class MassRoadLoadEstimator(MassEstimator):
    """Mass and road load together (method ``joint``, beyond the paper: issue 22; after Vahidi
    et al. 2005, who estimate mass and grade together): theta = [m, dF] in

        y = m phi + dF,    phi = a_x + g f  (y and phi as above),

    dF (N) the road load the config does not know: rolling resistance off the config's f, the
    grade the pitch misses, a headwind. The prior is theta0 = [prior mass, 0] with stds
    sqrt(initial_variance_kg2) and ``road_load_initial_std_n``. The two separate only where
    phi differs: pulling, cruising (phi ~ g f: y is the road load), coasting (no torque,
    no brake: phi < 0) and regenerating (negative torque, no service brake: an electric van
    holding its speed down a hill) each pin a different line of theta. So beside the driving
    samples the scalar methods take, this one takes cruising, coasting and regenerating ones
    (any motor torque, no brake; the same speed, steering and acceleration gates). Only the
    service brake's force is unknown (the contract carries BrakeActive, not the force).

    What separates them is phi's variation, and most of phi's variation within a steady pull
    is the accelerometer's noise, which y does not share: fed sample by sample, least squares
    learns a slope of 0 from it (errors in variables: the mass 8 % low after 6 s of a
    0.8 m/s^2 pull; at constant speed with outliers 11 % low). So it is a grouping estimator
    (Wald, Bartlett): the regression runs over the means of groups of samples, not the
    samples, and the groups are made by time, which the noise does not choose (grouping the
    samples by their own phi did: the noise's excursions made a group of their own, 0.03 m/s^2
    off with the same y, and the mass ran to its bound at constant speed).

    - y and phi pass a median of 5 samples (spikes) and a common low-pass
      (``road_load_prefilter_hz``), both restarted after a gap (:data:`GAP_SAMPLES` refused
      samples in a row: a lone refused one, a brake flag's or a steering spike, is
      skipped; with 1 % spikes every one of them cut the cruise's blocks short); no sample while the filtered
      phi moves faster than ``road_load_max_jerk_mps3`` (a transient: the wheels, the tyres
      and the filters are not quasi-static);
    - consecutive samples make a block of :data:`BLOCK_S` (sums of w, w phi, w y; w Huber's
      weight of the sample's residual against the current theta, the threshold widened by the
      prediction's std: sqrt(h^2 + var(m phi + dF)), so the prior's ignorance is not an outlier); a block cut short by a gap or a transient counts if it
      holds ``road_load_min_group_s`` of samples. A finished block joins the group whose mean
      phi is nearest to its own within ``road_load_group_mps2``, or starts one. A steady
      cruise, pull or coast is one group however long; the means of the same samples, phi and
      y summed alike, keep the linear relation exactly, and a group's noise averages out: the
      slope comes from the steps between groups, not from the noise within one. At most
      :data:`MAX_GROUPS` are kept (the lightest goes);
    - weighted least squares over the groups, regularised by the prior (never forgotten, so
      no wind-up and no clamp): theta = (R0 + R)^-1 (R0 theta0 + b), R = sum W v v^T, b =
      sum W y_g v, v = (phi_g, 1); every group's sums decay by ``joint_forgetting_factor``
      per sample (50 s: the steps that separate mass and road load are rare; the scalar
      methods' ``forgetting_factor`` is 5 s). One factor for both parameters: Vahidi's factor
      per parameter rescales stored data's regressors in this form and tilted old pulls into
      a drifting mass.

    The mass's variance is its marginal one: until phi has varied, a road load nobody knows
    leaves the mass uncertain (std ~ road_load_initial_std_n / phi) and the MPC keeps the
    nominal mass. ``max_step_kg`` bounds the reported mass's change per accepted sample on its
    way to the solution (solved at each block's end)."""

    def __init__(self, vehicle: VehicleParams, cfg: EstimatorParams, prior_mass_kg: float, period_s: float = 0.01):
        super().__init__(vehicle, cfg, prior_mass_kg)
        self.robust = True
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.road_load_prefilter_hz * period_s)
        self._raw: deque[tuple[float, float]] = deque(maxlen=MEDIAN_WINDOW)
        n = max(int(round(JERK_WINDOW_S / period_s)), 1)
        self._recent_phi: deque[float] = deque(maxlen=n + 1)
        self._jerk_window_s = n * period_s
        self._min_group = max(int(round(cfg.road_load_min_group_s / period_s)), 1)
        self._block_samples = max(int(round(BLOCK_S / period_s)), self._min_group)
        self._set_prior(self.prior_mass_kg, self._p_max)

    def _set_prior(self, mass_kg: float, p_mass: float) -> None:
        """The prior (R0, theta0) and no data."""
        self._r0 = (1.0 / p_mass, 1.0 / (self.cfg.road_load_initial_std_n ** 2 / self._noise_var))
        self._theta0 = (mass_kg, 0.0)
        self._groups: list[list[float]] = []     # [sum w, sum w phi, sum w y] per group of phi
        self._block = [0.0, 0.0, 0.0, 0]         # the open block: sum w, sum w phi, sum w y, samples
        self._undecayed = 0                      # samples learned since the groups last decayed
        self._filtered: tuple[float, float] | None = None
        self._raw.clear()
        self._recent_phi.clear()
        self._excited_run = 0
        self._refused_run = 0
        self.mass_kg, self.road_load_extra_n = mass_kg, 0.0
        self._solve(move=False)

    @property
    def groups(self) -> list[tuple[float, float, float]]:
        """(weight, mean phi m/s^2, mean y N) of each group: what the regression saw at the last
        block's end (the weights decay there, by every sample learned since)."""
        return [(g[0], g[1] / g[0], g[2] / g[0]) for g in self._groups if g[0] > 0.0]

    def _solve(self, move: bool = True) -> None:
        """theta and P from the prior and the groups that count."""
        rmm, rmf, rff = self._r0[0], 0.0, self._r0[1]
        bm, bf = self._r0[0] * self._theta0[0], self._r0[1] * self._theta0[1]
        for sw, swphi, swy in self._groups:
            if sw > 0.0:
                phi, y = swphi / sw, swy / sw
                rmm += sw * phi * phi
                rmf += sw * phi
                rff += sw
                bm += sw * y * phi
                bf += sw * y
        det = rmm * rff - rmf * rmf
        if not (math.isfinite(det) and det > 0.0 and math.isfinite(bm) and math.isfinite(bf)):
            self.reset()
            return
        mass = (rff * bm - rmf * bf) / det
        extra = (rmm * bf - rmf * bm) / det
        self.p, self._pmf, self._pff = rff / det, -rmf / det, rmm / det
        v, c = self.vehicle, self.cfg
        self._solution_kg = min(max(mass, v.mass_min_kg), v.mass_max_kg)
        if not move:
            self.mass_kg = self._solution_kg
        self.road_load_extra_n = min(max(extra, -c.road_load_range_n), c.road_load_range_n)

    def _approach(self) -> None:
        """The reported mass moves towards the solution by at most ``max_step_kg`` per sample."""
        step = self.cfg.max_step_kg
        self.mass_kg += min(max(self._solution_kg - self.mass_kg, -step), step)

    @property
    def road_load_variance_n2(self) -> float:
        return self._noise_var * self._pff

    @property
    def road_load_confident(self) -> bool:
        """True once the road load's std is below ``road_load_confident_std_n``."""
        return self.road_load_variance_n2 <= self.cfg.road_load_confident_std_n ** 2

    def restore(self, mass_kg: float, variance_kg2: float) -> None:
        """As the mass alone (clamped, the variance floored) as the prior; the road load starts
        from its own prior (it is the road's, and a new drive may be on another)."""
        super().restore(mass_kg, variance_kg2)
        self._set_prior(self.mass_kg, self.p)

    def reset(self) -> None:
        self._set_prior(self.prior_mass_kg, self._p_max)

    def excited(self, s: ChassisState) -> bool:
        """The scalar gate without its drive-torque and excitation floors: pulling, cruising,
        coasting and regenerating all inform theta; the service brake (its force unknown) does not."""
        return self.longitudinal_model_holds(s)

    def update(self, s: ChassisState) -> bool:
        if not (self.inputs_finite(s) and math.isfinite(s.pitch_rad) and self.excited(s)):
            self._refused_run += 1
            if self._refused_run < GAP_SAMPLES:
                return False                  # one refused sample (a spike in a gated signal) is skipped, not a gap
            self._close_block()
            self._excited_run, self._filtered = 0, None
            self._raw.clear()
            self._recent_phi.clear()
            return False
        self._refused_run = 0
        y, phi = self.regression_sample(s)
        self._raw.append((y, phi))
        if len(self._raw) < self._raw.maxlen:
            return False                                   # the median's window fills first
        y = sorted(r[0] for r in self._raw)[MEDIAN_WINDOW // 2]
        phi = sorted(r[1] for r in self._raw)[MEDIAN_WINDOW // 2]
        if self._filtered is None:
            self._filtered = (y, phi)
        else:
            a, (fy, fphi) = self._alpha, self._filtered
            self._filtered = (fy + a * (y - fy), fphi + a * (phi - fphi))
        self._excited_run += 1
        self._recent_phi.append(self._filtered[1])
        if self._excited_run < self.cfg.min_excited_samples:
            return False                                   # the low-pass settles
        if (len(self._recent_phi) == self._recent_phi.maxlen and abs(self._recent_phi[-1] - self._recent_phi[0])
                > self.cfg.road_load_max_jerk_mps3 * self._jerk_window_s):
            self._close_block()
            return False                                   # a transient: the quasi-static model does not hold
        self._learn(*self._filtered)
        return True

    def _learn(self, y: float, phi: float) -> None:
        c = self.cfg
        gamma = y - phi * self.mass_kg - self.road_load_extra_n
        # Huber's threshold widened by the prediction's own std (N): while theta is still the
        # prior's, the residual is mostly what nobody knows yet, not an outlier (a downhill
        # cruise's road load, 345 N off the prior line, was weighed 0.43 with the bare threshold)
        spread = phi * phi * self.p + 2.0 * phi * self._pmf + self._pff       # var(m phi + dF) / noise var
        h = math.sqrt(c.huber_threshold_n ** 2 + self._noise_var * max(spread, 0.0))
        w = 1.0 if abs(gamma) <= h else h / abs(gamma)
        self._undecayed += 1                               # the groups' decay, applied at the block's end
        blk = self._block
        blk[0] += w
        blk[1] += w * phi
        blk[2] += w * y
        blk[3] += 1
        if blk[3] >= self._block_samples:
            self._close_block()
        self._approach()
        self.last_weight = w
        self.updates += 1

    def _close_block(self) -> None:
        """The open block joins its group (if it holds ``road_load_min_group_s`` of samples)
        and the estimate is solved again."""
        sw, swphi, swy, n = self._block
        self._block = [0.0, 0.0, 0.0, 0]
        if self._undecayed:                                # every learned sample since: lambda each
            f = self.cfg.joint_forgetting_factor ** self._undecayed
            for g in self._groups:
                g[0] *= f
                g[1] *= f
                g[2] *= f
            self._undecayed = 0
        if n < self._min_group or sw <= 0.0:
            return
        phi = swphi / sw
        nearest, gap = None, self.cfg.road_load_group_mps2
        for g in self._groups:
            d = abs(g[1] / g[0] - phi) if g[0] > 0.0 else math.inf
            if d <= gap:
                nearest, gap = g, d
        if nearest is None:
            if len(self._groups) >= MAX_GROUPS:
                self._groups.remove(min(self._groups, key=lambda g: g[0]))
            nearest = [0.0, 0.0, 0.0]
            self._groups.append(nearest)
        nearest[0] += sw
        nearest[1] += swphi
        nearest[2] += swy
        self._solve()


def make_mass_estimator(vehicle: VehicleParams, cfg: EstimatorParams, prior_mass_kg: float,
                        period_s: float = 0.01) -> MassEstimator:
    """The estimator ``cfg.method`` names: ``joint`` (mass and road load), ``mffrls`` (the
    paper's) or ``rls`` (the plain baseline); one ``update`` per ``period_s``."""
    if cfg.method == "joint":
        return MassRoadLoadEstimator(vehicle, cfg, prior_mass_kg, period_s)
    return MassEstimator(vehicle, cfg, prior_mass_kg)
