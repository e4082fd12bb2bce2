"""The road table (``pathtrackd sim road``): the robustness issue's targets on both plants.

Each scenario runs with the field sensors on our plant (``own``) and on the CommonRoad
multi-body model (``mb``, ``plant_mb.py``), for the MPCs, LQR and the geometric baseline
(Stanley). The lane change on the nominal plant is the worst of ``seeds`` seeds; the
others take seed 0. Paths carry the exact per-point heading and curvature of their
geometry (``geometry="exact"``, as a planner publishes them) unless ``geometry`` says
otherwise. Rows: the max and rms true lateral error (m); the path steps add the overshoot
past the new path, the error 2.5 s after each step and the steering wheel's reversals.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from .runner import RunOptions, run

PLANTS = ("own", "mb")
ROAD_CONTROLLERS = ("mffrls-mpc", "mpc", "lqr", "stanley")

# (name, scenario, speed km/h or None, constant speed): the cases
CASES = (
    ("dlc", "dlc", None, False),
    ("dlc-falcone", "dlc", None, False),
    ("highway", "highway", None, True),
    ("roundabout", "roundabout", None, False),
    ("straight-20", "straight", 72.0, False),
    ("straight-29", "straight", 104.4, False),
    ("straight-32", "straight", 115.2, False),
    ("step1.0-30", "step", 30.0, True),
    ("step1.0-50", "step", 50.0, True),
    ("step0.5-30", "step0.5", 30.0, True),
    ("step0.5-50", "step0.5", 50.0, True),
)

TARGETS = {            # max lateral error (m) per case, both plants, the MPCs (issue 20)
    "dlc": 0.030, "dlc-falcone": 0.15, "highway": 0.02, "roundabout": 0.05,
    "straight-20": 0.02, "straight-29": 0.02, "straight-32": 0.02,
}
STEP_TARGETS = {"step1.0": 0.10, "step0.5": 0.05}      # overshoot (m)


@dataclass(frozen=True)
class RoadCase:
    name: str
    scenario: str
    speed_kmh: float | None
    constant_speed: bool
    plant: str
    controller: str
    seed: int = 0
    geometry: str = "exact"

    def options(self) -> RunOptions:
        return RunOptions(self.scenario, controller=self.controller, seed=self.seed, speed_kmh=self.speed_kmh,
                          shape="falcone" if self.name == "dlc-falcone" else "iso", sensors="field",
                          constant_speed=self.constant_speed, plant_model=self.plant, geometry=self.geometry)


def road_cases(plants=PLANTS, controllers=ROAD_CONTROLLERS, seeds: int = 5, names=None,
               geometry: str = "exact") -> list[RoadCase]:
    out = []
    for name, scenario, speed, const in CASES:
        if names and name not in names:
            continue
        for plant in plants:
            for c in controllers:
                for seed in range(seeds if name == "dlc" else 1):
                    out.append(RoadCase(name, scenario, speed, const, plant, c, seed, geometry))
    return out


def run_road_case(case: RoadCase) -> dict:
    m = run(case.options()).metrics
    row = {"case": case.name, "plant": case.plant, "controller": case.controller, "seed": case.seed,
           "max_lateral_error_m": m["max_lateral_error_m"], "rms_lateral_error_m": m["rms_lateral_error_m"],
           "steering_rate_rms": m["steering_rate_rms"], "oscillation": bool(m["oscillation"])}
    for k in ("step_overshoot_m", "step_settle_error_m", "step_reversals"):
        if k in m:
            row[k] = m[k]
    return row


def run_road(cases: list[RoadCase], workers: int = 2) -> list[dict]:
    if workers <= 1:
        return [run_road_case(c) for c in cases]
    with ProcessPoolExecutor(workers) as ex:
        return list(ex.map(run_road_case, cases))


def worst(rows: list[dict]) -> list[dict]:
    """One row per (case, plant, controller): the worst seed's figures."""
    out: dict[tuple, dict] = {}
    for r in rows:
        key = (r["case"], r["plant"], r["controller"])
        best = out.get(key)
        if best is None or r["max_lateral_error_m"] > best["max_lateral_error_m"]:
            out[key] = r
    return list(out.values())


def markdown(rows: list[dict]) -> str:
    """The table: one line per case and plant, the controllers side by side (max / rms m; steps:
    overshoot / error 2.5 s after / reversals)."""
    rows = worst(rows)
    ctrls = [c for c in ROAD_CONTROLLERS if any(r["controller"] == c for r in rows)]
    lines = ["| case | plant | " + " | ".join(ctrls) + " | target |", "|---" * (len(ctrls) + 3) + "|"]
    by = {(r["case"], r["plant"], r["controller"]): r for r in rows}
    for name, *_ in CASES:
        for plant in PLANTS:
            cells = []
            for c in ctrls:
                r = by.get((name, plant, c))
                if r is None:
                    cells.append("")
                elif "step_overshoot_m" in r:
                    cells.append(f"{r['step_overshoot_m']:.3f} / {r['step_settle_error_m']:.3f} / {r['step_reversals']}")
                else:
                    cells.append(f"{r['max_lateral_error_m']:.3f} / {r['rms_lateral_error_m']:.3f}"
                                 + (" osc" if r["oscillation"] else ""))
            if not any(cells):
                continue
            target = TARGETS.get(name)
            step = STEP_TARGETS.get(name.split("-")[0])
            tgt = f"<= {target:.3f}" if target else (f"overshoot <= {step:.2f}, <= 0.05 at 2.5 s, <= 1" if step else "")
            lines.append(f"| {name} | {plant} | " + " | ".join(cells) + f" | {tgt} |")
    return "\n".join(lines) + "\n"
