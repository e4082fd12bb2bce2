"""The estimator matrix (``pathtrackd sim estimators``, issue 22): the mass under a road load
and a grade the config does not know.

Cells: the plant's rolling resistance x0.5 / x1 / x2 of the file's, grade -4 / 0 / +4 %,
payload 0 / 500 / 1000 kg, each on the ``drive`` cycle (ordinary driving: pulls at 0.8 or
3 m/s^2 with coasts and cruises between, then 10 s of cruise), field sensors, one seed; on
our plant and the multi-body one; the daemon's estimator (``joint``) and the paper's
(``mffrls``, which takes the file's road load) side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

from .robustness import run_pool
from .runner import RunOptions, run

ROLLING_FACTORS = (0.5, 1.0, 2.0)
GRADES_PCT = (-4.0, 0.0, 4.0)
LOADS_KG = (0.0, 500.0, 1000.0)
ACCELS_MPS2 = (0.8, 3.0)
ESTIMATORS = ("joint", "mffrls")
SEED = 1

TARGETS = {                                   # issue 22
    "mass_final_error_pct": 1.0,              # every cell
    "mass_final_error_pct_nominal": 0.5,      # rolling x1, level road
    "mass_excited_to_2pct_s": 3.0,            # at 0.8 m/s^2
    "mass_unexcited_drift_pct": 1.0,
    "road_load_error_pct": 20.0,
    "grade_effect_pct": 0.3,                  # |error at +-4 %  - error on the level|, same cell otherwise
}


@dataclass(frozen=True)
class Cell:
    rolling: float
    grade_pct: float
    load_kg: float
    accel_mps2: float
    estimator: str
    plant_model: str = "own"

    def options(self) -> RunOptions:
        return RunOptions("drive", estimator=self.estimator, load_kg=self.load_kg, accel_mps2=self.accel_mps2,
                          grade_pct=self.grade_pct, plant_scale={"rolling_resistance": self.rolling},
                          plant_model=self.plant_model, sensors="field", seed=SEED)


def cells(plant_model: str = "own", estimators=ESTIMATORS, rolling=ROLLING_FACTORS, grades=GRADES_PCT,
          loads=LOADS_KG, accels=ACCELS_MPS2) -> list[Cell]:
    return [Cell(f, g, m, a, e, plant_model) for e in estimators for a in accels for f in rolling
            for g in grades for m in loads]


def run_cell(cell: Cell) -> dict:
    m = run(cell.options()).metrics
    keys = ("mass_error_pct", "mass_confident", "mass_std_kg", "mass_excited_to_2pct_s", "mass_unexcited_drift_pct",
            "road_load_n", "road_load_true_n", "road_load_error_pct", "road_load_confident")
    return {"rolling": cell.rolling, "grade_pct": cell.grade_pct, "load_kg": cell.load_kg,
            "accel_mps2": cell.accel_mps2, "estimator": cell.estimator, "plant_model": cell.plant_model,
            **{k: m[k] for k in keys}}


def run_cells(cell_list: list[Cell], workers: int = 2, progress: bool = False) -> list[dict]:
    bar = None
    if progress:
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(cell_list), unit="run", desc="estimators")
        except ImportError:
            bar = None
    rows = run_pool(run_cell, cell_list, workers, bar)
    if bar:
        bar.close()
    return rows


def summarize(rows: list[dict]) -> dict:
    """Per plant model and estimator: the worst figures over the cells, and the targets met."""
    out = {}
    for key in sorted({(r["plant_model"], r["estimator"]) for r in rows}):
        mine = [r for r in rows if (r["plant_model"], r["estimator"]) == key]
        level = {(r["rolling"], r["load_kg"], r["accel_mps2"]): r["mass_error_pct"] for r in mine
                 if r["grade_pct"] == 0.0}
        grade = [abs(r["mass_error_pct"] - level[(r["rolling"], r["load_kg"], r["accel_mps2"])]) for r in mine
                 if r["grade_pct"] != 0.0 and (r["rolling"], r["load_kg"], r["accel_mps2"]) in level]
        slow = [r["mass_excited_to_2pct_s"] for r in mine if r["accel_mps2"] == min(ACCELS_MPS2)]
        road = [abs(r["road_load_error_pct"]) for r in mine if r["road_load_error_pct"] is not None]
        s = {
            "cells": len(mine),
            "mass_final_error_pct": max(abs(r["mass_error_pct"]) for r in mine),
            "mass_final_error_pct_nominal": max((abs(r["mass_error_pct"]) for r in mine
                                                 if r["rolling"] == 1.0 and r["grade_pct"] == 0.0), default=None),
            "mass_excited_to_2pct_s": None if (not slow or any(v is None for v in slow)) else max(slow),
            "mass_unexcited_drift_pct": max(r["mass_unexcited_drift_pct"] for r in mine),
            "road_load_error_pct": max(road) if road else None,
            "grade_effect_pct": max(grade) if grade else None,
            "unconfident": sum(1 for r in mine if not r["mass_confident"]),
        }
        s["met"] = {k: s[k] is not None and s[k] <= t for k, t in TARGETS.items()}
        out[f"{key[0]}:{key[1]}"] = s
    return out


def markdown_table(summary: dict) -> str:
    cols = list(summary)
    lines = ["| figure (worst over the cells) | target | " + " | ".join(cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for k, t in TARGETS.items():
        vals = []
        for c in cols:
            v = summary[c][k]
            vals.append("never" if v is None else (f"**{v:.2f}**" if v > t else f"{v:.2f}"))
        lines.append(f"| {k} | {t:g} | " + " | ".join(vals) + " |")
    lines.append("| cells not confident at the end | 0 | " + " | ".join(str(summary[c]["unconfident"]) for c in cols)
                 + " |")
    return "\n".join(lines) + "\n"
