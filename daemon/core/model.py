"""Lateral dynamic error model (docs/design.md §1–2), rebuilt every cycle from mass and speed.

State x = [e_d (m), de_d (m/s), e_phi (rad), de_phi (rad/s)], input u = front-wheel angle
delta (rad, left positive), disturbance w = path yaw rate psi_dot_des = V_x * kappa (rad/s).
Cornering stiffness per axle Caf = 2 C_f, Car = 2 C_r (C_f, C_r per tyre, paper Table 2).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .params import VehicleParams

NX = 4          # error states
NXI = NX + 1    # augmented with the previous wheel angle u(k-1)


@dataclass(frozen=True, slots=True)
class LateralParams:
    """Mass-independent single-track parameters (SI)."""

    yaw_inertia_kgm2: float
    lf_m: float
    lr_m: float
    caf_npr: float   # front axle, 2 * C_f
    car_npr: float   # rear axle, 2 * C_r

    @classmethod
    def from_vehicle(cls, v: VehicleParams) -> "LateralParams":
        """From the vehicle's parameters (per-tyre stiffness doubled per axle)."""
        return cls(v.yaw_inertia_kgm2, v.cg_to_front_axle_m, v.cg_to_rear_axle_m,
                   2.0 * v.cornering_stiffness_front_npr, 2.0 * v.cornering_stiffness_rear_npr)

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    def with_stiffness_factors(self, front: float, rear: float) -> "LateralParams":
        """These parameters with each axle's cornering stiffness multiplied (the controller's
        model of tyres worked beyond their small-slip range)."""
        if front == 1.0 and rear == 1.0:
            return self
        return LateralParams(self.yaw_inertia_kgm2, self.lf_m, self.lr_m, front * self.caf_npr, rear * self.car_npr)

    def understeer_gradient(self, mass_kg: float) -> float:
        """K_us (rad per m/s^2): delta_ss = (L + K_us V^2) kappa; positive = understeer."""
        return mass_kg / self.wheelbase_m * (self.lr_m / self.caf_npr - self.lf_m / self.car_npr)

    def steady_state_lever_m(self, mass_kg: float, speed_mps: float) -> float:
        """delta_ss / kappa = L + K_us V^2 (m), at least 0.1 L (an oversteering vehicle near its
        critical speed must not give a zero or negative lever), with V at least 0.1 m/s.
        The wheel angle of steady cornering at lateral acceleration a_y is a_y * lever / V^2."""
        v2 = max(speed_mps, 0.1) ** 2
        return max(self.wheelbase_m + self.understeer_gradient(mass_kg) * v2, 0.1 * self.wheelbase_m)

    def with_yaw_inertia_for_mass(self, mass_ratio: float) -> "LateralParams":
        """These parameters with the yaw inertia times ``mass_ratio`` (mass in use over the
        nominal): a payload spread like the vehicle's own mass keeps m / I_z."""
        if mass_ratio == 1.0:
            return self
        return LateralParams(self.yaw_inertia_kgm2 * mass_ratio, self.lf_m, self.lr_m, self.caf_npr, self.car_npr)

    def steer_per_yaw_accel_s2(self) -> float:
        """J = I_z / L (1 / C_af + 1 / C_ar) (s^2): the steer angle per yaw acceleration of the
        single-track model (delta - L r / V = K_us a_y + J r', daemon/core/understeer.py)."""
        return self.yaw_inertia_kgm2 / self.wheelbase_m * (1.0 / self.caf_npr + 1.0 / self.car_npr)

    def with_learned_tyres(self, k_us: float, j_s2: float, mass_kg: float, max_factor: float = 3.0) -> "LateralParams":
        """These parameters with the axle stiffnesses that give ``k_us`` (rad per m/s^2) at
        ``mass_kg`` and ``j_s2`` (s^2) at this yaw inertia:
        1/C_af = (D + l_f S) / L, 1/C_ar = (l_r S - D) / L with D = K_us L / m, S = J L / I_z;
        each within [1/max_factor, max_factor] of its value here."""
        L = self.wheelbase_m
        d, s = k_us * L / mass_kg, j_s2 * L / self.yaw_inertia_kgm2

        def axle(inverse: float, base: float) -> float:
            lo, hi = base / max_factor, base * max_factor
            return hi if inverse <= 1.0 / hi else max(1.0 / inverse, lo)
        return LateralParams(self.yaw_inertia_kgm2, self.lf_m, self.lr_m,
                             axle((d + self.lf_m * s) / L, self.caf_npr), axle((self.lr_m * s - d) / L, self.car_npr))

