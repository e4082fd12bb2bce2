"""Configuration: shipped files, defaults, overrides, and one-line errors."""

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pathtrackd.cli import main
from pathtrackd.daemon.config import Config, ConfigError, config_from_dict, dump_toml, load_config

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "config").glob("*.toml"))


def test_both_vehicle_files_are_shipped_and_complete():
    assert {p.name for p in SHIPPED} >= {"ev18.toml", "euro_van.toml"}
    for p in SHIPPED:
        data = tomllib.loads(p.read_text())
        cfg = load_config(p, environ={})
        # complete: every key of every section is written in the file (nothing left to defaults)
        for section, model in cfg:
            assert set(data[section]) == set(type(model).model_fields), (p.name, section)


def test_defaults_are_the_ev18_file():
    assert load_config(ROOT / "config" / "ev18.toml", environ={}) == Config()


def test_paper_values_in_ev18():
    cfg = load_config(ROOT / "config" / "ev18.toml", environ={})
    v, m = cfg.vehicle, cfg.mpc
    assert (v.mass_unladen_kg, v.yaw_inertia_kgm2, v.cg_to_front_axle_m, v.cg_to_rear_axle_m) == (3030, 4245, 1.2, 2.108)
    assert (v.cornering_stiffness_front_npr, v.steering_ratio, cfg.control.period_s) == (170000, 22, 0.01)
    assert (m.prediction_horizon, m.control_horizon, m.q_heading_error, m.r_wheel_angle_increment) == (30, 30, 40, 8)
    # the paper's q_lateral_error 3 and 40 steps of 10 ms were tuned on its nominal plant; the
    # file's weights and its 2 s horizon are chosen over the robustness matrix and both plants
    # (docs/road.md), and say so
    text = (ROOT / "config" / "ev18.toml").read_text()
    assert "Q = diag(3, 0, 40, 0, 10)" in text and "robustness matrix" in text
    assert (m.q_lateral_error, m.q_wheel_angle, m.q_wheel_angle_speed_mps) == (40, 10, 14)
    assert m.prediction_step_s == 0.05


def test_dump_round_trips(tmp_path):
    cfg = config_from_dict({"mpc": {"r_wheel_angle_increment": 12.5}, "control": {"controller": "lqr"}}, environ={})
    f = tmp_path / "c.toml"
    f.write_text(dump_toml(cfg))
    assert load_config(f, environ={}) == cfg


def test_env_overrides_apply_and_are_validated():
    env = {"PATHTRACKD_MPC__PREDICTION_HORIZON": "20", "PATHTRACKD_MPC__CONTROL_HORIZON": "10",
           "PATHTRACKD_CONTROL__CONTROLLER": "lqr", "pathtrackd_limiter__enabled": "false", "HOME": "/root"}
    cfg = config_from_dict({}, environ=env)
    assert (cfg.mpc.prediction_horizon, cfg.mpc.control_horizon) == (20, 10)
    assert cfg.control.controller == "lqr" and cfg.limiter.enabled is False
    with pytest.raises(ConfigError, match=r"^mpc.r_wheel_angle_increment: Input should be greater than 0$"):
        config_from_dict({}, environ={"PATHTRACKD_MPC__R_WHEEL_ANGLE_INCREMENT": "-1"})
    with pytest.raises(ConfigError, match="PATHTRACKD_MPCC__R: unknown config section 'mpcc'"):
        config_from_dict({}, environ={"PATHTRACKD_MPCC__R": "1"})


@pytest.mark.parametrize("data,message", [
    ({"mpc": {"horizon": 3}}, "mpc.horizon: unknown key"),
    ({"vehicel": {}}, "vehicel: unknown key"),
    ({"mpc": {"prediction_horizon": 10, "control_horizon": 20}}, "mpc: control_horizon must not exceed"),
    ({"vehicle": {"mass_min_kg": 5000.0}}, "vehicle: mass_min_kg must be below mass_max_kg"),
    ({"estimator": {"method": "kalman"}}, "estimator.method: Input should be 'joint', 'mffrls' or 'rls'"),
    ({"vehicle": {"steering_ratio": "22"}}, None),       # strings that are numbers are accepted by pydantic
])
def test_bad_values_name_the_key(data, message):
    if message is None:
        assert config_from_dict(data, environ={}).vehicle.steering_ratio == 22.0
        return
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, environ={})
    assert str(info.value).startswith(message)
    assert "\n" not in str(info.value)


def cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "pathtrackd.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=60)


def test_check_config_prints_effective_config():
    out = cli("check-config", "config/euro_van.toml", env={"PATHTRACKD_MPC__R_WHEEL_ANGLE_INCREMENT": "9"})
    assert out.returncode == 0, out.stderr
    data = tomllib.loads(out.stdout)
    assert data["vehicle"]["id"] == "euro_van" and data["mpc"]["r_wheel_angle_increment"] == 9.0


@pytest.mark.parametrize("content,needle", [
    ("[mpc]\nhorizon = 3\n", "mpc.horizon: unknown key"),
    ("[mpc\n", "not valid TOML"),
    ("[gate]\nmax_lateral_accel_mps2 = -1\n", "gate.max_lateral_accel_mps2: Input should be greater than 0"),
])
def test_check_config_bad_file_exits_2_with_one_line(tmp_path, content, needle):
    f = tmp_path / "bad.toml"
    f.write_text(content)
    out = cli("check-config", str(f), env={})
    assert out.returncode == 2
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_check_config_missing_file_exits_2():
    out = cli("check-config", "/nonexistent/x.toml", env={})
    assert out.returncode == 2 and "file not found" in out.stderr


def test_one_underscore_override_is_an_error_not_ignored():
    with pytest.raises(ConfigError, match="PATHTRACKD_CAN__INTERFACE"):
        config_from_dict({}, environ={"PATHTRACKD_CAN_INTERFACE": "x"})
    # names that are not key overrides stay free (the tests' PATHTRACKD_VCAN, a config path)
    config_from_dict({}, environ={"PATHTRACKD_VCAN": "vcan0", "PATHTRACKD_CONFIG": "/etc/x.toml"})


def test_string_keys_take_the_override_text_as_it_is():
    cfg = config_from_dict({}, environ={"PATHTRACKD_VEHICLE__ID": "42"})
    assert cfg.vehicle.id == "42"
    cfg = config_from_dict({}, environ={"PATHTRACKD_CAN__CHANNEL": "0", "PATHTRACKD_MPC__PREDICTION_HORIZON": "30",
                                        "PATHTRACKD_MPC__CONTROL_HORIZON": "30"})
    assert cfg.can.channel == "0" and cfg.mpc.prediction_horizon == 30     # numbers stay numbers


def test_horizon_beyond_what_a_cycle_can_solve_is_refused():
    with pytest.raises(ConfigError, match="prediction_horizon"):
        config_from_dict({"mpc": {"prediction_horizon": 400, "control_horizon": 400}}, environ={})
    assert config_from_dict({"mpc": {"prediction_horizon": 100, "control_horizon": 100}}, environ={})


@pytest.mark.parametrize("kind", ["fifo", "device", "directory", "huge"])
def test_config_file_that_is_not_a_regular_file_is_refused_at_once(tmp_path, kind):
    import os
    if kind == "fifo":
        path = tmp_path / "cfg.toml"
        os.mkfifo(path)                              # nobody writes: a blocking read would hang
    elif kind == "device":
        path = "/dev/zero"
    elif kind == "directory":
        path = tmp_path
    else:
        path = tmp_path / "big.toml"
        path.write_text("# x\n" * 300_000)
    with pytest.raises(ConfigError, match="not a regular file|larger than|cannot read"):
        load_config(path, environ={})
    assert main(["check-config", str(path)]) == 2


@pytest.mark.parametrize("cpus", [[-1], [2 ** 70], [0, 5000]])
def test_cpu_affinity_out_of_range_is_refused(cpus):
    with pytest.raises(ConfigError, match="daemon.cpu_affinity"):
        config_from_dict({"daemon": {"cpu_affinity": cpus}}, environ={})


def test_a_cpu_this_machine_lacks_is_logged_not_raised():
    import os

    from pathtrackd.daemon.realtime import apply_realtime
    import sys
    before, interval = os.sched_getaffinity(0), sys.getswitchinterval()
    try:
        done = apply_realtime(0, [1023], False)
        assert done["affinity"].startswith("not set")
        assert os.sched_getaffinity(0) == before
    finally:                                   # apply_realtime also tunes the interpreter: undo it
        import gc
        gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(interval)


