"""A fast subset of the robustness matrix (`pathtrackd sim robustness --quick` runs more of it).

The plants are not the controller's config: tyre stiffness front and rear apart from the
file (the issue's near-neutral van at front x1.2 / rear x0.7, and the box corner
x1.4 / x0.6), field-grade INS noise with position jumps. The bounds are the issue's
targets; the full matrix and its table are in docs/robustness.md.
"""

import pytest

from pathtrackd.sim import robustness as rb

SUBSET_PLANTS = (rb.NOMINAL, (1.2, 0.7), (1.4, 0.6))


@pytest.fixture(scope="module")
def rows():
    cases = rb.cases(controllers=("mffrls-mpc", "mpc"), plants=SUBSET_PLANTS, loads=(1000.0,), speeds=(29.0,),
                     nominal_seeds=1, estimators=False)
    cases = [c for c in cases if c.kind == "straight"]
    cases += [rb.Case("understeer", "mffrls-mpc", f, r, 0.0) for f, r in ((1.2, 0.7), (0.6, 1.4))]
    cases += [rb.Case("drift", "mffrls-mpc", 1.0, 1.0, 1000.0), rb.Case("mass", "mffrls-mpc", 1.0, 1.0, 1000.0, estimator="mffrls")]
    return rb.run_matrix(cases, workers=2)


def test_straight_at_29_mps_no_oscillation_on_plants_apart_from_the_config(rows):
    straight = [r for r in rows if r["kind"] == "straight"]
    assert len(straight) == 2 * len(SUBSET_PLANTS)
    for r in straight:
        assert not r["oscillation"], r
        assert r["max_lateral_error_m"] <= rb.TARGETS["straight_max_lateral_error_m"], r
        assert r["steering_rate_rms"] <= rb.TARGETS["straight_steering_rate_rms_box"], r
        assert r["solver_fallbacks"] == 0
    nominal = [r for r in straight if (r["front"], r["rear"]) == rb.NOMINAL]
    assert max(r["steering_rate_rms"] for r in nominal) <= rb.TARGETS["straight_steering_rate_rms_nominal"]


def test_learned_understeer_gradient_is_the_plants(rows):
    for r in (r for r in rows if r["kind"] == "understeer"):
        assert r["understeer_confident"], r
        assert r["understeer_error_mradpmps2"] <= rb.TARGETS["understeer_error_mradpmps2"], r


def test_mass_holds_while_unexcited_and_converges_when_excited(rows):
    drift = next(r for r in rows if r["kind"] == "drift")
    assert drift["mass_drift_pct"] <= rb.TARGETS["mass_drift_pct_unexcited"]
    mass = next(r for r in rows if r["kind"] == "mass")
    assert abs(mass["mass_error_pct"]) <= rb.TARGETS["mass_final_error_pct"]
    assert mass["mass_converged_s"] is not None and mass["mass_converged_s"] <= rb.TARGETS["mass_converged_s"]


def test_summary_and_table_name_every_controller_and_target(rows):
    s = rb.summarize(rows)
    assert set(s["controllers"]) == {"mffrls-mpc", "mpc"}
    table = rb.markdown_table(s)
    for c in s["controllers"]:
        assert c in table
    assert "targets met" in table and "learned K_us" in table
    assert s["controllers"]["mpc"]["straight_oscillations"] == 0


def test_oscillation_detector_on_hand_made_signals():
    import numpy as np

    from pathtrackd.sim.runner import oscillation
    t = np.arange(0.0, 30.0, 0.01)
    rng = np.random.default_rng(0)
    assert oscillation(t, 0.05 * np.sin(2 * np.pi * 1.0 * t))                        # sustained, 1 Hz
    assert oscillation(t, 0.01 * np.exp(t / 10.0) * np.sin(2 * np.pi * 0.5 * t))     # growing
    assert not oscillation(t, 0.5 * np.exp(-t / 3.0) * np.sin(2 * np.pi * 1.0 * t))  # decaying
    assert not oscillation(t, 0.01 * np.sin(2 * np.pi * 1.0 * t))                    # below the floor
    wander = np.zeros_like(t)                                                        # Gauss-Markov, 2 s
    for k in range(1, t.size):
        wander[k] = 0.995 * wander[k - 1] + 0.1 * 0.03 * rng.standard_normal()
    assert np.abs(wander[-500:]).max() > 0.02 and not oscillation(t, wander + 0.01 * rng.standard_normal(t.size))


