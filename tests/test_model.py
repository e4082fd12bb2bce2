"""Error model and its discretisation against independent references (scipy, Rajamani)."""

import numpy as np
import pytest
from scipy.signal import cont2discrete, dlsim

from pathtrackd.daemon.core.model import (ErrorModel, LateralParams, continuous_error_model, power_sequence,
                               steady_state_cornering, steady_state_lateral_velocity)
from helpers import core

PARAMS = LateralParams.from_vehicle(core("vehicle"))


@pytest.mark.parametrize("mass,speed", [(3030.0, 1.0), (3030.0, 13.89), (4030.0, 5.56), (4400.0, 40.0)])
def test_bilinear_equals_scipy(mass, speed):
    # the model's closed-form Tustin against scipy's general one
    a, b, e = continuous_error_model(PARAMS, mass, speed)
    m = ErrorModel(PARAMS, 0.01).build(mass, speed)
    ad, bd, ed = m.ad, m.bd, m.ed
    sad, sbd, _, _, _ = cont2discrete((a, np.column_stack([b, e]), np.eye(4), np.zeros((4, 2))), 0.01,
                                      method="bilinear")
    np.testing.assert_allclose(ad, sad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, sbd[:, 0], rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(ed, sbd[:, 1], rtol=1e-12, atol=1e-16)


def test_error_model_entries_hand_computed():
    # Rajamani (2.45) at m = 3030 kg, V = 10 m/s, Caf = Car = 340000 N/rad, lf 1.2, lr 2.108, Iz 4245
    a, b, e = continuous_error_model(PARAMS, 3030.0, 10.0)
    assert a[1, 1] == pytest.approx(-680000 / 30300)
    assert a[1, 2] == pytest.approx(680000 / 3030)
    assert a[1, 3] == pytest.approx((-1.2 * 340000 + 2.108 * 340000) / 30300)
    assert a[3, 3] == pytest.approx(-(1.44 * 340000 + 2.108 ** 2 * 340000) / 42450)
    assert b[3] == pytest.approx(1.2 * 340000 / 4245)
    assert e[1] == pytest.approx(-(1.2 - 2.108) * 340000 / 30300 - 10.0)


def test_augmented_model_structure():
    """The incremental model xi = [x; u(k-1)] against scipy's discretisation (not against its
    own views): A_k = [[A_d, B_d], [0, 1]], B_k = [B_d; 1], C_k = [E_d; 0]."""
    mass, speed = 3500.0, 8.0
    m = ErrorModel(PARAMS, 0.01).build(mass, speed)
    a, b, e = continuous_error_model(PARAMS, mass, speed)
    sad, sbd, _, _, _ = cont2discrete((a, np.column_stack([b, e]), np.eye(4), np.zeros((4, 2))), 0.01,
                                      method="bilinear")
    ak = np.block([[sad, sbd[:, :1]], [np.zeros((1, 4)), np.ones((1, 1))]])
    np.testing.assert_allclose(m.ak, ak, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(m.bk, np.append(sbd[:, 0], 1.0), rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(m.ck, np.append(sbd[:, 1], 0.0), rtol=1e-12, atol=1e-16)
    # one step of the augmented model = one step of the plain one with u = u(k-1) + du
    xi = np.array([0.3, -0.1, 0.05, 0.01, 0.02])
    du, w = 0.004, 0.2
    nxt = m.ak @ xi + m.bk * du + m.ck * w
    np.testing.assert_allclose(nxt[:4], sad @ xi[:4] + sbd[:, 0] * (xi[4] + du) + sbd[:, 1] * w, rtol=1e-12)
    assert nxt[4] == pytest.approx(xi[4] + du)


@pytest.mark.parametrize("mass", [3030.0, 4030.0])
def test_steady_state_cornering_matches_understeer_formula(mass):
    speed, kappa = 12.0, np.array([1 / 40.0, -1 / 80.0])
    a, b, e = continuous_error_model(PARAMS, mass, speed)
    e_phi, delta = steady_state_cornering(a, b, e, speed, kappa)
    for i in range(2):
        x = np.array([0.0, 0.0, e_phi[i], 0.0])
        np.testing.assert_allclose(a @ x + b * delta[i] + e * speed * kappa[i], 0.0, atol=1e-10)
    # Rajamani (3.12): delta_ss = (L + K_us V^2) kappa and e_phi_ss = -lr kappa + lf m V^2 kappa / (Car L)
    L = PARAMS.wheelbase_m
    np.testing.assert_allclose(delta, (L + PARAMS.understeer_gradient(mass) * speed ** 2) * kappa, rtol=1e-10)
    np.testing.assert_allclose(e_phi, -PARAMS.lr_m * kappa + PARAMS.lf_m * mass * speed ** 2 * kappa
                               / (PARAMS.car_npr * L), rtol=1e-10)
    # and minus the sideslip: v_y = -V e_phi at the steady yaw rate V kappa
    v_y = steady_state_lateral_velocity(PARAMS, mass, speed, speed * kappa)
    np.testing.assert_allclose(v_y, -speed * e_phi, rtol=1e-10)
    # the model's own (scalar) path gives the same
    model = ErrorModel(PARAMS, 0.01).build(mass, speed)
    for got, want in zip(model.steady_state_cornering(kappa), (e_phi, delta)):
        np.testing.assert_allclose(got, want, rtol=1e-13)


def test_propagate_equals_scipy_dlsim():
    m = ErrorModel(PARAMS, 0.01).build(3800.0, 9.0)
    u = np.array([0.01, 0.015, 0.02, 0.02, 0.018, 0.01])
    w = np.full(6, 0.3)
    x0 = np.array([0.2, 0.05, -0.03, 0.01])
    _, _, xs = dlsim((m.ad, np.column_stack([m.bd, m.ed]), np.eye(4), np.zeros((4, 2)), 0.01),
                     np.column_stack([u, w]), x0=x0)
    final = m.ad @ xs[-1] + m.bd * u[-1] + m.ed * w[-1]
    np.testing.assert_allclose(m.propagate(x0, u, w), final, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 14, 40, 41])
def test_power_sequence_equals_matrix_powers(n):
    rng = np.random.default_rng(n)
    a = rng.normal(0, 0.4, (5, 5))
    m = rng.normal(0, 1.0, (5, 3))
    r = power_sequence(a, m, n)
    assert r.shape == (n, 5, 3)
    for j in range(n):
        np.testing.assert_allclose(r[j], np.linalg.matrix_power(a, j) @ m, rtol=1e-10, atol=1e-12)


def test_each_build_makes_new_arrays():
    # a caller holding last cycle's matrices must not see them change under it
    m = ErrorModel(PARAMS, 0.01)
    first = m.build(3030.0, 10.0).ak
    kept = first.copy()
    second = m.build(4400.0, 25.0).ak
    assert second is not first and not np.shares_memory(first, second)
    np.testing.assert_array_equal(first, kept)
    assert not np.allclose(first, second)


def test_steady_state_lever_is_l_plus_kus_v2_floored_at_a_tenth_of_l():
    """Hand values: L + K_us V^2 for an understeering vehicle; an oversteering one past its
    critical speed gets 0.1 L, never zero or negative."""
    p = LateralParams(4000.0, 1.5, 1.5, 100000.0, 100000.0)          # neutral: K_us = 0
    assert p.steady_state_lever_m(3000.0, 20.0) == pytest.approx(3.0)
    under = LateralParams(4000.0, 1.2, 1.8, 100000.0, 150000.0)      # l_r / Caf > l_f / Car
    k = 3000.0 / 3.0 * (1.8 / 100000.0 - 1.2 / 150000.0)
    assert under.steady_state_lever_m(3000.0, 20.0) == pytest.approx(3.0 + k * 400.0)
    over = LateralParams(4000.0, 1.8, 1.2, 100000.0, 60000.0)        # K_us < 0
    assert over.understeer_gradient(3000.0) < 0
    assert over.steady_state_lever_m(3000.0, 60.0) == pytest.approx(0.3)
    assert over.steady_state_lever_m(3000.0, 0.0) == pytest.approx(3.0 + over.understeer_gradient(3000.0) * 0.01)


def test_follow_rebuilds_only_beyond_the_tolerance_and_always_at_zero():
    """Within 0.5 % of the built entries (1/(m V): 0.2 % each) the matrices stay (the version too), while
    this cycle's speed and mass are taken; beyond it, or with a tolerance of 0, a build. The
    entry e1 = a13 - V, which nears 0 where its terms cancel, does not force a build by
    itself: the speed where it crosses 0 follows like any other."""
    p = PARAMS
    m = ErrorModel(p, 0.01, 0.05)
    assert m.follow(4000.0, 14.0, None, 0.005) and m.built_speed_mps == 14.0
    v0, ak0 = m.version, m.pak.copy()
    assert not m.follow(4000.0 * 1.002, 14.0 * 1.002, None, 0.005)
    assert m.version == v0 and m.built_speed_mps == 14.0 and m.speed_mps == pytest.approx(14.028)
    assert m.mass_kg == pytest.approx(4008.0) and np.array_equal(m.pak, ak0)
    assert m.follow(4000.0, 14.0 * 1.006, None, 0.005) and m.version != v0        # speed beyond
    v1 = m.version
    assert m.follow(4000.0 * 1.006, 14.0 * 1.006, None, 0.005) and m.version != v1  # mass beyond
    v2 = m.version
    assert m.follow(4000.0 * 1.006, 14.0 * 1.006, None, 0.0) and m.version != v2    # 0: every cycle
    # where e1 = -(l_f C_f - l_r C_r) / (m V) - V crosses 0
    moment = p.lf_m * p.caf_npr - p.lr_m * p.car_npr
    if moment < 0:
        v_cross = (-moment / 4000.0) ** 0.5
        m.follow(4000.0, v_cross * 0.999, None, 0.005)
        assert not m.follow(4000.0, v_cross * 1.001, None, 0.005)
    # another model's build has another number: the MPC never takes one for the other
    other = ErrorModel(p, 0.01, 0.05).build(4000.0, 14.0)
    assert other.version != m.version


def test_the_steady_cornering_reference_is_this_cycles_not_the_builds():
    """On a cached model the reference follows this cycle's speed (what the build at that
    speed gives), while the matrices stay the build's."""
    p = PARAMS
    kappa = np.array([0.0, 0.01, 0.02])
    cached = ErrorModel(p, 0.01, 0.05)
    cached.follow(4000.0, 14.0, None, 0.01)
    assert not cached.follow(4000.0, 14.05, None, 0.01)
    fresh = ErrorModel(p, 0.01, 0.05).build(4000.0, 14.05)
    for a, b in zip(cached.steady_state_cornering(kappa), fresh.steady_state_cornering(kappa)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(cached.a, ErrorModel(p, 0.01, 0.05).build(4000.0, 14.0).a)