# issue 21: configs that validate but cannot run (each was accepted before)
@pytest.mark.parametrize("data,needle", [
    ({"control": {"period_s": 0.1}}, "control.period_s = 0.1 s: above half the chassis's 50 ms command timeout"),
    ({"can": {"input_timeout_s": 1e-6}}, "can.input_timeout_s = 1e-06 s: below two periods"),
    ({"control": {"period_s": 0.02}, "can": {"input_timeout_s": 0.03}}, "can.input_timeout_s = 0.03 s"),
    ({"modes": {"degraded_inputs_s": 0.01}}, "modes.degraded_inputs_s"),
    ({"daemon": {"status_period_s": 0.005}}, "daemon.status_period_s"),
    ({"mpc": {"prediction_step_s": 0.005}}, "mpc.prediction_step_s = 0.005 s: below control.period_s"),
    ({"control": {"period_s": 0.005}, "can": {"input_timeout_s": 0.05}, "daemon": {"cycle_start_slack_s": 0.003}},
     "daemon.cycle_start_slack_s = 0.003 s: above 0.4 control.period_s"),
])
def test_timings_that_cannot_run_are_refused_naming_the_key(data, needle):
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, environ={})
    assert str(info.value).startswith(needle) and "\n" not in str(info.value)


def test_the_shipped_timings_are_accepted_and_the_edges_hold():
    for shipped in ("config/ev18.toml", "config/euro_van.toml"):
        load_config(ROOT / shipped, environ={})
    cfg = config_from_dict({"control": {"period_s": 0.025}, "can": {"input_timeout_s": 0.05}}, environ={})
    assert cfg.control.period_s == 0.025
    with pytest.raises(ConfigError, match="control.period_s"):
        config_from_dict({"control": {"period_s": 0.026}, "can": {"input_timeout_s": 0.06}}, environ={})


def test_a_path_limit_below_the_warm_up_path_is_refused_by_check_config(tmp_path):
    f = tmp_path / "small.toml"
    f.write_text("[zenoh]\npath_max_bytes = 1024\n")
    out = cli("check-config", str(f), env={})
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "zenoh.path_max_bytes = 1024: below the warm-up path's" in lines[0]


def test_a_cycle_over_half_the_period_is_refused_by_measurement(tmp_path):
    from pathtrackd.daemon.warmup import check_runnable, measure_cycle
    # 100 steps solved every 2 ms: the control step costs > 1 ms CPU on any machine we know
    slow = config_from_dict({"mpc": {"prediction_horizon": 100, "control_horizon": 100},
                             "control": {"period_s": 0.002}, "daemon": {"cycle_start_slack_s": 0.0005}}, environ={})
    found = check_runnable(slow)
    assert found.problem is not None and found.problem.startswith("mpc.prediction_horizon = 100, control.period_s = 0.002")
    assert found.cycle["p99_ms"] > found.budget_ms == 1.0
    assert check_runnable(config_from_dict({}, environ={})).problem is None
    fast, big = measure_cycle(config_from_dict({}, environ={})), measure_cycle(slow)
    assert big["p50_ms"] > 1.5 * fast["p50_ms"]          # the measurement sees the horizon's cost
    f = tmp_path / "slow.toml"
    f.write_text("[mpc]\nprediction_horizon = 100\ncontrol_horizon = 100\n[control]\nperiod_s = 0.002\n"
                 "[daemon]\ncycle_start_slack_s = 0.0005\n")
    out = cli("check-config", str(f), env={})
    assert out.returncode == 2 and "measured p99" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_a_busy_thread_beside_the_measurement_does_not_refuse_the_shipped_config():
    """The measurement is the control step's own CPU time: a second thread of the process
    burning a core (numpy releases the GIL) is not counted. With the process's CPU time it was:
    the default config's p99 rose from 0.8 to 4.8 ms, and under a heavy second job the shipped
    config was refused (p99 5.02 > 5.00 ms)."""
    import threading
    from pathtrackd.daemon.warmup import check_runnable, measure_cycle
    cfg = config_from_dict({}, environ={})
    stop = threading.Event()

    def burn():
        a = np.random.default_rng(0).random((300, 300))
        while not stop.is_set():
            a @ a
    hog = threading.Thread(target=burn, daemon=True)
    hog.start()
    try:
        m = measure_cycle(cfg)
        found = check_runnable(cfg)
    finally:
        stop.set()
        hog.join()
    assert found.problem is None
    assert m["p99_ms"] < 0.6 * found.budget_ms, m
