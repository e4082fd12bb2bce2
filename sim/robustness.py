"""The robustness matrix (``pathtrackd sim robustness``): every controller on plants that are not its config.

Plants: front and rear cornering-stiffness factors in {0.6, 1.0, 1.4}^2 plus (1.2, 0.7),
each at 0, 500 and 1000 kg payload, with the field sensor profile. The controller keeps
its config throughout. Every nominal-plant figure is the worst of ``NOMINAL_SEEDS`` seeds
(the sensor noise makes one seed luck); the other plants take one seed each.

Cases: straight road at 20, 29 and 32 m/s with +1000 kg (sustained oscillation, max
lateral error, steering-wheel rate rms), the ISO 3888-1 lane change at 50 km/h on mu 0.5
and the 20 km/h roundabout at every load; for the estimators: the mass run (final error,
time to 2 %), the roundabout at constant speed (mass drift while unexcited) and 60 s of
mixed driving at every load (the learned understeer gradient against the plant's linear value).

The lane change runs twice: cold (the tyre learner at the config's prior, the vehicle's
first drive) and warm (the learner restored from the end of the mixed drive on the same
plant and load, as the daemon restores its state file: a vehicle that has driven before).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .runner import CONTROLLERS, RunOptions, run
from .sweep import SweepStats, sweep

STIFFNESS_FACTORS = (0.6, 1.0, 1.4)
PLANTS = tuple((f, r) for f in STIFFNESS_FACTORS for r in STIFFNESS_FACTORS) + ((1.2, 0.7),)
MB_PLANTS = tuple((f, f) for f in STIFFNESS_FACTORS)      # the multi-body model has one tyre for all four wheels
LOADS_KG = (0.0, 500.0, 1000.0)
STRAIGHT_SPEEDS_MPS = (20.0, 29.0, 32.0)
NOMINAL = (1.0, 1.0)
NOMINAL_SEEDS = 5
SENSORS = "field"
ORDER_TOLERANCE_M = 1e-6       # the ordering of the nominal lane change holds to a micrometre

# targets of the matrix (issue 14); "box" = every plant and load, "nominal" = the config's plant
TARGETS = {
    "straight_oscillations": 0,
    "monitor_findings": 0,                              # issue 21: no false trigger over the matrix
    "straight_max_lateral_error_m": 0.05,
    "straight_steering_rate_rms_nominal": 0.6,
    "straight_steering_rate_rms_box": 1.5,
    "dlc_max_lateral_error_m_nominal": 0.030,          # issue 20: 0.030 nominal, 0.06 over the box
    "dlc_max_lateral_error_m_box": 0.06,
    "dlc_warm_max_lateral_error_m_nominal": 0.030,
    "dlc_warm_max_lateral_error_m_box": 0.06,
    "roundabout_max_lateral_error_m_box": 0.10,
    "mass_drift_pct_unexcited": 1.0,
    "mass_final_error_pct": 0.5,
    "mass_converged_s": 1.0,
    "understeer_error_mradpmps2": 1.0,
    "actuator_dlc_warm_x1.5_m": 0.04,                   # issue 22: the lane change with the dead time x1.5, warm
    "actuator_dlc_warm_x2_m": 0.06,                     # ... and x2
    "actuator_delay_error_ms": 10.0,                    # the learned dead time against the plant's, 60 s mixed driving
}
# the steering actuator's plants (dead time factor, lag factor; issue 22), nominal tyres, +1000 kg
ACTUATOR_PLANTS = ((0.5, 1.0), (1.5, 1.0), (2.0, 1.0), (1.0, 0.5), (1.0, 2.0))
NOMINAL_ACTUATOR = (1.0, 1.0)


@dataclass(frozen=True)
class Case:
    """One simulation of the matrix."""

    kind: str                    # straight, dlc, roundabout, mass, drift, understeer
    controller: str
    front: float
    rear: float
    load_kg: float
    seed: int = 0
    speed_mps: float | None = None
    warm: bool = False           # dlc: the tyre learner restored from the mixed drive on this plant and load
    learned_tyres: tuple | None = None   # filled in by run_matrix from that drive
    plant_model: str = "own"     # sim.rig.PLANT_MODELS
    estimator: str = "joint"     # the daemon's; the paper's mass run takes the paper's ("mffrls")
    actuator: tuple = NOMINAL_ACTUATOR   # (dead time, lag) factors of the plant's steering actuator
    learned_delay: tuple | None = None   # dlc warm: the delay learner's state from the mixed drive
    mu: float | None = None      # road friction (None: the scenario's)
    sample: int | None = None    # the Monte Carlo sample it belongs to (sim/sweep.py), None in the matrix

    @property
    def nominal(self) -> bool:
        return (self.front, self.rear) == NOMINAL

    def options(self) -> RunOptions:
        scenario = {"drift": "roundabout", "understeer": "winding"}.get(self.kind, self.kind)
        scale = ({"tyre_stiffness": self.front} if self.plant_model == "mb"
                 else {"front_stiffness": self.front, "rear_stiffness": self.rear})
        if self.actuator != NOMINAL_ACTUATOR:
            scale = {**scale, "dead_time": self.actuator[0], "lag": self.actuator[1]}
        return RunOptions(scenario, controller=self.controller, estimator=self.estimator, load_kg=self.load_kg,
                          mu=self.mu, seed=self.seed,
                          speed_kmh=None if self.speed_mps is None else self.speed_mps * 3.6,
                          plant_scale=scale, plant_model=self.plant_model,
                          sensors=SENSORS, constant_speed=self.kind == "drift",
                          outlier_probability=0.05 if self.kind == "drift" else 0.01,
                          learned_tyres=self.learned_tyres, learned_delay=self.learned_delay)


def cases(controllers=CONTROLLERS, plants=PLANTS, loads=LOADS_KG, speeds=STRAIGHT_SPEEDS_MPS,
          nominal_seeds: int = NOMINAL_SEEDS, estimators: bool = True, plant_model: str = "own",
          actuators=ACTUATOR_PLANTS) -> list[Case]:
    """Every simulation of the matrix (a subset with smaller arguments), on ``plant_model``
    (``mb``: the multi-body model, its box the tyre factors of :data:`MB_PLANTS`)."""
    return [replace(c, plant_model=plant_model) for c in _cases(controllers, plants, loads, speeds, nominal_seeds,
                                                                 estimators, actuators)]


def _cases(controllers, plants, loads, speeds, nominal_seeds, estimators, actuators=ACTUATOR_PLANTS) -> list[Case]:
    out: list[Case] = []
    for c in controllers:
        for f, r in plants:
            seeds = range(nominal_seeds) if (f, r) == NOMINAL else (0,)
            for seed in seeds:
                out += [Case("straight", c, f, r, 1000.0, seed, v) for v in speeds]
                for load in loads:
                    out += [Case("dlc", c, f, r, load, seed), Case("roundabout", c, f, r, load, seed)]
                    if estimators:
                        out.append(Case("dlc", c, f, r, load, seed, warm=True))
    if estimators and NOMINAL in plants:                  # the actuator's plants: nominal tyres, +1000 kg
        for c in controllers:
            for act in actuators:
                out += [Case("straight", c, *NOMINAL, 1000.0, 0, 29.0, actuator=act),
                        Case("dlc", c, *NOMINAL, 1000.0, 0, actuator=act),
                        Case("dlc", c, *NOMINAL, 1000.0, 0, warm=True, actuator=act)]
        out += [Case("understeer", "mffrls-mpc", *NOMINAL, 1000.0, actuator=act) for act in actuators]
    if estimators:
        for f, r in plants:
            for load in loads:
                out += [Case("mass", "mffrls-mpc", f, r, load, estimator="mffrls"),
                        Case("drift", "mffrls-mpc", f, r, load),
                        Case("understeer", "mffrls-mpc", f, r, load)]
    return out


def run_case(case: Case) -> dict:
    """One case's figures (a flat dict: the case and its metrics)."""
    res = run(case.options())
    m, tr = res.metrics, res.traces
    row = {"kind": case.kind, "controller": case.controller, "front": case.front, "rear": case.rear,
           "plant_model": case.plant_model,
           "load_kg": case.load_kg, "seed": case.seed, "speed_mps": case.speed_mps, "warm": case.warm,
           "mu": m["mu"], "sample": case.sample,
           "max_lateral_error_m": m["max_lateral_error_m"], "rms_lateral_error_m": m["rms_lateral_error_m"],
           "steering_rate_rms": m["steering_rate_rms"], "steering_cmd_rate_rms": m["steering_cmd_rate_rms"],
           "oscillation": bool(m["oscillation"]), "mass_error_pct": m["mass_error_pct"],
           "mass_converged_s": m["mass_converged_s"], "solver_fallbacks": m["solver_fallbacks"],
           "monitor": m["monitor"], "monitor_at_s": m["monitor_at_s"], "actuator": list(case.actuator),
           "delay_dead_time_s": m["delay_dead_time_s"], "delay_plant_dead_time_s": m["delay_plant_dead_time_s"],
           "delay_confident": m["delay_confident"]}
    if case.kind == "drift":
        mass = tr["mass"]
        row["mass_drift_pct"] = float(100.0 * np.abs(mass / mass[0] - 1.0).max())
    if case.kind == "understeer":
        row["understeer_learned"] = m["understeer_gradient"]
        row["understeer_plant"] = m["plant_understeer_gradient"]
        row["understeer_error_mradpmps2"] = 1e3 * abs(m["understeer_gradient"] - m["plant_understeer_gradient"])
        row["understeer_confident"] = bool(tr["k_us_learned"][-1])
        row["learned_tyres"] = list(res.learned_tyres)
        row["learned_delay"] = list(res.learned_delay)
    return row


