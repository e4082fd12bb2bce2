"""`pathtrackd replay`: real recordings made by others (in the folder $PATHTRACKD_DATA names,
or beside the checkout) through the daemon's estimator with the shipped signal maps.
Where the recordings are not on the machine the real-log tests are skipped; the map and
decoder rules below run everywhere."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pathtrackd.tools.replay import replay
from pathtrackd.tools.signal_map import MapError, MapState, j1939_not_available, load_map, shipped_maps, \
    toyota_checksum_ok

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PATHTRACKD_DATA", ROOT.parent / "shared" / "data"))
RAV4 = DATA / "comma2k19_rav4_2017" / "rav4_2017_bus0_candump.log"
TRUCK = DATA / "truck_sentry_kw_t270"
PARKED = DATA / "css_canedge_j1939_parked" / "00000001.MF4"
TOYOTA_DBC = DATA / "dbc" / "toyota_new_mc_pt_generated.dbc"
J1939_DBC = DATA / "dbc" / "j1939_subset_pathtrack.dbc"
needs_data = pytest.mark.skipif(not RAV4.exists(), reason=f"the recordings are not in {DATA} (set PATHTRACKD_DATA)")


@needs_data
def test_rav4_decodes_with_every_checksum_right_and_lands_in_a_plausible_mass():
    """Kerb mass 1656 kg plus occupants: 1500-2500 kg, confident; the Toyota checksums of
    every SPEED and GAS_PEDAL frame verify; sign conventions as the map's comments say."""
    res = replay(str(RAV4), "rav4_2017", str(TOYOTA_DBC))
    assert res.checksums_verified > 4000 and res.rejected.get("checksum", 0) == 0
    assert res.frames == 53800 and res.log_s == pytest.approx(60.0, abs=0.1)
    assert 1500 <= res.mass_estimate_kg <= 2500 and res.mass_confident, res.summary()
    assert res.estimator_updates > 500 and math.isfinite(res.mass_variance_kg2)
    assert res.brake_ticks == 0                                       # no brake press in this minute
    assert not res.engaged and "position" in res.engaged_reason
    print(f"RAV4: {res.mass_estimate_kg:.0f} kg +- {math.sqrt(res.mass_variance_kg2):.0f}, "
          f"{res.log_s / res.wall_s:.0f}x real time")


@needs_data
def test_rav4_sign_conventions_yaw_lateral_acceleration_and_longitudinal():
    """The mapped state follows ISO 8855 on this log: the yaw rate agrees with the steering
    angle, the lateral acceleration with V r, and the longitudinal accelerometer with the
    derivative of the speed (the bus's ACCEL_X and ACCEL_Y point the other way)."""
    import numpy as np

    from pathtrackd.tools.replay import load_log_dbc, read_frames
    smap = load_map("rav4_2017")
    db = load_log_dbc(smap, str(TOYOTA_DBC))
    by_id = {m.frame_id: m for m in db.messages if m.name in {n for n, _ in smap.signals}}
    ms, rows, next_t = MapState(smap), [], None
    for t, fid, data, _, _, _ in read_frames(str(RAV4)):
        m = by_id.get(fid)
        if m is None:
            continue
        data = data + bytes(max(0, m.length - len(data)))
        ms.update(m.name, {k: float(v) for k, v in m.decode(data[:m.length], decode_choices=False).items()}, t)
        next_t = t if next_t is None else next_t
        if t >= next_t:
            st, _ = ms.state(t)
            next_t += 0.05
            if st is not None:
                rows.append((t, st.speed_mps, st.yaw_rate_radps, st.lat_accel_mps2, st.steering_wheel_angle_rad,
                             st.long_accel_mps2))
    a = np.array(rows)
    t, v, r, ay, delta, ax = a.T
    assert np.corrcoef(r, delta)[0, 1] > 0.5
    assert np.corrcoef(ay, v * r)[0, 1] > 0.2
    dv = np.gradient(v, t)
    assert np.corrcoef(ax, dv)[0, 1] > 0.5


@needs_data
@pytest.mark.parametrize("log", ["normal_candump-l.log", "tsc1_candump-l.log"])
def test_truck_mass_between_3_5_and_12_t_with_its_variance_and_none_while_braking(log):
    """The J1939 truck: the estimate between 3.5 and 12 t with its variance; in tsc1.log the
    brake switch is on for about 9.5 s, and not one update happens while it is."""
    res = replay(str(TRUCK / log), "j1939_truck", str(J1939_DBC))
    assert res.rejected.get("not_available", 0) > 0                   # J1939's n/a values are dropped, counted
    assert 3500 <= res.mass_estimate_kg <= 12000 and 0 < res.mass_variance_kg2 < 1e5, res.summary()
    assert res.estimator_updates > 500
    if log.startswith("tsc1"):
        assert res.brake_ticks > 500 and res.brake_updates == 0
    print(f"{log}: {res.mass_estimate_kg:.0f} kg +- {math.sqrt(res.mass_variance_kg2):.0f}")


