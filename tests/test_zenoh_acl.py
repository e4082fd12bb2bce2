"""Zenoh access control on ``<ns>/plan/path`` with the shipped ``config/zenoh-acl.json5``
(user-password) and ``config/zenoh-mtls-acl.json5`` (mutual TLS, certificate names).

Real Zenoh sessions on 127.0.0.1 (multicast scouting off): the daemon's side loads a
shipped file verbatim except for the credential paths, which point at files written
here instead of systemd's credentials directory. The TLS case makes its own CA and
certificates with the openssl command line (skipped where there is none).
"""

import json
import shutil
import subprocess
import time

import pytest
import zenoh

from pathtrackd.daemon.config import ZenohConfig
from pathtrackd.drivers.path_message import path_to_message
from pathtrackd.drivers.zenoh_link import ZenohLink, ZenohUnavailable, open_session, resolve_config_file, zenoh_config
from helpers import free_port

NS = "pathtrack/ev18"
USERS = {"planner": "planner-secret", "observer": "observer-secret"}
SHIPPED_DICTIONARY = "/run/credentials/pathtrackd.service/zenoh-users.txt"
X = [0.5 * i for i in range(40)]
Y = [0.0] * 40


def acl_copy(tmp_path):
    text = resolve_config_file("zenoh-acl.json5").read_text()
    assert SHIPPED_DICTIONARY in text
    users = tmp_path / "zenoh-users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    f = tmp_path / "zenoh-acl.json5"
    f.write_text(text.replace(SHIPPED_DICTIONARY, str(users)))
    return f


def peer(endpoint, user=None, password=None, tmp_path=None, tls=None):
    """A peer connecting to the daemon, authenticating as ``user`` (None: no credentials),
    or with ``tls`` = (CA file, key file, certificate file)."""
    conf = {}
    if user:
        conf = {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}
    if tls:
        ca, key, cert = (str(f) for f in tls)
        conf = {"transport": {"link": {"tls": {"root_ca_certificate": ca, "enable_mtls": True,
                                               "connect_private_key": key, "connect_certificate": cert,
                                               "listen_private_key": key, "listen_certificate": cert,
                                               "verify_name_on_connect": True}}}}
    cfile = ""
    if conf:
        cfile = tmp_path / f"peer-{time.monotonic_ns()}.json5"
        cfile.write_text(json.dumps(conf))
    return zenoh.open(zenoh_config("peer", [endpoint], [], False, str(cfile)))


class Daemon:
    def __init__(self, config_file, scheme="tcp"):
        self.endpoint = f"{scheme}/127.0.0.1:{free_port()}"
        self.session = open_session(ZenohConfig(listen=[self.endpoint], multicast_scouting=False,
                                                config_file=str(config_file)))
        # validated on Zenoh's thread: every message that reaches the subscriber is counted at
        # once as accepted or by its reason (the worker process's `superseded` cannot hide one)
        self.link = ZenohLink(self.session, NS, 2 * 1024 * 1024, 1.0, path_parser="thread")
        self.peers = []

    def peer(self, *args, **kw):
        s = peer(self.endpoint, *args, **kw)
        self.peers.append(s)
        return s

    def close(self):
        for s in self.peers:
            s.close()
        self.link.close()