def run_matrix(case_list: list[Case], workers: int = 2, progress: bool = False, engine: str = "pool",
               cluster: str | None = None, out=None, resume: bool = False,
               stats: SweepStats | None = None) -> list[dict]:
    """Run every case, ``workers`` at a time (one per core), on ``engine`` (sim/sweep.py: the
    process pool or Dask, ``cluster`` an existing scheduler's address), streaming each row to
    the JSON-lines file ``out`` (``resume``: rows already there are not run again)."""
    bar = progress_bar(len(case_list), "robustness") if progress else None
    stats = stats if stats is not None else SweepStats()
    run_all = lambda items, again: sweep(run_case, items, engine, workers, cluster, out,   # noqa: E731
                                         resume=resume or again, bar=bar, stats=stats)
    # first everything that needs no earlier drive, then the warm lane changes with the tyre
    # learner's state from the mixed drive on their plant and load (run for them if not listed)
    first = [c for c in case_list if not c.warm]
    keys = {(c.front, c.rear, c.load_kg, c.actuator) for c in case_list if c.warm}
    listed = {(c.front, c.rear, c.load_kg, c.actuator) for c in first if c.kind == "understeer"}
    model = case_list[0].plant_model if case_list else "own"
    extra = [Case("understeer", "mffrls-mpc", f, r, load, plant_model=model, actuator=act)
             for f, r, load, act in sorted(keys - listed)]
    if bar is not None and extra:
        bar.total += len(extra)
    rows = run_all(first + extra, False)
    learned = {(r["front"], r["rear"], r["load_kg"], _actuator(r)): (tuple(r["learned_tyres"]),
                                                                    tuple(r["learned_delay"]))
               for r in rows if r["kind"] == "understeer"}
    rows = rows[:len(first)]
    warm = []
    for c in case_list:
        if c.warm:
            tyres, delay = learned[(c.front, c.rear, c.load_kg, c.actuator)]
            warm.append(replace(c, learned_tyres=tyres, learned_delay=delay))
    rows += run_all(warm, True)           # the same file: appended to, never started again
    if bar is not None:
        bar.close()
    return rows