@needs_data
def test_parked_mf4_no_update_no_engagement():
    """ASAM MF4 (asammdf, the test extra), two channels, the J1939 one chosen: the truck
    idles at 0 km/h for two minutes, the map gives a state every tick, and the gating
    lets nothing through."""
    res = replay(str(PARKED), "j1939_truck", str(J1939_DBC), channel=1)
    assert res.states > 10000 and res.estimator_updates == 0 and not res.engaged
    assert res.mass_estimate_kg == pytest.approx(res.mass_prior_kg)


@needs_data
def test_replay_json_has_the_issues_fields():
    out = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "replay", str(TRUCK / "normal_candump-l.log"),
                          "--map", "j1939_truck", "--dbc", str(J1939_DBC), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for key in ("log_s", "wall_s", "frames", "rejected", "estimator_updates", "mass_estimate_kg",
                "mass_variance_kg2", "mass_confident", "engaged"):
        assert key in d, key
    assert isinstance(d["mass_confident"], bool) and isinstance(d["rejected"], dict)


def test_shipped_maps_load_and_a_bare_name_finds_them():
    assert {"rav4_2017", "j1939_truck"} <= set(shipped_maps())
    for name in shipped_maps():
        smap = load_map(name)
        assert {"speed_mps", "motor_torque_nm", "gear_ratio"} <= set(smap.rules), name
        assert smap.dbc_beside is not None and smap.dbc_beside.name == smap.dbc, name   # issue 24: shipped beside it


@needs_data
@pytest.mark.parametrize("log, name", [(RAV4, "rav4_2017"), (TRUCK / "normal_candump-l.log", "j1939_truck")])
def test_a_shipped_map_decodes_with_its_own_dbc_and_reports_the_road_load(log, name):
    """Issue 24: --map alone (the map's DBC ships beside it, the same file as the data's);
    issue 22: the replay reports the road load and whether it is confident."""
    out = subprocess.run([sys.executable, "-m", "pathtrackd.cli", "replay", str(log), "--map", name, "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["decoded"] > 1000 and d["estimator_method"] == "joint"
    assert math.isfinite(d["road_load_n"]) and d["road_load_std_n"] > 0.0 and isinstance(d["road_load_confident"], bool)
    shipped = load_map(name).dbc_beside.read_bytes()
    assert shipped == (DATA / "dbc" / load_map(name).dbc).read_bytes()


@needs_data
def test_the_report_shows_only_what_the_log_informs(tmp_path):
    """Issue 24: the truck's normal.log has no cornering sample and drops J1939 'not
    available' values; the RAV4 minute drops nothing: each report says what it leaves out."""
    from pathtrackd.tools.replay import report_panels, write_report
    truck = replay(str(TRUCK / "normal_candump-l.log"), "j1939_truck", None)
    panels, absent = report_panels(truck)
    assert panels == ["mass", "dropped"] and "understeer gradient" in absent[0]
    rav4 = replay(str(RAV4), "rav4_2017", None)
    panels, absent = report_panels(rav4)
    assert panels == ["mass", "understeer"] and absent == ["dropped frames (none of 53800 was dropped)"]
    pytest.importorskip("matplotlib")
    paths = write_report(rav4, tmp_path / "r")
    assert [p.name for p in paths] == ["replay.json", "replay.png"] and paths[1].stat().st_size > 10000


def test_a_map_whose_dbc_is_not_beside_it_asks_for_dbc(tmp_path):
    from pathtrackd.tools.replay import load_log_dbc
    m = tmp_path / "m.toml"
    m.write_text(resolve_map_text("j1939_truck"))
    with pytest.raises(MapError, match="j1939_subset_pathtrack.dbc, which is not beside it: give it with --dbc"):
        load_log_dbc(load_map(str(m)), None)


def resolve_map_text(name: str) -> str:
    from pathtrackd.tools.signal_map import resolve_map
    return resolve_map(name).read_text()


def test_a_bad_map_is_one_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[fields.speed]\nmessage = "A"\nsignal = "B"\n')
    with pytest.raises(MapError, match="fields.speed: not a ChassisState field"):
        load_map(str(bad))
    bad.write_text('[fields.gear_ratio]\nderived = "ratio"\nterms = [{ message = "A", signal = "B" }]\n')
    with pytest.raises(MapError, match="ratio takes 2..2 terms"):
        load_map(str(bad))
    with pytest.raises(MapError, match="no such map .*rav4_2017"):
        load_map("no_such_vehicle")


def test_j1939_not_available_and_toyota_checksum_hand_derived():
    assert j1939_not_available(0xFB, 8) and j1939_not_available(0xFF, 8) and not j1939_not_available(0xFA, 8)
    assert j1939_not_available(0xFB00, 16) and not j1939_not_available(0xFAFF, 16)
    assert j1939_not_available(3, 2) and j1939_not_available(2, 2) and not j1939_not_available(1, 2)
    # id 0x0B4, 8 bytes: 0xB4 + 0x00 + 8 + sum(first 7) = 0xB4 + 8 + 0x28 = 0xE4 (mod 256)
    data = bytes([0, 0, 0, 0, 0x1D, 0x0B, 0x00, 0xE4])
    assert toyota_checksum_ok(0x0B4, data) and not toyota_checksum_ok(0x0B4, data[:7] + b"\x00")
