"""MPC QP: prediction, closed form, KKT conditions, and a second solver (OSQP)."""

import numpy as np
import osqp
import pytest
from scipy import sparse

from pathtrackd.daemon.config import Config
from pathtrackd.daemon.core.model import NXI, ErrorModel, LateralParams
from pathtrackd.daemon.core.mpc import MpcController, Prediction
from pathtrackd.daemon.core.types import Bounds
from helpers import core

CFG = Config()
PARAMS = LateralParams.from_vehicle(CFG.vehicle)
WIDE = Bounds(-10.0, 10.0, 10.0)


# The weights these QP cases were written for (the robustness round's): the cases check the
# solver and the stages, not a tuning, so they do not follow the shipped weights.
CASE_WEIGHTS = {"q_lateral_error": 20.0, "q_heading_error": 40.0, "q_wheel_angle": 30.0}


def make(mass=3030.0, speed=13.89, **mpc):
    cfg = core("mpc", **{**CASE_WEIGHTS, **mpc})
    return MpcController(cfg), ErrorModel(PARAMS, 0.01).build(mass, speed), cfg


def test_prediction_equals_rollout():
    ctrl, model, cfg = make()
    xi0 = np.array([0.4, -0.1, 0.05, 0.02, 0.01])
    kappa = np.linspace(0.0, 0.02, cfg.prediction_horizon + 1)
    pred = Prediction(cfg.prediction_horizon, cfg.control_horizon)       # unscaled rows: Theta itself
    pred.build(model, xi0, model.speed_mps * kappa[:-1])
    rng = np.random.default_rng(3)
    du = rng.normal(0, 0.002, cfg.control_horizon)
    stacked = pred.free + pred.theta @ du
    x = xi0.copy()
    for j in range(cfg.prediction_horizon):
        x = model.ak @ x + model.bk * (du[j] if j < cfg.control_horizon else 0.0) + model.ck * model.speed_mps * kappa[j]
        np.testing.assert_allclose(stacked[NXI * j:NXI * (j + 1)], x, rtol=1e-10, atol=1e-13)


def cost(ctrl, model, xi0, kappa, du):
    """The MPC objective evaluated directly by rollout (independent of the QP matrices)."""
    cfg = ctrl.cfg
    v = model.speed_mps                       # the speed schedules, written out (tested on their own below)
    v_q = max(v, cfg.q_wheel_angle_min_speed_mps)
    q_u = cfg.q_wheel_angle * ((v_q / cfg.q_wheel_angle_speed_mps) ** 2 if cfg.q_wheel_angle_speed_mps else 1.0)
    r = cfg.r_wheel_angle_increment * (max(1.0, (v / cfg.r_schedule_speed_mps) ** 2) if cfg.r_schedule_speed_mps else 1.0)
    q = np.array([cfg.q_lateral_error, cfg.q_lateral_error_rate, cfg.q_heading_error,
                  cfg.q_heading_error_rate, q_u])
    ref = ctrl.reference(model, kappa[1:]).reshape(-1, NXI)
    x, j = xi0.copy(), 0.0
    for k in range(cfg.prediction_horizon):
        d = du[k] if k < cfg.control_horizon else 0.0
        x = model.ak @ x + model.bk * d + model.ck * model.speed_mps * kappa[k]
        j += np.sum(q * (x - ref[k]) ** 2) + r * d * d
    return j


@pytest.mark.parametrize("reference", ["zero", "steady_state"])
def test_unconstrained_equals_closed_form(reference):
    ctrl, model, cfg = make(speed=8.0, reference=reference)
    xi0 = np.array([0.2, 0.0, -0.03, 0.0, 0.0])
    kappa = np.full(cfg.prediction_horizon + 1, 1 / 30.0)
    res = ctrl.solve(xi0, model, kappa, WIDE)
    assert res.ok and res.status == "solved"
    closed = -np.linalg.solve(ctrl.hessian, ctrl.gradient)
    np.testing.assert_allclose(ctrl.last_du, closed, atol=1e-7)
    # the QP's objective is the rollout cost (up to a constant): compare differences
    rng = np.random.default_rng(0)
    pert = closed + rng.normal(0, 1e-3, closed.size)
    j_qp = lambda d: 0.5 * d @ ctrl.hessian @ d + ctrl.gradient @ d
    assert cost(ctrl, model, xi0, kappa, pert) - cost(ctrl, model, xi0, kappa, closed) == pytest.approx(
        j_qp(pert) - j_qp(closed), rel=1e-6)