def progress_bar(total: int, desc: str):
    """A tqdm bar (the [sim] extra), or None without it."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="run", desc=desc)


def run_pool(fn, items: list, workers: int, bar=None) -> list:
    """``[fn(item) for item in items]``, ``workers`` processes at a time (in order), advancing
    the progress ``bar`` (or None) per item."""
    return sweep(fn, items, "pool", workers, bar=bar)


def _actuator(row: dict) -> tuple:
    """A row's (dead time, lag) factors of the plant's actuator (rows of older runs: nominal)."""
    return tuple(row.get("actuator", NOMINAL_ACTUATOR))


def _worst(rows, key, **match):
    vals = [r[key] for r in rows if all(r[k] == v for k, v in match.items()) and r.get(key) is not None]
    return max(vals) if vals else None


def summarize(rows: list[dict]) -> dict:
    """Per controller: the worst figure over the box and over the nominal plant's seeds;
    for the estimators their worst figures; and which targets are met."""
    out: dict = {"controllers": {}, "estimators": {}, "targets": TARGETS}
    tyre_rows = [r for r in rows if _actuator(r) == NOMINAL_ACTUATOR]
    act_rows = [r for r in rows if _actuator(r) != NOMINAL_ACTUATOR]
    for c in sorted({r["controller"] for r in tyre_rows if r["kind"] in ("straight", "dlc", "roundabout")}):
        mine = [r for r in tyre_rows if r["controller"] == c]
        nom = [r for r in mine if (r["front"], r["rear"]) == NOMINAL]
        s = {
            "straight_oscillations": sum(r["oscillation"] for r in mine if r["kind"] == "straight"),
            "straight_max_lateral_error_m": _worst(mine, "max_lateral_error_m", kind="straight"),
            "straight_steering_rate_rms_nominal": _worst(nom, "steering_rate_rms", kind="straight"),
            "straight_steering_rate_rms_box": _worst(mine, "steering_rate_rms", kind="straight"),
            "straight_steering_cmd_rate_rms_nominal": _worst(nom, "steering_cmd_rate_rms", kind="straight"),
            "dlc_max_lateral_error_m_nominal": _worst(nom, "max_lateral_error_m", kind="dlc", load_kg=1000.0, warm=False),
            "dlc_max_lateral_error_m_box": _worst(mine, "max_lateral_error_m", kind="dlc", warm=False),
            "dlc_warm_max_lateral_error_m_nominal": _worst(nom, "max_lateral_error_m", kind="dlc", load_kg=1000.0,
                                                           warm=True),
            "dlc_warm_max_lateral_error_m_box": _worst(mine, "max_lateral_error_m", kind="dlc", warm=True),
            "roundabout_max_lateral_error_m_nominal": _worst(nom, "max_lateral_error_m", kind="roundabout"),
            "roundabout_max_lateral_error_m_box": _worst(mine, "max_lateral_error_m", kind="roundabout"),
            "solver_fallbacks": sum(r["solver_fallbacks"] for r in mine),
            "monitor_findings": sum(1 for r in mine if r["monitor"]),
        }
        out["controllers"][c] = s
    est = out["estimators"]
    est["mass_drift_pct_unexcited"] = _worst(rows, "mass_drift_pct", kind="drift")
    mass_rows = [r for r in rows if r["kind"] == "mass"]
    if mass_rows:
        est["mass_final_error_pct"] = max(abs(r["mass_error_pct"]) for r in mass_rows)
        conv = [r["mass_converged_s"] for r in mass_rows]
        est["mass_converged_s"] = None if any(v is None for v in conv) else max(conv)
    est["understeer_error_mradpmps2"] = _worst(rows, "understeer_error_mradpmps2", kind="understeer")
    est["understeer_unconfident"] = sum(1 for r in rows if r["kind"] == "understeer" and not r["understeer_confident"])
    if act_rows:
        act = out["actuator"] = {}
        for a in sorted({_actuator(r) for r in act_rows}):
            mine = [r for r in act_rows if _actuator(r) == a]
            plant = act[f"dead x{a[0]:g} lag x{a[1]:g}"] = {
                c: {"dlc_cold_m": _worst(mine, "max_lateral_error_m", kind="dlc", warm=False, controller=c),
                    "dlc_warm_m": _worst(mine, "max_lateral_error_m", kind="dlc", warm=True, controller=c),
                    "straight_m": _worst(mine, "max_lateral_error_m", kind="straight", controller=c),
                    "straight_oscillations": sum(r["oscillation"] for r in mine
                                                 if r["kind"] == "straight" and r["controller"] == c),
                    "monitor_findings": sum(1 for r in mine if r["controller"] == c and r["monitor"])}
                for c in sorted({r["controller"] for r in mine if r["kind"] != "understeer"})}
            drive = [r for r in mine if r["kind"] == "understeer"]
            if drive:
                plant["delay_error_ms"] = 1e3 * max(abs(r["delay_dead_time_s"] - r["delay_plant_dead_time_s"])
                                                    for r in drive)
                plant["delay_confident"] = all(r["delay_confident"] for r in drive)
        for k, key in (("dead x1.5 lag x1", "actuator_dlc_warm_x1.5_m"), ("dead x2 lag x1", "actuator_dlc_warm_x2_m")):
            if k in act and "mffrls-mpc" in act[k]:
                est[key] = act[k]["mffrls-mpc"]["dlc_warm_m"]
        errs = [v["delay_error_ms"] for v in act.values() if "delay_error_ms" in v]
        if errs:
            est["actuator_delay_error_ms"] = max(errs)
    out["monitor_runs"] = monitor_runs(rows)
    if any(r["controller"] == "stanley" for r in rows):
        out["baseline_losses"] = baseline_losses(rows)
    out["met"] = _targets_met(out)
    return out


def _case_name(r: dict) -> str:
    """A row's case in words: kind, plant, load, seed, speed, warm, actuator."""
    a = _actuator(r)
    return (f"{r['kind']} front {r['front']:g} rear {r['rear']:g} +{r['load_kg']:.0f} kg seed {r['seed']}"
            + (f" {r['speed_mps']:g} m/s" if r["speed_mps"] else "") + (" warm" if r["warm"] else "")
            + (f" dead time x{a[0]:g} lag x{a[1]:g}" if a != NOMINAL_ACTUATOR else ""))