def steady_state_lateral_velocity(p: LateralParams, mass_kg: float, speed_mps: float,
                                  yaw_rate_radps: float) -> float:
    """CG lateral velocity v_y (m/s) of steady cornering at yaw rate r (linear tyres).

    Rear axle force m V r l_f / L = -Car (v_y - l_r r) / V gives
    v_y = r (l_r - m l_f V^2 / (Car L)). Used in place of the unmeasured v_y.
    """
    return yaw_rate_radps * (p.lr_m - mass_kg * p.lf_m * speed_mps ** 2 / (p.car_npr * p.wheelbase_m))


def _continuous_entries(p: LateralParams, mass_kg: float, speed_mps: float) -> tuple:
    """The entries of (A, B, E) that are not 0 or 1: (a11, a12, a13, a31, a32, a33, b1, b3, e1, e3)."""
    m, v, iz = mass_kg, speed_mps, p.yaw_inertia_kgm2
    caf, car, lf, lr = p.caf_npr, p.car_npr, p.lf_m, p.lr_m
    moment = lf * caf - lr * car
    inertia = lf * lf * caf + lr * lr * car
    return (-(caf + car) / (m * v), (caf + car) / m, -moment / (m * v),
            -moment / (iz * v), moment / iz, -inertia / (iz * v),
            caf / m, lf * caf / iz, -moment / (m * v) - v, -inertia / (iz * v))


def continuous_error_model(p: LateralParams, mass_kg: float, speed_mps: float):
    """Continuous (A, B, E) of the error model at one mass and speed (Rajamani 2.5).

    Rows 0 and 2 of A are the integrators e_d' = de_d and e_phi' = de_phi.
    """
    a11, a12, a13, a31, a32, a33, b1, b3, e1, e3 = _continuous_entries(p, mass_kg, speed_mps)
    a = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, a11, a12, a13], [0.0, 0.0, 0.0, 1.0], [0.0, a31, a32, a33]])
    return a, np.array([0.0, b1, 0.0, b3]), np.array([0.0, e1, 0.0, e3])


def _bilinear_columns(entries: tuple, period_s: float) -> tuple:
    """Tustin A_d = (I - A T/2)^-1 (I + A T/2), B_d = (I - A T/2)^-1 B T, E_d likewise, as the
    six columns of [A_d, B_d, E_d] (tuples of 4).

    Closed form for this A (rows 0 and 2 integrators, column 0 zero): rows 0 and 2 of
    (I - A h) x = r give x0 = r0 + h x1 and x2 = r2 + h x3, which leaves a 2x2 system in
    (x1, x3). The same as ``scipy.signal.cont2discrete(..., method="bilinear")``
    (tests/test_model.py); the paper's B_d = B T is its first-order approximation.
    """
    a11, a12, a13, a31, a32, a33, b1, b3, e1, e3 = entries
    h = 0.5 * period_s
    p, q = 1.0 - h * a11, -h * (h * a12 + a13)          # [[p, q], [s, t]] [x1, x3] = [r1', r3']
    s, t = -h * a31, 1.0 - h * (a33 + h * a32)
    inv_det = 1.0 / (p * t - q * s)
    ha12, ha32 = h * a12, h * a32

    def solve(r0, r1, r2, r3):
        r1, r3 = r1 + ha12 * r2, r3 + ha32 * r2
        x1 = (t * r1 - q * r3) * inv_det
        x3 = (p * r3 - s * r1) * inv_det
        return (r0 + h * x1, x1, r2 + h * x3, x3)

    T = period_s
    return (solve(1.0, 0.0, 0.0, 0.0), solve(h, 1.0 + h * a11, 0.0, h * a31), solve(0.0, ha12, 1.0, ha32),
            solve(0.0, h * a13, h, 1.0 + h * a33), solve(0.0, b1 * T, 0.0, b3 * T), solve(0.0, e1 * T, 0.0, e3 * T))


