"""Persisted learned state (the mass estimate, the learned understeer gradient and yaw term, their variances),
openpilot-paramsd style.

Written atomically (temp file in the same directory, fsync, rename, fsync of the
directory) from a writer thread, so a slow disk never stalls the control loop and a
crash (SIGKILL, power loss) leaves either the old file or the new one, never half of
one. Restored only when the schema, the vehicle identity and the values check out;
anything else falls back to the configured prior with one log line saying why.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from pathlib import Path

from .regular_file import NotRegularFile, read_regular_file

SCHEMA = "pathtrack.state/1"
MAX_STATE_BYTES = 64 * 1024         # a record is a few hundred bytes
log = logging.getLogger("pathtrackd")


def write_atomic(path: Path, payload: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, payload)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


MAX_UNDERSTEER_RADPMPS2 = 0.1        # |K_us| beyond this is no vehicle's (rad per m/s^2)
MAX_STEER_PER_YAW_ACCEL_S2 = 1.0     # J = I_z / L (1/C_af + 1/C_ar) beyond this is no vehicle's (s^2)
MAX_DEAD_TIME_S = 1.0                 # s: a dead time or lag beyond is not a steering actuator


def remove_stale_temporaries(path: Path) -> int:
    """Delete the temporary files a killed writer left beside ``path`` (``.<name>.<pid>.tmp``);
    the state file itself is always whole. Returns how many were removed."""
    removed = 0
    try:
        for tmp in path.parent.glob(f".{path.name}.*.tmp"):
            try:
                tmp.unlink()
                removed += 1
            except OSError:
                pass
    except OSError:
        return removed
    if removed:
        log.info("state file %s: removed %d temporary files left by a killed writer", path, removed)
    return removed


def state_record(vehicle_id: str, mass_kg: float, variance_kg2: float, updates: int,
                 understeer: tuple[float, float] | None = None,
                 yaw_term: tuple[float, float] | None = None,
                 actuator: tuple[float, float, float] | None = None) -> dict:
    """The file's record; ``understeer`` = (K_us rad per m/s^2, its variance) and ``yaw_term``
    = (J s^2, its variance), optional (a file without them restores the mass alone, or the
    mass and K_us; the rest starts from the config); ``actuator`` = (dead time s, its std s,
    lag s) of the steering actuator, optional likewise (only once learned: finite)."""
    rec = {"schema": SCHEMA, "vehicle_id": vehicle_id, "mass_kg": mass_kg, "mass_variance_kg2": variance_kg2,
           "updates": updates, "saved_unix_s": time.time()}
    if understeer is not None:
        rec["understeer_gradient_radpmps2"], rec["understeer_variance"] = understeer
    if yaw_term is not None:
        rec["steer_per_yaw_accel_s2"], rec["steer_per_yaw_accel_variance"] = yaw_term
    if actuator is not None and all(math.isfinite(v) for v in actuator):
        rec["actuator_dead_time_s"], rec["actuator_dead_time_std_s"], rec["actuator_lag_s"] = actuator
    return rec


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def load_state(path: str | Path, vehicle) -> tuple[dict | None, str]:
    """``(record, "ok")`` or ``(None, reason)`` for a file that must not be used."""
    p = Path(path)
    try:
        raw = read_regular_file(p, MAX_STATE_BYTES)
    except FileNotFoundError:
        return None, "missing"
    except NotRegularFile as err:
        return None, f"unusable ({err})"
    except OSError as err:
        return None, f"unreadable ({err.strerror})"
    try:
        rec = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None, "corrupt (not JSON)"
    if not isinstance(rec, dict) or rec.get("schema") != SCHEMA:
        return None, "wrong schema"
    if rec.get("vehicle_id") != vehicle.id:
        return None, f"vehicle mismatch ({str(rec.get('vehicle_id'))[:32]!r} != {vehicle.id!r})"
    mass, var = rec.get("mass_kg"), rec.get("mass_variance_kg2")
    if not all(_number(v) for v in (mass, var)):
        return None, "non-finite or missing values"
    if not vehicle.mass_min_kg <= mass <= vehicle.mass_max_kg or var < 0:
        return None, f"implausible values (mass {mass} kg, variance {var})"
    if "understeer_gradient_radpmps2" in rec or "understeer_variance" in rec:
        k_us, k_var = rec.get("understeer_gradient_radpmps2"), rec.get("understeer_variance")
        if not (_number(k_us) and _number(k_var)):
            return None, "non-finite or missing values (understeer)"
        if abs(k_us) > MAX_UNDERSTEER_RADPMPS2 or k_var < 0:
            return None, f"implausible values (understeer gradient {k_us}, variance {k_var})"
    if "steer_per_yaw_accel_s2" in rec or "steer_per_yaw_accel_variance" in rec:
        j, j_var = rec.get("steer_per_yaw_accel_s2"), rec.get("steer_per_yaw_accel_variance")
        if not (_number(j) and _number(j_var)):
            return None, "non-finite or missing values (yaw term)"
        if not 0.0 < j <= MAX_STEER_PER_YAW_ACCEL_S2 or j_var < 0:
            return None, f"implausible values (steer per yaw acceleration {j}, variance {j_var})"
    if any(k in rec for k in ("actuator_dead_time_s", "actuator_dead_time_std_s", "actuator_lag_s")):
        d, d_std, lag = rec.get("actuator_dead_time_s"), rec.get("actuator_dead_time_std_s"), rec.get("actuator_lag_s")
        if not all(_number(v) for v in (d, d_std, lag)):
            return None, "non-finite or missing values (actuator delay)"
        if not (0.0 <= d <= MAX_DEAD_TIME_S and d_std >= 0.0 and 0.0 <= lag <= MAX_DEAD_TIME_S):
            return None, f"implausible values (actuator dead time {d}, std {d_std}, lag {lag})"
    return rec, "ok"


class StateWriter:
    """Writes the newest submitted record in the background; ``submit`` never blocks."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.removed_temporaries = remove_stale_temporaries(self.path)
        self._lock = threading.Lock()
        self._pending: dict | None = None
        self._wake = threading.Event()
        self._stop = False
        self.writes = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
        self._thread.start()

    def submit(self, record: dict) -> None:
        with self._lock:
            self._pending = record
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                rec, self._pending = self._pending, None
            if rec is not None:
                try:
                    write_atomic(self.path, json.dumps(rec).encode())
                    self.writes += 1
                except OSError as err:
                    self.errors += 1
                    if self.errors == 1:
                        log.warning("state file %s: cannot write (%s); the estimate is not persisted", self.path,
                                    err.strerror)
            if self._stop:
                return

    def close(self, timeout: float = 0.5) -> None:
        """Flush the last record (bounded wait) and stop."""
        self._stop = True
        self._wake.set()
        self._thread.join(timeout)
