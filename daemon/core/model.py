"""Lateral dynamic error model (DESIGN.md §1–2), rebuilt every cycle from mass and speed.

State x = [e_d (m), de_d (m/s), e_phi (rad), de_phi (rad/s)], input u = front-wheel angle
delta (rad, left positive), disturbance w = path yaw rate psi_dot_des = V_x * kappa (rad/s).
Cornering stiffness per axle Caf = 2 C_f, Car = 2 C_r (C_f, C_r per tyre, paper Table 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    def from_vehicle(cls, v) -> "LateralParams":
        """From a :class:`daemon.config.VehicleConfig`."""
        return cls(v.yaw_inertia_kgm2, v.cg_to_front_axle_m, v.cg_to_rear_axle_m,
                   2.0 * v.cornering_stiffness_front_npr, 2.0 * v.cornering_stiffness_rear_npr)

    @property
    def wheelbase_m(self) -> float:
        return self.lf_m + self.lr_m

    def understeer_gradient(self, mass_kg: float) -> float:
        """K_us (rad per m/s^2): delta_ss = (L + K_us V^2) kappa; positive = understeer."""
        return mass_kg / self.wheelbase_m * (self.lr_m / self.caf_npr - self.lf_m / self.car_npr)


def steady_state_lateral_velocity(p: LateralParams, mass_kg: float, speed_mps: float,
                                  yaw_rate_radps: float) -> float:
    """CG lateral velocity v_y (m/s) of steady cornering at yaw rate r (linear tyres).

    Rear axle force m V r l_f / L = -Car (v_y - l_r r) / V gives
    v_y = r (l_r - m l_f V^2 / (Car L)). Used in place of the unmeasured v_y.
    """
    return yaw_rate_radps * (p.lr_m - mass_kg * p.lf_m * speed_mps ** 2 / (p.car_npr * p.wheelbase_m))


def continuous_error_model(p: LateralParams, mass_kg: float, speed_mps: float):
    """Continuous (A, B, E) of the error model at one mass and speed (Rajamani 2.5)."""
    m, v, iz = mass_kg, speed_mps, p.yaw_inertia_kgm2
    caf, car, lf, lr = p.caf_npr, p.car_npr, p.lf_m, p.lr_m
    a = np.zeros((NX, NX))
    a[0, 1] = 1.0
    a[1, 1] = -(caf + car) / (m * v)
    a[1, 2] = (caf + car) / m
    a[1, 3] = (-lf * caf + lr * car) / (m * v)
    a[2, 3] = 1.0
    a[3, 1] = -(lf * caf - lr * car) / (iz * v)
    a[3, 2] = (lf * caf - lr * car) / iz
    a[3, 3] = -(lf * lf * caf + lr * lr * car) / (iz * v)
    b = np.array([0.0, caf / m, 0.0, lf * caf / iz])
    e = np.array([0.0, -(lf * caf - lr * car) / (m * v) - v, 0.0, -(lf * lf * caf + lr * lr * car) / (iz * v)])
    return a, b, e


def discretize_bilinear(a: np.ndarray, b: np.ndarray, e: np.ndarray, period_s: float):
    """Tustin: A_d = (I - A T/2)^-1 (I + A T/2), B_d = (I - A T/2)^-1 B T, same for E.

    This is the consistent bilinear transform of the state equation, identical to
    ``scipy.signal.cont2discrete((A, [B E], C, D), T, method="bilinear")`` for A_d and
    the input matrices (tests/test_model.py). The paper's B_d = B T is its first-order
    approximation and is not used.
    """
    n = a.shape[0]
    half = 0.5 * period_s * a
    lhs = np.eye(n) - half
    rhs = np.column_stack([np.eye(n) + half, b * period_s, e * period_s])
    sol = np.linalg.solve(lhs, rhs)
    return sol[:, :n], sol[:, n], sol[:, n + 1]


def augment(ad: np.ndarray, bd: np.ndarray, ed: np.ndarray):
    """Incremental model xi = [x; u(k-1)], input du:
    xi(k+1) = [[A_d, B_d], [0, 1]] xi + [B_d; 1] du + [E_d; 0] psi_dot_des."""
    ak = np.zeros((NXI, NXI))
    ak[:NX, :NX] = ad
    ak[:NX, NX] = bd
    ak[NX, NX] = 1.0
    bk = np.append(bd, 1.0)
    ck = np.append(ed, 0.0)
    return ak, bk, ck


def steady_state_cornering(a: np.ndarray, b: np.ndarray, e: np.ndarray, speed_mps: float,
                           curvature_1pm: np.ndarray):
    """Equilibrium of the continuous model on constant curvature with e_d = 0.

    Solves rows 2 and 4 of ``A x + B delta + E V kappa = 0`` for (e_phi, delta) with
    e_d = de_d = de_phi = 0 (a 2x2 system, by Cramer's rule). Returns arrays
    ``(e_phi_ss, delta_ss)`` of the curvatures' shape: e_phi_ss is minus the steady
    sideslip, delta_ss the feedforward wheel angle (L + K_us V^2) kappa.
    """
    a12, b1, a32, b3 = float(a[1, 2]), float(b[1]), float(a[3, 2]), float(b[3])
    e1, e3 = float(e[1]), float(e[3])
    det = a12 * b3 - b1 * a32
    v_kappa = speed_mps * np.asarray(curvature_1pm, dtype=float)
    return (-(b3 * e1 - b1 * e3) / det) * v_kappa, (-(a12 * e3 - a32 * e1) / det) * v_kappa


def power_sequence(a: np.ndarray, m: np.ndarray, n: int) -> np.ndarray:
    """``[A^0 M, A^1 M, ..., A^(n-1) M]`` as an (n, rows, cols) array, by doubling.

    A, A^2, A^4, ... applied to ever longer blocks: ceil(log2 n) products instead of n.
    """
    x, power, k = m, a, 1
    while k < n:                                  # x = [A^0 M, ..., A^(k-1) M] side by side
        x = np.concatenate([x, power @ x], axis=1)
        k *= 2
        if k < n:
            power = power @ power
    cols = m.shape[1]
    return x[:, : cols * n].reshape(m.shape[0], n, cols).transpose(1, 0, 2)


class ErrorModel:
    """The error model at this cycle's (mass, speed): continuous, discrete and augmented.

    Built once per cycle by the tracker and shared by the delay propagation and the
    lateral controller, so nothing is discretised twice.
    """

    def __init__(self, params: LateralParams, period_s: float):
        self.params = params
        self.period_s = period_s
        self.mass_kg = float("nan")
        self.speed_mps = float("nan")
        self.a = self.b = self.e = None
        self.ad = self.bd = self.ed = None
        self.ak = self.bk = self.ck = None

    def build(self, mass_kg: float, speed_mps: float) -> "ErrorModel":
        self.mass_kg, self.speed_mps = float(mass_kg), float(speed_mps)
        self.a, self.b, self.e = continuous_error_model(self.params, mass_kg, speed_mps)
        self.ad, self.bd, self.ed = discretize_bilinear(self.a, self.b, self.e, self.period_s)
        self.ak, self.bk, self.ck = augment(self.ad, self.bd, self.ed)
        return self

    def propagate(self, x: np.ndarray, wheel_angles: np.ndarray, path_yaw_rates: np.ndarray) -> np.ndarray:
        """Error state after applying ``wheel_angles[i]`` (rad) with path yaw rate ``[i]``, in order.

        x_d = A^d x + sum_i A^(d-1-i) (B u_i + E w_i), the powers by :func:`power_sequence`.
        """
        d = len(wheel_angles)
        if d == 0:
            return np.asarray(x, dtype=float)
        r = power_sequence(self.ad, np.column_stack([self.bd, self.ed, self.ad @ x]), d)[::-1]
        return r[0, :, 2] + r[:, :, 0].T @ wheel_angles + r[:, :, 1].T @ path_yaw_rates