def test_the_learned_tyres_are_the_plants_and_make_the_lane_change_warm():
    """60 s of mixed driving on a soft-front plant (front x0.6, rear x1.0): the learned K_us and J,
    turned into axle stiffnesses with the plant's own mass, inertia and geometry, give back the
    plant's axle stiffnesses; and the nominal MPC's lane change with that state restored (warm)
    beats the cold one (which learns within the manoeuvre: 0.039 against 0.033 m here), and
    both meet the box target, as does the cold lane change on the box's worst plant for it
    (front and rear x0.6, +1000 kg: 0.072 m while the model waited for the learner's
    confidence, 0.046 m moving with its weights)."""
    from pathtrackd.daemon.config import Config
    from pathtrackd.daemon.core.model import LateralParams
    from pathtrackd.sim.plant import axle_stiffness, plant_params
    warm_up = rb.Case("understeer", "mffrls-mpc", 0.6, 1.0, 0.0)
    [row] = rb.run_matrix([warm_up], workers=1)
    k_us, _, j, _ = row["learned_tyres"]
    pp = plant_params(Config().vehicle, warm_up.load_kg, 1.0, scale={"front_stiffness": 0.6, "rear_stiffness": 1.0})
    true_front, true_rear = axle_stiffness(pp)
    plant_geometry = LateralParams(pp.yaw_inertia_kgm2, pp.lf_m, pp.lr_m, true_front, true_rear)
    learned = plant_geometry.with_learned_tyres(k_us, j, pp.mass_kg)
    assert learned.caf_npr == pytest.approx(true_front, rel=0.08)
    assert learned.car_npr == pytest.approx(true_rear, rel=0.08)
    rows = rb.run_matrix([rb.Case("dlc", "mpc", 0.6, 1.0, 1000.0), rb.Case("dlc", "mpc", 0.6, 1.0, 1000.0, warm=True),
                          rb.Case("dlc", "mpc", 0.6, 0.6, 1000.0)], workers=2)
    soft = [r for r in rows if r["rear"] == 1.0]
    e_cold, e_warm = (next(r["max_lateral_error_m"] for r in soft if r["warm"] == w) for w in (False, True))
    [e_worst] = [r["max_lateral_error_m"] for r in rows if r["rear"] == 0.6]
    assert e_worst <= rb.TARGETS["dlc_max_lateral_error_m_box"]
    assert e_warm < 0.9 * e_cold
    assert e_warm <= rb.TARGETS["dlc_warm_max_lateral_error_m_box"]
    assert e_cold <= rb.TARGETS["dlc_max_lateral_error_m_box"]


def test_baseline_losses_names_each_case_the_mpc_does_not_win():
    """Hand-made rows: MFFRLS+MPC wins the lane change on max and rms, loses the roundabout on
    rms alone; only the roundabout is named, and the summary's target says so."""
    def row(kind, c, e_max, e_rms):
        return {"kind": kind, "controller": c, "front": 1.0, "rear": 1.0, "load_kg": 1000.0, "seed": 0,
                "speed_mps": None, "warm": False, "max_lateral_error_m": e_max, "rms_lateral_error_m": e_rms,
                "steering_rate_rms": 0.1, "steering_cmd_rate_rms": 0.1, "oscillation": False,
                "solver_fallbacks": 0, "monitor": ""}
    rows = [row("dlc", "mffrls-mpc", 0.03, 0.01), row("dlc", "stanley", 0.08, 0.03),
            row("roundabout", "mffrls-mpc", 0.04, 0.02), row("roundabout", "stanley", 0.2, 0.015)]
    losses = rb.baseline_losses(rows)
    assert len(losses) == 1 and losses[0].startswith("roundabout")
    s = rb.summarize(rows)
    assert s["met"]["mffrls-mpc_beats_stanley"] is False
    assert "every case but 1" in rb.markdown_table(s)


def test_a_monitor_finding_on_an_actuator_plant_is_counted_and_named():
    """Hand-made rows: no finding over the tyre box, one on the straight with the actuator's
    lag x2. The tyre box's count stays 0, the actuator plant's count is 1, and the run is
    named in the summary and the table (before, the actuator rows' findings went uncounted)."""
    def row(kind, actuator, monitor="", at=None, speed=None):
        return {"kind": kind, "controller": "mffrls-mpc", "front": 1.0, "rear": 1.0, "load_kg": 1000.0, "seed": 0,
                "speed_mps": speed, "warm": False, "max_lateral_error_m": 0.03, "rms_lateral_error_m": 0.01,
                "steering_rate_rms": 0.5, "steering_cmd_rate_rms": 1.0, "oscillation": False,
                "solver_fallbacks": 0, "monitor": monitor, "monitor_at_s": at, "actuator": list(actuator)}
    rows = [row("dlc", rb.NOMINAL_ACTUATOR), row("straight", rb.NOMINAL_ACTUATOR, speed=29.0),
            row("straight", (1.0, 2.0), "oscillation", 12.34, speed=29.0), row("dlc", (1.0, 2.0))]
    s = rb.summarize(rows)
    assert s["controllers"]["mffrls-mpc"]["monitor_findings"] == 0
    assert s["actuator"]["dead x1 lag x2"]["mffrls-mpc"]["monitor_findings"] == 1
    assert s["monitor_runs"] == ["mffrls-mpc straight front 1 rear 1 +1000 kg seed 0 29 m/s dead time x1 lag x2: "
                                 "oscillation at 12.34 s"]
    table = rb.markdown_table(s)
    assert "(1 monitor)" in table and "actuator's plants): 1: mffrls-mpc straight" in table