def steady_state_cornering(a: np.ndarray, b: np.ndarray, e: np.ndarray, speed_mps: float,
                           curvature_1pm: np.ndarray):
    """Equilibrium of the continuous model on constant curvature with e_d = 0.

    Solves rows 2 and 4 of ``A x + B delta + E V kappa = 0`` for (e_phi, delta) with
    e_d = de_d = de_phi = 0 (a 2x2 system, by Cramer's rule). Returns arrays
    ``(e_phi_ss, delta_ss)`` of the curvatures' shape: e_phi_ss is minus the steady
    sideslip, delta_ss the feedforward wheel angle (L + K_us V^2) kappa.
    """
    return _steady_state(float(a[1, 2]), float(a[3, 2]), float(b[1]), float(b[3]), float(e[1]), float(e[3]),
                         speed_mps, curvature_1pm)


def _steady_state(a12, a32, b1, b3, e1, e3, speed_mps, curvature_1pm):
    det = a12 * b3 - b1 * a32
    v_kappa = speed_mps * np.asarray(curvature_1pm, dtype=float)
    return (-(b3 * e1 - b1 * e3) / det) * v_kappa, (-(a12 * e3 - a32 * e1) / det) * v_kappa


_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
           10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_PADE13_THETA = 5.371920351148152       # Higham (2005): the [13/13] approximant's bound on ||A||_1


# the [13/13] approximant's U = A (A6 (b13 A6 + b11 A4 + b9 A2) + b7 A6 + b5 A4 + b3 A2 + b1 I) and
# V = A6 (b12 A6 + b10 A4 + b8 A2) + b6 A6 + b4 A4 + b2 A2 + b0 I: the four sums of powers at once
_PADE13_SUMS = np.array([[_PADE13[9], _PADE13[11], _PADE13[13]], [_PADE13[8], _PADE13[10], _PADE13[12]],
                         [_PADE13[3], _PADE13[5], _PADE13[7]], [_PADE13[2], _PADE13[4], _PADE13[6]]])
_PADE13_IDENTITY = np.array([[0.0], [0.0], [_PADE13[1]], [_PADE13[0]]])


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential: the [13/13] Pade approximant with scaling and squaring (Higham 2005,
    the algorithm of ``scipy.linalg.expm``; checked against it in tests/test_horizon.py). Six
    products (the four sums of A2, A4, A6 as one) and one solve for the prediction step's
    generator (||G h||_1 of about 10: one or two squarings)."""
    n = m.shape[0]
    norm = float(np.abs(m).sum(axis=0).max())
    squarings = max(0, int(math.ceil(math.log2(norm / _PADE13_THETA)))) if norm > _PADE13_THETA else 0
    a = m * (0.5 ** squarings) if squarings else m
    powers = np.empty((3, n, n))                       # A2, A4, A6
    np.matmul(a, a, out=powers[0])
    np.matmul(powers[0], powers[0], out=powers[1])
    np.matmul(powers[1], powers[0], out=powers[2])
    sums = (_PADE13_SUMS @ powers.reshape(3, n * n)).reshape(4, n, n)
    sums.reshape(4, n * n)[:, :: n + 1] += _PADE13_IDENTITY
    high = powers[2] @ sums[:2]
    high += sums[2:]
    u = a @ high[0]
    v = high[1]
    out = np.linalg.solve(v - u, v + u)
    for _ in range(squarings):
        out = out @ out
    return out


def ramp_incremental_model(a: np.ndarray, b: np.ndarray, e: np.ndarray, step_s: float):
    """The incremental model over one prediction step of ``step_s`` with the wheel angle
    ramping linearly over the step (its rate du / step_s held), the path yaw rate held:
    (A_k 5x5, B_k 5, C_k 5) with xi(j+1) = A_k xi(j) + B_k du(j) + C_k w(j), xi = [x; u].

    Exact (no approximation of the continuous model): the exponential of the augmented
    generator [[A, B, 0, E], [0, 0, 1/h, 0], [0 ...]] over h, i.e. d/dt [x; u] = [A x + B u
    + E w; du / h]. With step_s = the control period this is the 10 ms model's exact
    counterpart (the control-period model, :func:`_bilinear_columns`, is Tustin's)."""
    h = float(step_s)
    g = np.zeros((NXI + 2, NXI + 2))
    g[:NX, :NX] = a
    g[:NX, NX] = b
    g[NX, NXI] = 1.0 / h                 # du over the step, as a rate
    g[:NX, NXI + 1] = e
    phi = expm(g * h)
    return phi[:NXI, :NXI], phi[:NXI, NXI], phi[:NXI, NXI + 1]        # views of this call's own array


def power_sequence(a: np.ndarray, m: np.ndarray, n: int) -> np.ndarray:
    """``[A^0 M, A^1 M, ..., A^(n-1) M]`` as an (n, rows, cols) array (a view), by doubling.

    A, A^2, A^4, ... applied to ever longer blocks: ceil(log2 n) products instead of n,
    each written into its place in one column-major buffer (the blocks side by side).
    """
    rows, cols = m.shape
    x = np.empty((rows, cols * n), order="F")
    x[:, :cols] = m
    power, k = a, 1
    while k < n:                                  # x[:, :k cols] = [A^0 M, ..., A^(k-1) M]
        w = min(k, n - k)
        np.matmul(power, x[:, : w * cols], out=x[:, k * cols:(k + w) * cols])
        k += w
        if k < n:
            power = power @ power
    return x.reshape(rows, cols, n, order="F").transpose(2, 0, 1)


_BUILDS = itertools.count(1)      # ErrorModel.version: a build's number over every instance (the MPC keys on it)


def _floats(values) -> list:
    """A sequence (list, tuple or 1-D array) as Python floats."""
    return values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]


