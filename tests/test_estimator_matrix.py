"""The estimator matrix's summary (sim/estimator_matrix.py): what each target judges, on rows
written out here (the runs themselves are in tests/test_sim.py)."""

from pathtrackd.sim import estimator_matrix as em


def row(rolling, grade, err, accel=0.8, estimator="joint", excited=2.0, drift=0.1, road=5.0, confident=True):
    return {"rolling": rolling, "grade_pct": grade, "load_kg": 1000.0, "accel_mps2": accel, "estimator": estimator,
            "plant_model": "own", "mass_error_pct": err, "mass_confident": confident, "mass_std_kg": 20.0,
            "mass_excited_to_2pct_s": excited, "mass_unexcited_drift_pct": drift, "road_load_n": 400.0,
            "road_load_true_n": 395.0, "road_load_error_pct": road, "road_load_confident": True}


def test_the_summary_takes_the_worst_cell_and_the_grade_effect_against_the_level_road():
    rows = [row(1.0, 0.0, 0.1), row(1.0, 4.0, 0.5), row(1.0, -4.0, -0.1), row(2.0, 0.0, -0.8, road=-25.0),
            row(2.0, 4.0, -0.7, excited=None, confident=False)]
    s = em.summarize(rows)["own:joint"]
    assert s["mass_final_error_pct"] == 0.8 and s["mass_final_error_pct_nominal"] == 0.1
    assert abs(s["grade_effect_pct"] - 0.4) < 1e-12             # +4 % at x1: 0.5 against the level 0.1
    assert s["mass_excited_to_2pct_s"] is None                   # one cell never within 2 %: never
    assert s["road_load_error_pct"] == 25.0 and s["unconfident"] == 1
    assert s["met"] == {"mass_final_error_pct": True, "mass_final_error_pct_nominal": True,
                        "mass_excited_to_2pct_s": False, "mass_unexcited_drift_pct": True,
                        "road_load_error_pct": False, "grade_effect_pct": False}
    table = em.markdown_table(em.summarize(rows))
    assert "| grade_effect_pct | 0.3 | **0.40** |" in table and "| mass_excited_to_2pct_s | 3 | never |" in table


def test_the_matrix_is_the_issues_cells():
    cells = em.cells("mb")
    assert len(cells) == 2 * 3 * 3 * 3 * 2 and {c.plant_model for c in cells} == {"mb"}
    opts = cells[0].options()
    assert opts.scenario == "drive" and opts.sensors == "field" and "rolling_resistance" in opts.plant_scale