def monitor_runs(rows: list[dict]) -> list[str]:
    """Every run of every row (the tyre box and the actuator's plants alike) in which the
    runtime monitor reported a finding: controller, case, the first finding and when."""
    return [f"{r['controller']} {_case_name(r)}: {r['monitor']}"
            + (f" at {r['monitor_at_s']:.2f} s" if r.get("monitor_at_s") is not None else "")
            for r in rows if r.get("monitor")]


def baseline_losses(rows: list[dict], controller: str = "mffrls-mpc", baseline: str = "stanley") -> list[str]:
    """The cases (kind, plant, load, seed, speed, warm) where ``controller`` is not better than
    the geometric ``baseline`` on max or on rms lateral error."""
    def key(r):
        return (r["kind"], r["front"], r["rear"], r["load_kg"], r["seed"], r["speed_mps"], r["warm"], _actuator(r))
    base = {key(r): r for r in rows if r["controller"] == baseline}
    out = []
    for r in rows:
        b = base.get(key(r)) if r["controller"] == controller else None
        if b is None or r["kind"] not in ("straight", "dlc", "roundabout"):
            continue
        if r["max_lateral_error_m"] >= b["max_lateral_error_m"] or r["rms_lateral_error_m"] >= b["rms_lateral_error_m"]:
            out.append(f"{_case_name(r)}: {r['max_lateral_error_m']:.3f}/{r['rms_lateral_error_m']:.3f} vs "
                       f"{b['max_lateral_error_m']:.3f}/{b['rms_lateral_error_m']:.3f} m")
    return out