def wait_for(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def put_path_until_accepted(link, session, seq, timeout=5.0):
    """Publish until the daemon accepts one (the subscription needs a moment to propagate)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        session.put(f"{NS}/plan/path", path_to_message(X, Y, seq, time.time()))
        if wait_for(lambda: link.accepted > 0, 0.2):
            return True
    return False


@pytest.fixture
def secured(tmp_path):
    d = Daemon(acl_copy(tmp_path))
    yield d
    d.close()


def test_only_the_planner_may_put_a_path(secured, tmp_path):
    d = secured
    intruder = d.peer("observer", USERS["observer"], tmp_path=tmp_path)
    planner = d.peer("planner", USERS["planner"], tmp_path=tmp_path)
    assert wait_for(lambda: list(intruder.info.peers_zid()), 10.0)    # the intruder's session is up
    assert put_path_until_accepted(d.link, planner, seq=1)            # and so is the route to the daemon
    seq, path, _ = d.link.take_path()
    assert seq == 1 and len(path.x) == len(X)
    for seq in range(100, 120):                  # the intruder, authenticated but not a planner
        intruder.put(f"{NS}/plan/path", path_to_message(X, Y, seq, time.time()))
    # the planner's next path, sent after all of them, is the next and only one accepted:
    # no fixed wait decides whether the intruder's would still have come
    planner.put(f"{NS}/plan/path", path_to_message(X, Y, 2, time.time()))
    assert wait_for(lambda: d.link.accepted == 2, 10.0)
    seq, _, _ = d.link.take_path()
    assert seq == 2 and d.link.accepted == 2
    # denied inside Zenoh: the subscriber never saw them (the only rejections are the
    # planner's own retries of seq 1, while its first put waited for the route)
    assert set(d.link.rejected_counts()) <= {"repeated_seq"}, d.link.rejected_counts()


def test_unauthenticated_or_wrong_password_peers_cannot_connect(secured, tmp_path):
    d = secured
    observer = d.peer("observer", USERS["observer"], tmp_path=tmp_path)
    outsiders = [d.peer(tmp_path=tmp_path), d.peer("planner", "wrong-password", tmp_path=tmp_path)]
    got = {id(s): 0 for s in [observer] + outsiders}

    def counter(s):
        def cb(_sample):
            got[id(s)] += 1
        return cb

    subs = [s.declare_subscriber(f"{NS}/telemetry", counter(s)) for s in [observer] + outsiders]
    time.sleep(0.5)
    for i in range(20):
        d.link.publish_telemetry(json.dumps({"cycle": i}).encode())
        time.sleep(0.02)
    assert wait_for(lambda: got[id(observer)] >= 15)
    assert [got[id(s)] for s in outsiders] == [0, 0]
    assert len(list(observer.liveliness().get(f"{NS}/status", timeout=2.0))) == 1
    for s in outsiders:
        assert list(s.liveliness().get(f"{NS}/status", timeout=0.5)) == []
        s.put(f"{NS}/plan/path", path_to_message(X, Y, 7, time.time()))
    time.sleep(0.3)
    assert d.link.accepted == 0
    for s in subs:
        s.undeclare()


def test_without_the_acl_the_same_intruder_is_accepted(tmp_path):
    """The control case: it is the access control, not the setup, that keeps the intruder out."""
    d = Daemon("")
    try:
        intruder = d.peer(tmp_path=tmp_path)
        assert put_path_until_accepted(d.link, intruder, seq=100)
    finally:
        d.close()


def test_a_missing_or_invalid_zenoh_config_file_is_a_clear_error(tmp_path):
    with pytest.raises(ZenohUnavailable, match="no such file"):
        open_session(ZenohConfig(config_file=str(tmp_path / "absent.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ access_control: { enabled: 3 } }")
    with pytest.raises(ZenohUnavailable, match="bad.json5"):
        open_session(ZenohConfig(config_file=str(bad), multicast_scouting=False))


# ------------------------------------------------------------------ mutual TLS
SHIPPED_TLS_DIR = "/run/credentials/pathtrackd.service/"


def openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_ca(d, name):
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout",
            f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}", cwd=d)


def make_cert(d, ca, cn, stem):
    """Key and certificate ``stem``.key/.pem for common name ``cn``, signed by ``ca``."""
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n"
                               "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n")
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", f"{stem}.key",
            "-out", f"{stem}.csr", "-subj", f"/CN={cn}", cwd=d)
    openssl("x509", "-req", "-in", f"{stem}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{stem}.pem", "-days", "2", "-extfile", "ext.cnf", cwd=d)
    return d / f"{ca}.pem", d / f"{stem}.key", d / f"{stem}.pem"


@pytest.fixture
def tls_secured(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl command line to make test certificates")
    make_ca(tmp_path, "vehicle-ca")
    make_ca(tmp_path, "other-ca")
    certs = {stem: make_cert(tmp_path, "vehicle-ca", cn, stem)
             for stem, cn in [("daemon", "pathtrackd"), ("planner", "planner"), ("observer", "observer")]}
    certs["impostor"] = make_cert(tmp_path, "other-ca", "planner", "impostor")   # right name, wrong CA
    text = resolve_config_file("zenoh-mtls-acl.json5").read_text()
    for shipped, mine in [("zenoh-ca.pem", "vehicle-ca.pem"), ("zenoh-daemon.key", "daemon.key"),
                          ("zenoh-daemon.pem", "daemon.pem")]:
        assert SHIPPED_TLS_DIR + shipped in text
        text = text.replace(SHIPPED_TLS_DIR + shipped, str(tmp_path / mine))
    f = tmp_path / "zenoh-mtls-acl.json5"
    f.write_text(text)
    d = Daemon(f, scheme="tls")
    yield d, certs
    d.close()


def test_mutual_tls_only_the_planner_certificate_may_put_a_path(tls_secured, tmp_path):
    d, certs = tls_secured
    observer = d.peer(tmp_path=tmp_path, tls=certs["observer"])
    impostor = d.peer(tmp_path=tmp_path, tls=certs["impostor"])
    planner = d.peer(tmp_path=tmp_path, tls=certs["planner"])
    got = []
    sub = observer.declare_subscriber(f"{NS}/telemetry", lambda _s: got.append(1))
    time.sleep(0.5)
    for seq in range(100, 110):                  # signed by the vehicle's CA, but not the planner
        observer.put(f"{NS}/plan/path", path_to_message(X, Y, seq, time.time()))
    for seq in range(200, 210):                  # the planner's name, another CA: no session at all
        impostor.put(f"{NS}/plan/path", path_to_message(X, Y, seq, time.time()))
    time.sleep(0.5)
    assert d.link.accepted == 0 and d.link.rejected_counts() == {}
    assert put_path_until_accepted(d.link, planner, seq=1)
    assert d.link.take_path()[0] == 1
    for i in range(10):
        d.link.publish_telemetry(json.dumps({"cycle": i}).encode())
        time.sleep(0.02)
    assert wait_for(lambda: len(got) >= 5)       # the observer still reads telemetry
    assert list(impostor.liveliness().get(f"{NS}/status", timeout=0.5)) == []
    sub.undeclare()


# --- secure by default (issue 21): a session others can reach needs access control ---

@pytest.mark.parametrize("zenoh_cfg,reason", [
    ({}, "peer mode with no zenoh.listen listens on every interface"),
    ({"listen": ["tcp/0.0.0.0:7447"], "multicast_scouting": False}, "endpoint tcp/0.0.0.0:7447 is not on loopback"),
    ({"connect": ["tcp/10.0.0.1:7447"], "listen": ["tcp/127.0.0.1:7447"], "multicast_scouting": False},
     "endpoint tcp/10.0.0.1:7447 is not on loopback"),
    ({"mode": "client", "multicast_scouting": False}, "client mode with no zenoh.connect"),
    ({"listen": ["tcp/127.0.0.1:7447"]}, "multicast_scouting announces"),
    ({"listen": ["tcp/127.0.0.1:7447", "tcp/[::1]:7448"], "multicast_scouting": False}, None),
])
def test_exposure_names_what_others_can_reach(zenoh_cfg, reason):
    from pathtrackd.drivers.zenoh_link import exposure
    got = exposure(ZenohConfig(**zenoh_cfg))
    assert (got is None) if reason is None else (got is not None and reason in got)


def test_the_shipped_acl_files_count_as_access_control_and_none_does_not():
    from pathtrackd.drivers.zenoh_link import access_controlled
    assert access_controlled(ZenohConfig(config_file="zenoh-acl.json5"))
    assert access_controlled(ZenohConfig(config_file="zenoh-mtls-acl.json5"))
    assert not access_controlled(ZenohConfig())


def _run_daemon(tmp_path, zenoh_toml: str, *extra, wait_ready=False):
    import os
    import signal
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    cfg = tmp_path / "v.toml"
    cfg.write_text(f'[can]\ninterface = "virtual"\nchannel = "sec-{free_port()}"\n[zenoh]\n{zenoh_toml}\n'
                   f'[daemon]\nrt_priority = 0\nlock_memory = false\n')
    exe = [sys.executable, "-m", "pathtrackd.cli", "run", "--config", str(cfg), *extra]
    if not wait_ready:
        return subprocess.run(exe, cwd=root, capture_output=True, text=True, timeout=60)
    from helpers import notify_messages, notify_socket
    sock, sock_path = notify_socket(tmp_path)
    proc = subprocess.Popen(exe, cwd=root, env=dict(os.environ, NOTIFY_SOCKET=str(sock_path)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got = notify_messages(sock, lambda got: "READY=1" in got, 30.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    return subprocess.CompletedProcess(exe, proc.returncode, out, err), got


def test_run_reachable_without_acl_exits_2_and_says_why(tmp_path):
    out = _run_daemon(tmp_path, f'listen = ["tcp/0.0.0.0:{free_port()}"]\nmulticast_scouting = false')
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "is not on loopback" in lines[0] and "--insecure" in lines[0]
    out = _run_daemon(tmp_path, "")                        # the defaults: peer mode, every interface, scouting
    assert out.returncode == 2 and "peer mode with no zenoh.listen" in out.stderr


def test_run_insecure_runs_and_warns(tmp_path):
    out, got = _run_daemon(tmp_path, f'listen = ["tcp/0.0.0.0:{free_port()}"]\nmulticast_scouting = false',
                           "--insecure", wait_ready=True)
    assert "READY=1" in got and out.returncode == 0, out.stderr[-1000:]
    assert "--insecure: endpoint tcp/0.0.0.0:" in out.stderr


def test_the_demo_stays_on_loopback():
    from pathtrackd.drivers.zenoh_link import exposure
    from pathtrackd.sim import demo
    assert exposure(demo.demo_config().zenoh) is None