def kkt_residuals(ctrl, res):
    """KKT residuals of the full QP at the answer, with the multipliers of the stage that gave it."""
    x = ctrl.last_du
    n = x.size
    zero = np.zeros(n)
    if res.stage == "unconstrained":
        z_l = z_u = z_bl = z_bu = zero
    elif res.stage == "rate_bounds":
        r = ctrl._rate_solver.result
        z_l = z_u = zero
        z_bl, z_bu = r.z_bl, r.z_bu
    else:
        r = ctrl._solver.result
        z_l, z_u, z_bl, z_bu = r.z_l, r.z_u, r.z_bl, r.z_bu
    g = ctrl._tril
    stat = ctrl.hessian @ x + ctrl.gradient + g.T @ (z_u - z_l) + (z_bu - z_bl)
    gx = g @ x
    comp = np.concatenate([z_l * (gx - ctrl.h_l), z_u * (ctrl.h_u - gx),
                           z_bl * (x - ctrl.x_l), z_bu * (ctrl.x_u - x)])
    primal = np.concatenate([ctrl.h_l - gx, gx - ctrl.h_u, ctrl.x_l - x, x - ctrl.x_u])
    duals = np.concatenate([z_l, z_u, z_bl, z_bu])
    return np.abs(stat).max(), np.abs(comp).max(), primal.max(), duals.min()


def osqp_solution(ctrl):
    n = ctrl.hessian.shape[0]
    a = sparse.vstack([sparse.csc_matrix(ctrl._tril), sparse.eye(n)]).tocsc()
    lo = np.concatenate([ctrl.h_l, ctrl.x_l])
    hi = np.concatenate([ctrl.h_u, ctrl.x_u])
    solver = osqp.OSQP()
    solver.setup(sparse.triu(sparse.csc_matrix(ctrl.hessian)).tocsc(), ctrl.gradient, a, lo, hi,
                 eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True, verbose=False)
    out = solver.solve(raise_error=True)
    assert out.info.status == "solved"
    return out.x