def _targets_met(summary: dict) -> dict:
    met = {}
    for c, s in summary["controllers"].items():
        for key in ("straight_oscillations", "monitor_findings", "straight_max_lateral_error_m",
                    "straight_steering_rate_rms_nominal",
                    "straight_steering_rate_rms_box", "dlc_max_lateral_error_m_nominal", "dlc_max_lateral_error_m_box",
                    "dlc_warm_max_lateral_error_m_nominal", "dlc_warm_max_lateral_error_m_box",
                    "roundabout_max_lateral_error_m_box"):
            if s.get(key) is not None:
                met[f"{c}:{key}"] = s[key] <= TARGETS[key]
    est = summary["estimators"]
    for key in ("mass_drift_pct_unexcited", "mass_final_error_pct", "mass_converged_s", "understeer_error_mradpmps2",
                "actuator_dlc_warm_x1.5_m", "actuator_dlc_warm_x2_m", "actuator_delay_error_ms"):
        if key in est:
            met[key] = est[key] is not None and est[key] <= TARGETS[key]
    if "baseline_losses" in summary:
        met["mffrls-mpc_beats_stanley"] = not summary["baseline_losses"]
    for which in ("dlc", "dlc_warm"):
        nom = {c: s.get(f"{which}_max_lateral_error_m_nominal") for c, s in summary["controllers"].items()}
        if all(nom.get(c) is not None for c in CONTROLLERS):
            # within ORDER_TOLERANCE_M: with learned tyres the two MPCs build the same lateral model
            # (C/m and C/I_z measured), so their figures agree but for the floating-point order
            tol = ORDER_TOLERANCE_M
            met[f"{which}_order_mffrls-mpc<=mpc<=lqr"] = nom["mffrls-mpc"] <= nom["mpc"] + tol <= nom["lqr"] + 2 * tol
    return met