class ErrorModel:
    """The error model at this cycle's (mass, speed): continuous, discrete and augmented.

    Built once per cycle by the tracker and shared by the delay propagation and the
    lateral controller, so nothing is discretised twice. ``ad``, ``bd``, ``ed`` are views
    into ``ak``, ``ck``; every build makes new arrays (nothing held from an earlier cycle
    changes). The continuous ``a``, ``b``, ``e`` are made on demand (tests, diagnostics).

    ``ak``, ``bk``, ``ck`` step one control period (Tustin; the delay propagation and LQR);
    ``pak``, ``pbk``, ``pck`` one prediction step of ``prediction_step_s`` (the MPC's
    horizon), by :func:`ramp_incremental_model`; the same arrays as ``ak``.. when the
    prediction step is the control period.

    :meth:`follow` rebuilds only when the model has moved: the matrices are those of the
    last build (``built_mass_kg``, ``built_speed_mps``, ``version`` numbers the build),
    while ``mass_kg``, ``speed_mps`` and the steady-cornering reference are this cycle's.
    """

    def __init__(self, params: LateralParams, period_s: float, prediction_step_s: float | None = None):
        self.params = params              # the configured parameters
        self.built_params = params        # those of the last build (the learned K_us may differ)
        self.period_s = period_s
        step = period_s if not prediction_step_s else float(prediction_step_s)
        self.prediction_step_s = period_s if abs(step - period_s) < 1e-12 else step
        self.pak = self.pbk = self.pck = None
        self.mass_kg = float("nan")
        self.speed_mps = float("nan")
        self.built_mass_kg = float("nan")
        self.built_speed_mps = float("nan")
        self.version = 0                  # this build's number, unique over every ErrorModel (0: none yet)
        self._entries: tuple | None = None          # this cycle's continuous entries
        self._built_entries: tuple | None = None    # those the matrices were built from
        self._columns: tuple | None = None
        self.ad = self.bd = self.ed = None
        self.ak = self.bk = self.ck = None

    def build(self, mass_kg: float, speed_mps: float, params: LateralParams | None = None) -> "ErrorModel":
        """The model at this mass (kg) and speed (m/s), with ``params`` in place of the configured ones."""
        params = params or self.params
        return self._build(params, float(mass_kg), float(speed_mps),
                           _continuous_entries(params, float(mass_kg), float(speed_mps)))

    def follow(self, mass_kg: float, speed_mps: float, params: LateralParams | None, tolerance: float) -> bool:
        """This cycle's model: rebuilt (True) when any entry of the continuous (A, B, E) has
        moved by more than ``tolerance`` (relative) from the last build's, or on the first
        call, or with ``tolerance`` 0; else (False) the last build's matrices stay and only
        this cycle's mass, speed and steady-cornering reference are taken. A relative change
        of an entry is what a change of 1/V, 1/m or a stiffness makes, so one tolerance
        bounds them all; e1 = a13 - V is judged by a13 and V (``mpc.model_rebuild_tolerance``;
        its effect on the command is measured in docs/performance.md)."""
        params = params or self.params
        mass, speed = float(mass_kg), float(speed_mps)
        entries = _continuous_entries(params, mass, speed)
        old = self._built_entries
        # e1 = a13 - V can near 0 where its two terms cancel: checked as a13 and V instead
        if (old is None or tolerance <= 0.0 or abs(speed - self.built_speed_mps) > tolerance * self.built_speed_mps
                or any(abs(n - o) > tolerance * abs(o) for n, o in zip(entries[:8], old[:8]))):
            self._build(params, mass, speed, entries)
            return True
        self.mass_kg, self.speed_mps, self._entries = mass, speed, entries
        return False

    def _build(self, params: LateralParams, mass: float, speed: float, entries: tuple) -> "ErrorModel":
        self.mass_kg, self.speed_mps = mass, speed
        self.built_mass_kg, self.built_speed_mps = mass, speed
        self.built_params = params
        self._entries = self._built_entries = entries
        self.version = next(_BUILDS)
        c0, c1, c2, c3, bd, ed = self._columns = _bilinear_columns(entries, self.period_s)
        # incremental model xi = [x; u(k-1)], input du:
        # xi(k+1) = [[A_d, B_d], [0, 1]] xi + [B_d; 1] du + [E_d; 0] psi_dot_des
        self.ak = np.array([[c0[i], c1[i], c2[i], c3[i], bd[i]] for i in range(NX)] + [[0.0, 0.0, 0.0, 0.0, 1.0]])
        self.bk = np.array(bd + (1.0,))
        self.ck = np.array(ed + (0.0,))
        self.ad, self.bd, self.ed = self.ak[:NX, :NX], self.ak[:NX, NX], self.ck[:NX]
        if self.prediction_step_s == self.period_s:
            self.pak, self.pbk, self.pck = self.ak, self.bk, self.ck
        else:
            a11, a12, a13, a31, a32, a33, b1, b3, e1, e3 = entries
            a = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, a11, a12, a13], [0.0, 0.0, 0.0, 1.0], [0.0, a31, a32, a33]])
            self.pak, self.pbk, self.pck = ramp_incremental_model(a, np.array([0.0, b1, 0.0, b3]),
                                                                  np.array([0.0, e1, 0.0, e3]), self.prediction_step_s)
        return self

    @property
    def a(self) -> np.ndarray:
        """The continuous A the matrices were built from (likewise ``b``, ``e``)."""
        return continuous_error_model(self.built_params, self.built_mass_kg, self.built_speed_mps)[0]

    @property
    def b(self) -> np.ndarray:
        return continuous_error_model(self.built_params, self.built_mass_kg, self.built_speed_mps)[1]

    @property
    def e(self) -> np.ndarray:
        return continuous_error_model(self.built_params, self.built_mass_kg, self.built_speed_mps)[2]

    def steady_state_cornering(self, curvature_1pm: np.ndarray):
        """:func:`steady_state_cornering` at this cycle's mass, speed and parameters (not the
        last build's: the reference is cheap, the matrices are what a rebuild costs)."""
        _, a12, _, _, a32, _, b1, b3, e1, e3 = self._entries
        return _steady_state(a12, a32, b1, b3, e1, e3, self.speed_mps, curvature_1pm)

    def propagate(self, x, wheel_angles, path_yaw_rates) -> np.ndarray:
        """Error state after applying ``wheel_angles[i]`` (rad) with path yaw rate ``[i]``, in order:
        x <- A_d x + B_d u_i + E_d w_i, stepped in Python floats (for a few steps of a
        4-state model that is cheaper than numpy calls)."""
        (a00, a10, a20, a30), (a01, a11, a21, a31), (a02, a12, a22, a32), (a03, a13, a23, a33), \
            (b0, b1, b2, b3), (e0, e1, e2, e3) = self._columns          # a_ij: row i, column j of A_d
        x0, x1, x2, x3 = _floats(x)
        for u, w in zip(_floats(wheel_angles), _floats(path_yaw_rates)):
            x0, x1, x2, x3 = (a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * u + e0 * w,
                              a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * u + e1 * w,
                              a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * u + e2 * w,
                              a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * u + e3 * w)
        return np.array((x0, x1, x2, x3))