CASES = {
    # name: (xi0, curvature, bounds, which constraint kinds must be active, the stage that answers)
    "inactive": (np.array([0.005, 0.0, 0.0, 0.0, 0.0]), 0.0, Bounds(-0.36, 0.36, 0.0036), set(), "unconstrained"),
    "rate_active": (np.array([2.0, 0.0, 0.2, 0.0, 0.0]), 0.0, Bounds(-0.36, 0.36, 0.0036), {"rate"},
                    "rate_bounds"),
    "angle_active": (np.array([0.0, 0.0, 0.0, 0.0, 0.02]), 1 / 25.0, Bounds(-0.03, 0.03, 0.05), {"angle"},
                     "full"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_kkt_and_second_solver(case):
    xi0, kappa, bounds, active, stage = CASES[case]
    ctrl, model, cfg = make(speed=13.89)
    res = ctrl.solve(xi0, model, np.full(cfg.prediction_horizon + 1, kappa), bounds)
    assert res.ok, res.status
    assert res.stage == stage
    stat, comp, primal, dual_min = kkt_residuals(ctrl, res)
    assert stat < 1e-6 and comp < 1e-7 and primal < 1e-8 and dual_min >= -1e-9
    x = ctrl.last_du
    u = xi0[4] + np.cumsum(x)
    rate_hit = np.isclose(np.abs(x), bounds.du_max, atol=1e-7).any()
    angle_hit = np.isclose(np.abs(u), bounds.u_max, atol=1e-7).any()
    assert {k for k, hit in (("rate", rate_hit), ("angle", angle_hit)) if hit} == active
    np.testing.assert_allclose(x, osqp_solution(ctrl), atol=2e-6)


def test_infeasible_start_relaxes_to_rate_reachable_bounds():
    # u(k-1) = 0.1 rad already outside a 0.05 rad bound (the rollover limit tightened)
    ctrl, model, cfg = make()
    res = ctrl.solve(np.array([0.0, 0, 0, 0, 0.1]), model, np.zeros(cfg.prediction_horizon + 1),
                     Bounds(-0.05, 0.05, 0.002))
    assert res.ok
    u = 0.1 + np.cumsum(ctrl.last_du)
    assert u[0] == pytest.approx(0.098, abs=1e-7)       # back at the rate limit
    assert np.all(u[25:] <= 0.05 + 1e-7)                # inside once reachable


def test_iteration_cap_gives_flagged_failure():
    ctrl, model, cfg = make(max_iterations=5, eps_abs=1e-12, eps_rel=1e-12)
    res = ctrl.solve(np.array([2.0, 0.5, 0.3, 0.1, 0.0]), model, np.full(cfg.prediction_horizon + 1, 0.05),
                     Bounds(-0.02, 0.02, 0.0005))
    assert not res.ok and res.status == "max_iter_reached"
    assert not ctrl._solver.set_up                       # reset: next cycle sets up afresh


def test_resolve_with_update_matches_fresh_setup():
    a, model, cfg = make()
    b, _, _ = make()
    kappa = np.full(cfg.prediction_horizon + 1, 0.01)
    a.solve(np.array([1.0, 0, 0.1, 0, 0]), model, kappa, Bounds(-0.3, 0.3, 0.003))
    xi = np.array([0.3, -0.2, 0.02, 0.01, 0.05])
    ra = a.solve(xi, model, kappa, Bounds(-0.3, 0.3, 0.003))      # via update()
    rb = b.solve(xi, model, kappa, Bounds(-0.3, 0.3, 0.003))      # via setup()
    assert ra.ok and rb.ok
    np.testing.assert_allclose(a.last_du, b.last_du, atol=1e-8)


def test_staged_solve_equals_an_independent_solver_on_random_problems():
    """Random states, curvatures and bounds: every answer equals OSQP's on the full QP."""
    rng = np.random.default_rng(11)
    ctrl, _, cfg = make()
    seen = set()
    for _ in range(60):
        model = ErrorModel(PARAMS, 0.01).build(rng.uniform(2700, 4400), rng.uniform(2.0, 30.0))
        size = rng.choice([0.01, 1.0])         # small errors: mostly no constraint binds
        xi0 = np.array([rng.normal(0, 0.5), rng.normal(0, 0.3), rng.normal(0, 0.05), rng.normal(0, 0.05),
                        rng.uniform(-0.04, 0.04)]) * size
        kappa = np.full(cfg.prediction_horizon + 1, rng.uniform(-0.05, 0.05) * size)
        bound = rng.uniform(0.03, 0.36)
        res = ctrl.solve(xi0, model, kappa, Bounds(-bound, bound, rng.uniform(0.001, 0.01)))
        assert res.ok, res.status
        seen.add(res.stage)
        np.testing.assert_allclose(ctrl.last_du, osqp_solution(ctrl), atol=5e-6)
    assert seen == set(MpcController.STAGES)


def test_after_an_angle_bound_binds_the_next_cycle_starts_with_the_full_qp():
    ctrl, model, cfg = make(speed=13.89)
    cases = {k: (xi, np.full(cfg.prediction_horizon + 1, kap), b) for k, (xi, kap, b, _, _) in CASES.items()}
    assert ctrl.solve(*_args(cases["angle_active"], model)).stage == "full"
    assert ctrl.solve(*_args(cases["inactive"], model)).stage == "full"           # started there
    assert ctrl.solve(*_args(cases["inactive"], model)).stage == "unconstrained"  # no angle bound touched


def test_after_a_rate_bound_binds_the_next_cycle_starts_with_the_rate_bounds():
    ctrl, model, cfg = make(speed=13.89)
    cases = {k: (xi, np.full(cfg.prediction_horizon + 1, kap), b) for k, (xi, kap, b, _, _) in CASES.items()}
    assert ctrl.solve(*_args(cases["rate_active"], model)).stage == "rate_bounds"
    assert ctrl.solve(*_args(cases["rate_active"], model)).stage == "rate_bounds"
    inactive = ctrl.solve(*_args(cases["inactive"], model))
    assert inactive.stage == "rate_bounds"                         # started there: same optimum, no bound touched
    np.testing.assert_allclose(ctrl.last_du, osqp_solution(ctrl), atol=5e-6)
    assert ctrl.solve(*_args(cases["inactive"], model)).stage == "unconstrained"


def _args(case, model):
    xi, kappa, bounds = case
    return xi, model, kappa, bounds


def test_prediction_row_scale_scales_each_states_rows():
    _, model, cfg = make()
    xi0 = np.array([0.4, -0.1, 0.05, 0.02, 0.01])
    w = np.linspace(0.0, 0.2, cfg.prediction_horizon)
    n = cfg.prediction_horizon
    plain, scaled = Prediction(n, n), Prediction(n, n, np.array([2.0, 0.0, 3.0, 0.5, 1.0]))
    plain.build(model, xi0, w)
    scaled.build(model, xi0, w)
    s = np.tile([2.0, 0.0, 3.0, 0.5, 1.0], n)
    assert list(scaled.states) == [0, 2, 3, 4]                      # state 1's rows (scale 0) are left out
    np.testing.assert_allclose(scaled.theta, (s[:, None] * plain.theta)[s != 0], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(scaled.free, plain.free)         # the free response is never scaled


@pytest.mark.parametrize("speed,floor", [(5.0, 0.0), (5.0, 10.0), (14.0, 0.0), (14.0, 10.0), (29.0, 10.0)])
def test_speed_schedules_equal_the_scaled_constant_weights(speed, floor):
    """q_wheel_angle scheduled with (max(V, V_min) / V_q)^2 and R with max(1, (V / V_s)^2) give the
    QP of an MPC configured with those weights as constants at that speed (built independently)."""
    sched, model, cfg = make(speed=speed, q_wheel_angle=30.0, q_wheel_angle_speed_mps=14.0,
                             q_wheel_angle_min_speed_mps=floor, r_schedule_speed_mps=20.0)
    written_out = 30.0 * (max(speed, floor) / 14.0) ** 2        # at 5 m/s with the floor: 30 (10 / 14)^2, not 30 (5 / 14)^2
    const, _, _ = make(speed=speed, q_wheel_angle=written_out, q_wheel_angle_speed_mps=0.0,
                       r_wheel_angle_increment=8.0 * max(1.0, (speed / 20.0) ** 2))
    xi0 = np.array([0.3, -0.05, 0.04, 0.01, 0.02])
    kappa = np.linspace(0.0, 0.01, cfg.prediction_horizon + 1)
    for ctrl in (sched, const):
        ctrl.build_qp(xi0, model, kappa, WIDE)
    np.testing.assert_allclose(sched.hessian, const.hessian, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sched.gradient, const.gradient, rtol=1e-10, atol=1e-12)
    # and the schedule acts: at 29 m/s the wheel-angle weight is 4.3x, R 2.1x
    if speed == 29.0:
        plain, _, _ = make(speed=speed, q_wheel_angle=30.0, q_wheel_angle_speed_mps=0.0)
        plain.build_qp(xi0, model, kappa, WIDE)
        assert not np.allclose(plain.hessian, sched.hessian)


def test_daqp_behind_the_seam_gives_piqps_answers():
    """mpc.solver = "daqp": on 200 random problems, with the rate and angle bounds active in
    many, the staged MPC on DAQP returns PIQP's optimal sequence (two independent solvers,
    an interior-point and an active-set one) and reaches the same stages, but where an answer
    touches a bound to within the solvers' tolerance (then one stage ends a cycle earlier than
    the other, with the same sequence; at most 2 of 200)."""
    rng = np.random.default_rng(17)
    piqp_ctrl, model, cfg = make()
    daqp_ctrl = MpcController(core("mpc", solver="daqp", **CASE_WEIGHTS))
    stages, worst, first, borderline = set(), 0.0, 0.0, 0
    for _ in range(200):
        size = rng.choice([0.01, 1.0])                           # small errors: nothing binds
        xi0 = size * np.array([rng.normal(0, 0.8), rng.normal(0, 0.3), rng.normal(0, 0.1), rng.normal(0, 0.05),
                               rng.uniform(-0.05, 0.05)])
        kappa = np.full(cfg.prediction_horizon + 1, size * rng.normal(0, 0.02))
        bounds = Bounds(-rng.uniform(0.02, 0.2), rng.uniform(0.02, 0.2), rng.uniform(0.0005, 0.005))
        a = piqp_ctrl.solve(xi0, model, kappa, bounds)
        b = daqp_ctrl.solve(xi0, model, kappa, bounds)
        assert a.ok and b.ok
        if a.stage != b.stage:
            assert np.abs(piqp_ctrl.last_du - daqp_ctrl.last_du).max() < 1e-8, (a, b)
            borderline += 1
        worst = max(worst, float(np.abs(piqp_ctrl.last_du - daqp_ctrl.last_du).max()))
        first = max(first, abs(a.du - b.du))
        stages.add(b.stage)
    assert stages == {"unconstrained", "rate_bounds", "full"}
    assert borderline <= 2
    # both within their tolerances (PIQP eps 1e-7, DAQP's primal tolerance 1e-6) of the optimum
    assert worst < 1e-5 and first < 1e-5, (worst, first)


def test_daqp_without_its_package_is_a_config_error(monkeypatch):
    """The package's absence is stood in for (a mock, said so: it is installed here)."""
    import importlib.util

    from pathtrackd.daemon.config import ConfigError, config_from_dict
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "daqp" else real(name, *a))
    with pytest.raises(ConfigError, match="mpc: .*daqp package"):
        config_from_dict({"mpc": {"solver": "daqp"}}, environ={})


def test_the_plan_is_followed_increment_by_increment_and_ends_at_the_control_horizon():
    """``planned_increment(k)``: the k-th control period after the solve gets du(j) of the
    solved plan times T/h (j the prediction step the period lies in; T = 10 ms, h = 50 ms),
    nothing beyond the control horizon; following it from the solve to the end adds up to
    the plan's whole move sum(dU) (hand-derived: N_c steps of h, h/T periods each)."""
    cfg = core("mpc", **CASE_WEIGHTS, prediction_step_s=0.05, prediction_horizon=20, control_horizon=10)
    ctrl = MpcController(cfg)
    model = ErrorModel(PARAMS, 0.01, 0.05).build(3030.0, 13.89)
    xi0 = np.array([0.3, 0.0, 0.02, 0.0, 0.0])
    first = ctrl.solve(xi0, model, np.zeros(cfg.prediction_horizon + 1), WIDE)
    plan = ctrl.last_du.copy()
    assert first.ok and abs(plan).max() > 1e-4
    steps = [first.du] + [ctrl.planned_increment(k).du for k in range(1, 60)]
    assert ctrl.planned_increment(7).du == pytest.approx(plan[1] * 0.2)
    assert ctrl.planned_increment(7).stage == "plan"
    assert all(s == 0.0 for s in steps[50:])                     # 10 steps of 5 periods
    assert sum(steps) == pytest.approx(plan.sum(), rel=1e-12)
    ctrl.reset()                                                # a failed solve drops the plan
    assert ctrl.planned_increment(1).du == 0.0


# --- the model cache (mpc.model_rebuild_tolerance) --------------------------------------

def _cached_and_fresh(v_built, v_now, tol, mass=4030.0):
    """An MPC whose model was built at ``v_built`` and follows to ``v_now`` within ``tol``, and
    a fresh MPC and model built at ``v_now``; the shipped prediction step and weights."""
    cfg = core("mpc")
    cached_model = ErrorModel(PARAMS, 0.01, cfg.prediction_step_s)
    cached_model.follow(mass, v_built, None, tol)
    assert not cached_model.follow(mass, v_now, None, tol)
    fresh_model = ErrorModel(PARAMS, 0.01, cfg.prediction_step_s).build(mass, v_now)
    return MpcController(cfg), cached_model, MpcController(cfg), fresh_model, cfg


def test_on_a_cached_model_the_qp_is_the_builds_matrices_with_this_cycles_free_response():
    """The Hessian is the one of a fresh model at the built speed (to rounding), while the
    free response is this cycle's: A^(j+1) xi0 + the path yaw rate at this cycle's speed,
    each checked against a rollout of the built model written out here."""
    ctrl, model, _, _, cfg = _cached_and_fresh(14.0, 14.03, 0.005)
    xi0 = np.array([0.05, -0.02, 0.01, 0.003, 0.004])
    kappa = np.linspace(0.0, 0.02, cfg.prediction_horizon + 1)
    ctrl.build_qp(xi0, model, kappa, WIDE)
    ref_ctrl = MpcController(cfg)
    ref_ctrl.build_qp(xi0, ErrorModel(PARAMS, 0.01, cfg.prediction_step_s).build(4030.0, 14.0), kappa, WIDE)
    np.testing.assert_allclose(ctrl.hessian, ref_ctrl.hessian, rtol=1e-12, atol=1e-12)
    x = xi0.copy()
    for j in range(cfg.prediction_horizon):                  # the built matrices, driven at 14.03 m/s
        x = model.pak @ x + model.pck * 14.03 * kappa[j]
        np.testing.assert_allclose(ctrl.prediction.free[NXI * j:NXI * (j + 1)], x, rtol=1e-10, atol=1e-13)
    # and a second cycle on the same cached model with another state: the free response moves
    xi1 = xi0 * -0.5
    ctrl.build_qp(xi1, model, kappa, WIDE)
    np.testing.assert_allclose(ctrl.hessian, ref_ctrl.hessian, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl.prediction.free[:NXI], model.pak @ xi1 + model.pck * 14.03 * kappa[0],
                               rtol=1e-10, atol=1e-13)


def test_two_models_never_share_a_cached_qp():
    """The MPC keys its matrices on the model's build number: given another model with the
    same count of builds, it rebuilds (a stale Theta would give another Hessian)."""
    cfg = core("mpc")
    a = ErrorModel(PARAMS, 0.01, cfg.prediction_step_s).build(3030.0, 8.0)
    b = ErrorModel(PARAMS, 0.01, cfg.prediction_step_s).build(4430.0, 25.0)
    xi0 = np.zeros(NXI)
    kappa = np.zeros(cfg.prediction_horizon + 1)
    ctrl, alone = MpcController(cfg), MpcController(cfg)
    ctrl.build_qp(xi0, a, kappa, WIDE)
    ctrl.build_qp(xi0, b, kappa, WIDE)
    alone.build_qp(xi0, b, kappa, WIDE)
    np.testing.assert_array_equal(ctrl.hessian, alone.hessian)


@pytest.mark.parametrize("tol", [0.002, 0.005, 0.01])
def test_the_cached_models_command_is_within_its_measured_bound(tol):
    """Against a model rebuilt at this cycle's speed: over random states (e_d 5 cm, e_phi
    10 mrad, the wheel 20 mrad std), a speed 0.9 x tol off the build's moves the first
    increment by at most 1.5e-2 x tol rad of front wheel (measured 1.4e-2 x tol: 6.8e-5 rad
    at the shipped 0.5 %, within the issue's 1e-4 rad; 1.2e-3 rad at the steering wheel)."""
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(60):
        ctrl, model, ref, fresh, cfg = _cached_and_fresh(13.9, 13.9 * (1 - 0.9 * tol), tol)
        xi0 = rng.normal(0.0, [0.05, 0.05, 0.01, 0.01, 0.02])
        kappa = np.full(cfg.prediction_horizon + 1, 0.01)
        bounds = Bounds(-0.5, 0.5, 0.0085)
        worst = max(worst, abs(ctrl.solve(xi0, model, kappa, bounds).du - ref.solve(xi0, fresh, kappa, bounds).du))
    assert 0.0 < worst <= 1.5e-2 * tol
