"""The paper's experiments as scenarios: mass estimation run, double lane change, roundabout."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pathtrackd.daemon.core.path import ReferencePath

from .driver import DriveCycle, SpeedProfile

KMH = 1.0 / 3.6

# ISO 3888-1 double lane change, cone layout (sections along x, m) for a vehicle of width w:
# 1: 0..15, lane width 1.1 w + 0.25; 2: 15..45 (transition); 3: 45..70, lane w + 1,
# its right edge 1 m left of lane 1's left edge; 4: 70..95; 5: 95..110, lane 1.3 w + 0.25.
ISO_SECTIONS = (15.0, 45.0, 70.0, 95.0, 110.0)


def iso3888_lanes(vehicle_width_m: float):
    """[(x_from, x_to, y_centre, half_width)] of the gated sections of ISO 3888-1."""
    w = vehicle_width_m
    w1, w3, w5 = 1.1 * w + 0.25, w + 1.0, 1.3 * w + 0.25
    y3 = w1 / 2 + 1.0 + w3 / 2
    return [(0.0, 15.0, 0.0, w1 / 2), (45.0, 70.0, y3, w3 / 2), (95.0, 110.0, 0.0, w5 / 2)]


def iso3888_offset(x_rel: np.ndarray, offset_m: float = 3.5, transition_m: float = 30.0) -> np.ndarray:
    """Lateral offset (m) of the default DLC reference: raised-cosine transitions of
    ``transition_m`` centred on sections 2 and 4 (so each starts 2.5 m inside the gate
    before it), a hold of ``offset_m`` through section 3."""
    out_start = 30.0 - transition_m / 2
    back_start = 82.5 - transition_m / 2
    u1 = np.clip((x_rel - out_start) / transition_m, 0.0, 1.0)
    u2 = np.clip((x_rel - back_start) / transition_m, 0.0, 1.0)
    return offset_m * 0.5 * (1.0 - np.cos(np.pi * u1)) - offset_m * 0.5 * (1.0 - np.cos(np.pi * u2))


def falcone_offset(x_rel: np.ndarray) -> np.ndarray:
    """The tanh double lane change of Falcone et al. (2007), a stress case at 50 km/h."""
    z1 = 2.4 / 25.0 * (x_rel - 27.19) - 1.2
    z2 = 2.4 / 21.95 * (x_rel - 56.46) - 1.2
    return 4.05 / 2.0 * (1.0 + np.tanh(z1)) - 5.7 / 2.0 * (1.0 + np.tanh(z2))


def turtle(segments, spacing_m: float = 0.25, x0=0.0, y0=0.0, psi0=0.0, exact: bool = False):
    """Points of a path of segments (length m, curvature at start, curvature at end), curvature linear.

    ``exact``: also the heading (rad) and curvature (1/m) of the geometry at each point, as
    a planner publishes them (a curvature step where segments join)."""
    xs, ys, hs, ks = [x0], [y0], [psi0], [segments[0][1] if segments else 0.0]
    x, y, psi = x0, y0, psi0
    for length, k0, k1 in segments:
        n = max(1, int(round(length / spacing_m)))
        h = length / n
        for i in range(n):
            ka = k0 + (k1 - k0) * (i + 0.5) / n
            psi_mid = psi + 0.5 * h * ka
            x += h * math.cos(psi_mid)
            y += h * math.sin(psi_mid)
            psi += h * ka
            xs.append(x)
            ys.append(y)
            hs.append(psi)
            ks.append(k0 + (k1 - k0) * (i + 1) / n)
    if exact:
        return np.array(xs), np.array(ys), np.array(hs), np.array(ks)
    return np.array(xs), np.array(ys)


def offset_path(x: np.ndarray, y_of, exact: bool, curvature_smoothing_m: float = 1.0) -> ReferencePath:
    """The path y = y_of(x) along x; ``exact``: with the heading atan(y') and the curvature
    y'' / (1 + y'^2)^1.5 of the geometry per point (derivatives by a 1 mm central
    difference of y_of), as a planner publishes them; else both derived from the points."""
    y = y_of(x)
    if not exact:
        return ReferencePath(x, y, curvature_smoothing_m=curvature_smoothing_m)
    h = 1e-3
    yp = (y_of(x + h) - y_of(x - h)) / (2 * h)
    ypp = (y_of(x + h) - 2 * y + y_of(x - h)) / (h * h)
    return ReferencePath(x, y, heading=np.arctan(yp), curvature=ypp / (1.0 + yp * yp) ** 1.5)


@dataclass
class Scenario:
    name: str
    path: ReferencePath
    profile: SpeedProfile
    duration_s: float
    metric_from_m: float = 0.0                 # station window of the reported errors
    metric_to_m: float = math.inf
    default_load_kg: float = 0.0
    default_mu: float = 1.0
    notes: dict = field(default_factory=dict)
    path_updates: tuple = ()                   # ((t_s, ReferencePath), ...): the planner re-plans (the road stays)


def mass_scenario(speed_kmh: float | None = None) -> Scenario:
    """Level straight road, 3 m/s^2 (paper 4.1.1), 20 s: accelerate from 3 m/s to 24 m/s
    (or ``speed_kmh``), brake at 3 m/s^2 to 8 m/s, accelerate again. A van cannot hold
    3 m/s^2 for 20 s (that would be 63 m/s); the estimator learns in the driving phases
    and holds while braking."""
    x = np.arange(0.0, 12000.0, 4.0)            # 12 km: long enough for a 10-minute soak drive
    target = (speed_kmh * KMH) if speed_kmh else 24.0
    return Scenario("mass", ReferencePath(x, np.zeros_like(x)), SpeedProfile(3.0, target, 3.0, low_mps=8.0), 20.0)


def drive_scenario(accel_mps2: float = 0.8) -> Scenario:
    """Ordinary driving on a straight road (issue 22's estimator matrix): 2 s of cruise at
    5 m/s, then three pulls at ``accel_mps2`` of 4.8 m/s each (6 s at 0.8 m/s^2, 1.6 s at 3),
    a 3 s coast after the first two and 2 s of cruise before the next pull, then 10 s of
    cruise (nothing excites the mass: it must not drift). The plant has one gear, so the
    gear changes of a van are left out; the coasts stand for the lifts of the throttle."""
    pull = (4.8 / accel_mps2, accel_mps2)
    phases = ((2.0, 0.0), pull, (3.0, None), (2.0, 0.0), pull, (3.0, None), (2.0, 0.0), pull, (10.0, 0.0))
    duration = sum(d for d, _ in phases)
    x = np.arange(0.0, 12000.0, 4.0)
    return Scenario("drive", ReferencePath(x, np.zeros_like(x)), DriveCycle(5.0, phases), duration,
                    notes={"accel_mps2": accel_mps2, "unexcited_from_s": duration - 10.0})


def dlc_scenario(speed_kmh: float | None = None, shape: str = "iso", vehicle_width_m: float = 2.18,
                 exact: bool = False) -> Scenario:
    """ISO 3888-1 double lane change after a run-up at 1.5 m/s^2 (within the wet road's traction,
    so the estimator sees honest data)."""
    v = (speed_kmh or 50.0) * KMH
    run_up = 120.0
    x = np.arange(0.0, run_up + 180.0, 0.25)
    offset = iso3888_offset if shape == "iso" else falcone_offset
    path = offset_path(x, lambda xs: offset(xs - run_up), exact)
    duration = (run_up + 150.0) / v + 6.0
    return Scenario("dlc" if shape == "iso" else "dlc-falcone", path, SpeedProfile(1.0, v, 1.5), duration,
                    metric_from_m=run_up, metric_to_m=run_up + 140.0, default_load_kg=1000.0, default_mu=0.5,
                    notes={"run_up_m": run_up, "shape": shape, "lanes": iso3888_lanes(vehicle_width_m)})


def roundabout_scenario(speed_kmh: float | None = None, exact: bool = False) -> Scenario:
    """Straight road into a roundabout (right-hand traffic, counter-clockwise), leaving at the
    third exit (a net left turn of 90 deg): entry flare R 12 m, circle R 18 m, exit flare R 12 m,
    joined by 6 m clothoids."""
    v = (speed_kmh or 20.0) * KMH
    ke, kc = -1.0 / 12.0, 1.0 / 18.0
    turn_flares = 2 * (ke * 3.0 + ke * 6.0 + (ke + kc) / 2 * 6.0)
    circle = (math.pi / 2 - turn_flares) / kc
    segs = [(60.0, 0, 0), (6.0, 0, ke), (6.0, ke, ke), (6.0, ke, kc), (circle, kc, kc),
            (6.0, kc, ke), (6.0, ke, ke), (6.0, ke, 0), (60.0, 0, 0)]
    path = ReferencePath(*turtle(segs, exact=exact))
    return Scenario("roundabout", path, SpeedProfile(1.0, v, 1.5), path.length_m / v - 6.0,
                    metric_from_m=20.0, default_load_kg=1000.0, default_mu=1.0,
                    notes={"circle_length_m": circle})


def straight_scenario(speed_kmh: float | None = None) -> Scenario:
    """Straight road at high speed (the robustness matrix): from 15 m/s accelerate at
    1 m/s^2 to the target (default 29 m/s), then hold it for 15 s. Nothing but sensor
    noise excites the lateral loop, so a growing or sustained oscillation is the loop's own."""
    v = (speed_kmh * KMH) if speed_kmh else 29.0
    start = min(15.0, v)
    duration = (v - start) / 1.0 + 15.0
    length = v * duration + 200.0
    x = np.arange(0.0, length, 2.0)
    return Scenario("straight", ReferencePath(x, np.zeros_like(x)), SpeedProfile(start, v, 1.0), duration,
                    metric_from_m=2.0 * start, default_load_kg=1000.0, default_mu=1.0,
                    notes={"oscillation_window_s": 5.0})


def winding_scenario(speed_kmh: float | None = None, exact: bool = False) -> Scenario:
    """Mixed driving for the tyre learner: about 60 s at 15 m/s (or ``speed_kmh``) on a
    road of left and right curves (R 60..150 m, lateral acceleration 1.5..3.8 m/s^2),
    joined by 20 m clothoids and short straights."""
    v = (speed_kmh or 54.0) * KMH
    segs = [(40.0, 0, 0)]
    for radius, arc in ((120.0, 70.0), (-80.0, 60.0), (150.0, 60.0), (-60.0, 45.0), (90.0, 60.0),
                        (-120.0, 70.0), (70.0, 50.0), (-150.0, 60.0)):
        k = 1.0 / radius
        segs += [(20.0, 0, k), (arc, k, k), (20.0, k, 0), (15.0, 0, 0)]
    path = ReferencePath(*turtle(segs, spacing_m=0.5, exact=exact))
    return Scenario("winding", path, SpeedProfile(v, v, 1.0), min(path.length_m / v - 2.0, 62.0),
                    default_load_kg=0.0, default_mu=1.0)


def highway_scenario(speed_kmh: float | None = None, exact: bool = False) -> Scenario:
    """A 3.5 m highway lane change at 80 km/h (or ``speed_kmh``) on a dry road: a raised-cosine
    transition over 100 m after 200 m at speed, then 150 m in the new lane."""
    v = (speed_kmh or 80.0) * KMH
    start = 200.0
    x = np.arange(0.0, start + 450.0, 0.5)

    def y_of(xs):
        u = np.clip((xs - start) / 100.0, 0.0, 1.0)
        return 3.5 * 0.5 * (1.0 - np.cos(np.pi * u))
    path = offset_path(x, y_of, exact)
    return Scenario("highway", path, SpeedProfile(v, v, 1.0), (start + 260.0) / v, metric_from_m=start - 20.0,
                    metric_to_m=start + 250.0, default_load_kg=1000.0, default_mu=1.0)


STEP_AT_S = 3.0          # the path steps sideways at this time ...
STEP_HOLD_S = 4.0        # ... and back after this long
STEP_SETTLE_S = 2.5      # within STEP_SETTLE_M of the new path this long after each step
STEP_SETTLE_M = 0.05


def step_scenario(speed_kmh: float | None = None, offset_m: float = 1.0, exact: bool = False) -> Scenario:
    """A straight road at constant speed (default 30 km/h) whose planned path steps ``offset_m``
    to the left at :data:`STEP_AT_S` and back :data:`STEP_HOLD_S` later: the path message changes, the
    road does not (a re-plan). Judged on the overshoot past the new path, the error
    :data:`STEP_SETTLE_S` after each step and the steering wheel's reversals."""
    v = (speed_kmh or 30.0) * KMH
    duration = STEP_AT_S + 2 * STEP_HOLD_S
    x = np.arange(-20.0, v * duration + 200.0, 1.0)
    path = ReferencePath(x, np.zeros_like(x))
    shifted = ReferencePath(x, np.full_like(x, offset_m),
                            **({"heading": np.zeros_like(x), "curvature": np.zeros_like(x)} if exact else {}))
    return Scenario(f"step{offset_m:g}", path, SpeedProfile(v, v, 1.0), duration, default_load_kg=1000.0,
                    default_mu=1.0, notes={"offset_m": offset_m},
                    path_updates=((STEP_AT_S, shifted), (STEP_AT_S + STEP_HOLD_S, path)))


SCENARIOS = ("mass", "drive", "dlc", "roundabout", "straight", "winding", "highway", "step", "step0.5")
PATH_GEOMETRY = ("points", "exact")     # the path's heading and curvature derived from its points, or published


def make_scenario(name: str, speed_kmh: float | None = None, shape: str = "iso", vehicle_width_m: float = 2.18,
                  geometry: str = "points", accel_mps2: float | None = None):
    """Scenario ``name`` of :data:`SCENARIOS` (``accel_mps2``: the ``drive`` cycle's pulls); ``geometry`` (:data:`PATH_GEOMETRY`): ``exact``
    publishes each point's heading and curvature as a planner would."""
    if geometry not in PATH_GEOMETRY:
        raise ValueError(f"unknown path geometry '{geometry}' ({', '.join(PATH_GEOMETRY)})")
    exact = geometry == "exact"
    if name == "mass":
        return mass_scenario(speed_kmh)
    if name == "drive":
        return drive_scenario(accel_mps2 or 0.8)
    if name == "dlc":
        return dlc_scenario(speed_kmh, shape, vehicle_width_m, exact)
    if name == "roundabout":
        return roundabout_scenario(speed_kmh, exact)
    if name == "straight":
        return straight_scenario(speed_kmh)
    if name == "winding":
        return winding_scenario(speed_kmh, exact)
    if name == "highway":
        return highway_scenario(speed_kmh, exact)
    if name in ("step", "step0.5"):
        return step_scenario(speed_kmh, 1.0 if name == "step" else 0.5, exact)
    raise ValueError(f"unknown scenario '{name}' ({', '.join(SCENARIOS)})")