def _fmt(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def markdown_table(summary: dict) -> str:
    """The robustness table (docs/robustness.md)."""
    cs = list(summary["controllers"])
    lines = ["| figure (field sensors) | target | " + " | ".join(cs) + " |",
             "|---|---|" + "---|" * len(cs)]
    labels = [
        ("straight_oscillations", "straight 20/29/32 m/s, +1000 kg: sustained oscillations (box)"),
        ("straight_max_lateral_error_m", "straight: max lateral error, m (box)"),
        ("straight_steering_rate_rms_nominal", "straight: steering-wheel rate rms, rad/s (nominal)"),
        ("straight_steering_rate_rms_box", "straight: steering-wheel rate rms, rad/s (box)"),
        ("straight_steering_cmd_rate_rms_nominal", "straight: command rate rms, rad/s (nominal)"),
        ("dlc_max_lateral_error_m_nominal", "lane change 50 km/h, mu 0.5, +1000 kg, cold: max error, m (nominal)"),
        ("dlc_max_lateral_error_m_box", "lane change, cold: max error, m (box, 0/500/1000 kg)"),
        ("dlc_warm_max_lateral_error_m_nominal", "lane change, warm (tyres learned before): max error, m (nominal)"),
        ("dlc_warm_max_lateral_error_m_box", "lane change, warm: max error, m (box, 0/500/1000 kg)"),
        ("roundabout_max_lateral_error_m_nominal", "roundabout 20 km/h: max error, m (nominal)"),
        ("roundabout_max_lateral_error_m_box", "roundabout: max error, m (box)"),
        ("solver_fallbacks", "solver fallbacks"),
        ("monitor_findings", "runtime monitor findings (runs; false triggers, issue 21)"),
    ]
    for key, label in labels:
        target = TARGETS.get(key)
        row = [label, "-" if target is None else f"<= {target}"]
        row += [_fmt(summary["controllers"][c].get(key)) for c in cs]
        lines.append("| " + " | ".join(row) + " |")
    est = summary["estimators"]
    if est:
        lines += ["", "| estimator figure (MFFRLS, every plant and load) | target | worst |", "|---|---|---|"]
        for key, label in (("mass_drift_pct_unexcited", "mass drift while unexcited (roundabout at constant speed, 5 % outliers), %"),
                           ("mass_final_error_pct", "mass run: final error, %"),
                           ("mass_converged_s", "mass run: within 2 % after, s of excitation"),
                           ("understeer_error_mradpmps2", "learned K_us after 60 s mixed driving (every load): error, mrad/(m/s^2)"),
                           ("understeer_unconfident", "learner not confident after 60 s (plants)"),
                           ("actuator_dlc_warm_x1.5_m", "lane change warm, dead time x1.5 (MFFRLS+MPC), m"),
                           ("actuator_dlc_warm_x2_m", "lane change warm, dead time x2 (MFFRLS+MPC), m"),
                           ("actuator_delay_error_ms", "learned dead time against the plant's, worst, ms")):
            if key in est:
                lines.append(f"| {label} | {'<= ' + str(TARGETS[key]) if key in TARGETS else '0'} | {_fmt(est[key])} |")
    act = summary.get("actuator")
    if act:
        cs_a = sorted({c for v in act.values() for c in v if isinstance(v[c], dict)})
        lines += ["", "| steering actuator (nominal tyres, +1000 kg): lane change cold / warm, straight 29 m/s; max error, m "
                      "| " + " | ".join(cs_a) + " | dead time learned (60 s mixed), error ms |",
                  "|---|" + "---|" * (len(cs_a) + 1)]
        for name, v in act.items():
            cells = [(f"{_fmt(v[c]['dlc_cold_m'])} / {_fmt(v[c]['dlc_warm_m'])} / {_fmt(v[c]['straight_m'])}"
                      + (f" ({v[c]['straight_oscillations']} osc.)" if v[c]["straight_oscillations"] else "")
                      + (f" ({v[c]['monitor_findings']} monitor)" if v[c].get("monitor_findings") else ""))
                     if c in v else "-" for c in cs_a]
            d = _fmt(v.get("delay_error_ms"), 1) + ("" if v.get("delay_confident", True) else " (not confident)")
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {d} |")
    flagged = summary.get("monitor_runs")
    if flagged is not None:
        lines += ["", f"Runs with a runtime monitor finding, every row (the tyre box and the actuator's plants): "
                      f"{len(flagged)}" + (": " + "; ".join(flagged) if flagged else "")]
    losses = summary.get("baseline_losses")
    if losses is not None:
        lines += ["", f"MFFRLS+MPC against the geometric baseline (Stanley): better on max and rms lateral error in "
                      f"every case but {len(losses)}" + (": " + "; ".join(losses) if losses else "")]
    missed = [k for k, ok in summary["met"].items() if not ok]
    lines += ["", "targets met: " + ("all" if not missed else f"all but {', '.join(missed)}"), ""]
    return "\n".join(lines)


def plot_matrix(rows: list[dict], path) -> None:
    """Heat maps of the worst lateral error per plant (front x rear factor), per controller and case."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = ("straight", "dlc", "roundabout")
    cs = sorted({r["controller"] for r in rows if r["kind"] in kinds})
    fig, axes = plt.subplots(len(kinds), len(cs), figsize=(4 * len(cs), 3.4 * len(kinds)), squeeze=False)
    fronts = sorted({r["front"] for r in rows})
    rears = sorted({r["rear"] for r in rows})
    for i, kind in enumerate(kinds):
        for j, c in enumerate(cs):
            grid = np.full((len(rears), len(fronts)), math.nan)
            for r in rows:
                if r["kind"] == kind and r["controller"] == c:
                    a, b = rears.index(r["rear"]), fronts.index(r["front"])
                    grid[a, b] = np.nanmax([grid[a, b], r["max_lateral_error_m"]])
            ax = axes[i][j]
            im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0.0)
            ax.set_xticks(range(len(fronts)), [f"{f:g}" for f in fronts])
            ax.set_yticks(range(len(rears)), [f"{f:g}" for f in rears])
            for (a, b), v in np.ndenumerate(grid):
                if math.isfinite(v):
                    ax.text(b, a, f"{v:.3f}", ha="center", va="center", color="w", fontsize=7)
            ax.set_title(f"{c}: {kind}, worst max |e_d| (m)", fontsize=9)
            ax.set_xlabel("front stiffness factor")
            ax.set_ylabel("rear stiffness factor")
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
