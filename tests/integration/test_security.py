"""Mutual TLS and default-deny access control: who may command the robot, on real sessions.

The router is the one ``sonoflow run --secure`` embeds (``SecureLab.open_router``) with the policy
``sonoflow certs`` derives from tests/flows/secure-rig.yaml, where the planner's output is the
robot's command input. Every assertion is on the receiving side: a denied put returns normally and
is dropped at the router, so only what arrives tells. Loopback only, multicast scouting off.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from sonoflow.compose import compose_yaml
from sonoflow.flow import Flow, load_flow
from sonoflow.launcher import runtime_file
from sonoflow.mcapio import read_recording
from sonoflow.messages import decode
from sonoflow.protocol import RECORDER_ID, Control, Status, alive_key, control_key, status_key
from sonoflow.security import (
    VIEW_ID,
    SecureLab,
    SecurityError,
    client_endpoint,
    issue,
    load_ca,
    make_ca,
    make_lab,
    open_lab,
)
from sonoflow.transport import SequencedPublisher, free_loopback_port, open_client, open_router
from tests.conftest import REPO, payloads_by_key, run_cli, run_compose_services, sonoflow_cmd

pytestmark = pytest.mark.slow

FLOW_FILE = "tests/flows/secure-rig.yaml"
COMMAND_KEY = "secure/planner/signal"
"""The robot's command input: only the planner publishes it."""
WAIT_S = 10.0


@pytest.fixture(scope="module")
def flow() -> Flow:
    return load_flow(REPO / FLOW_FILE)


@pytest.fixture(scope="module")
def lab(flow: Flow, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The flow's lab, plus an intruder certificate from the same CA that no policy names."""
    out = tmp_path_factory.mktemp("lab")
    make_lab(flow, out)
    issue(out, "intruder", "intruder", load_ca(out))
    return out


@pytest.fixture(scope="module")
def rogue(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another CA, and a certificate under it that carries the planner's name."""
    out = tmp_path_factory.mktemp("rogue")
    issue(out, "planner", "planner", make_ca(out, common_name="sonoflow lab CA"))
    return out


@pytest.fixture
def router(flow: Flow, lab: Path) -> Iterator[tuple[str, SecureLab]]:
    secure = open_lab(lab, flow, identities=[RECORDER_ID])
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    session = secure.open_router(endpoint)
    try:
        yield endpoint, secure
    finally:
        session.close()


def quick_client(endpoint: str) -> zenoh.Session:
    """A client that gives up after 2 s (open_client waits 10 s for a router)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "2000")
    return zenoh.open(conf)


class Inbox:
    """What one receiving session got, by key."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.got: list[tuple[str, bytes]] = []
        self.arrived = threading.Condition(self.lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.arrived:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.arrived.notify_all()

    def wait_for(self, payload: bytes, timeout_s: float = WAIT_S) -> bool:
        with self.arrived:
            return self.arrived.wait_for(lambda: any(p == payload for _, p in self.got), timeout_s)

    def payloads(self) -> list[bytes]:
        with self.lock:
            return [p for _, p in self.got]


def keep_putting(put: Callable[[], None], done: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    """Put until the receiver has it: the router learns of a new subscription a moment later."""
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        put()
        time.sleep(0.05)


def test_only_the_planner_commands_the_robot(router: tuple[str, SecureLab], lab: Path) -> None:
    endpoint, secure = router
    robot = open_client(secure.client_endpoint(endpoint, "robot"))
    intruder = open_client(client_endpoint(endpoint, lab, "intruder"))  # a valid certificate: TLS lets it in
    us = open_client(secure.client_endpoint(endpoint, "us"))  # a member of the flow, not allowed to command
    planner = open_client(secure.client_endpoint(endpoint, "planner"))
    try:
        inbox, overheard = Inbox(), Inbox()
        robot.declare_subscriber(COMMAND_KEY, inbox)
        intruder.declare_subscriber("secure/**", overheard)  # and it cannot listen in either
        for _ in range(20):  # 1 s of forged commands, each returning normally
            intruder.put(COMMAND_KEY, b"intruder")
            us.put(COMMAND_KEY, b"us")
            time.sleep(0.05)
        publisher = SequencedPublisher(planner, COMMAND_KEY, "sonoflow_msgs/msg/Sample")
        keep_putting(lambda: publisher.put(b"planner"), lambda: inbox.wait_for(b"planner", 0))
        assert inbox.wait_for(b"planner"), "the planner's command did not reach the robot"
        for _ in range(10):  # and once the path is known to be live, again
            intruder.put(COMMAND_KEY, b"intruder")
            us.put(COMMAND_KEY, b"us")
        publisher.put(b"planner-last")
        assert inbox.wait_for(b"planner-last")
        time.sleep(0.3)
        assert set(inbox.payloads()) == {b"planner", b"planner-last"}
        assert set(overheard.payloads()) <= {b"intruder"}  # only its own puts, delivered inside its session
    finally:
        for session in (planner, us, intruder, robot):
            session.close()


def test_an_intruder_cannot_spoof_status_liveliness_or_stop(router: tuple[str, SecureLab], lab: Path) -> None:
    """The launcher (the router's own session) reads status and liveliness, the robot its stop key;
    the intruder's versions never arrive, the robot's own status and token and the launcher's stop do."""
    endpoint, secure = router
    ns = "secure"
    router_session = open_client(secure.client_endpoint(endpoint, "_launcher"))  # the launcher's identity
    robot = open_client(secure.client_endpoint(endpoint, "robot"))
    intruder = open_client(client_endpoint(endpoint, lab, "intruder"))
    try:
        statuses, stops, tokens = Inbox(), Inbox(), Inbox()
        router_session.declare_subscriber(status_key(ns), statuses)
        router_session.liveliness().declare_subscriber(alive_key(ns), tokens, history=True)
        robot.declare_subscriber(control_key(ns, "robot"), stops)
        forged = Status(id="robot", state="running", error="forged").encode()
        intruder_token = intruder.liveliness().declare_token(alive_key(ns, "robot"))
        intruder_token_us = intruder.liveliness().declare_token(alive_key(ns, "us"))
        for _ in range(20):
            intruder.put(status_key(ns, "robot"), forged)
            intruder.put(control_key(ns, "robot"), Control.STOP.encode())
            intruder.put(control_key(ns, "start"), Control.START.encode())
            time.sleep(0.05)
        real = Status(id="robot", state="running").encode()
        keep_putting(lambda: robot.put(status_key(ns, "robot"), real), lambda: statuses.wait_for(real, 0))
        assert statuses.wait_for(real), "the robot's own status did not arrive"
        token = robot.liveliness().declare_token(alive_key(ns, "robot"))
        with tokens.arrived:
            assert tokens.arrived.wait_for(lambda: bool(tokens.got), WAIT_S), "the robot's own token was not seen"
        stop = Control.STOP.encode()
        keep_putting(lambda: router_session.put(control_key(ns, "robot"), stop), lambda: stops.wait_for(stop, 0))
        assert stops.wait_for(stop)
        time.sleep(0.3)
        assert forged not in statuses.payloads()
        assert tokens.got == [(alive_key(ns, "robot"), b"")], "a forged liveliness token was seen"
        token.undeclare()
        intruder_token.undeclare()
        intruder_token_us.undeclare()
    finally:
        for session in (intruder, robot, router_session):
            session.close()


def test_no_certificate_a_rogue_ca_or_plain_tcp_cannot_connect(router: tuple[str, SecureLab], lab: Path,
                                                               rogue: Path) -> None:
    endpoint, secure = router
    robot = open_client(secure.client_endpoint(endpoint, "robot"))
    try:
        inbox = Inbox()
        robot.declare_subscriber(COMMAND_KEY, inbox)
        address = endpoint.split("/", 1)[1]
        attempts = {
            "no certificate": f"{endpoint}#root_ca_certificate_file={lab / 'ca.pem'}",
            "the planner's name from a rogue CA": (
                f"{endpoint}#root_ca_certificate_file={lab / 'ca.pem'};"
                f"connect_certificate_file={rogue / 'planner.pem'};"
                f"connect_private_key_file={rogue / 'planner.key'};enable_mtls=true"),
            "plain tcp": f"tcp/{address}",
        }
        for what, attempt in attempts.items():
            with pytest.raises(zenoh.ZError):
                session = quick_client(attempt)
                session.put(COMMAND_KEY, what.encode())  # not reached: shown for what it would do
                session.close()
        time.sleep(0.3)
        assert inbox.payloads() == []
    finally:
        robot.close()


def test_a_broken_lab_stops_the_router_with_a_clear_message(flow: Flow, lab: Path, rogue: Path,
                                                            tmp_path: Path) -> None:
    def broken(name: str, change: Callable[[Path], None]) -> Path:
        out = tmp_path / name
        shutil.copytree(lab, out)
        change(out)
        return out

    not_json = broken("not-json", lambda d: (d / "acl.json").write_text('{"enabled": true,\n  "rules": [,]}'))
    with pytest.raises(SecurityError, match=r"acl\.json:2:13: not valid JSON"):
        open_lab(not_json, flow)

    def misspell(d: Path) -> None:
        acl = json.loads((d / "acl.json").read_text())
        acl["rules"][3]["permision"] = acl["rules"][3].pop("permission")
        (d / "acl.json").write_text(json.dumps(acl))

    with pytest.raises(SecurityError, match=r"acl\.json: rules\[3\] \(id '.+'\): unknown field `permision`"):
        open_lab(broken("misspelt", misspell), flow).open_router(f"tls/127.0.0.1:{free_loopback_port()}")

    def allow_by_default(d: Path) -> None:
        acl = json.loads((d / "acl.json").read_text())
        acl["default_permission"] = "allow"
        (d / "acl.json").write_text(json.dumps(acl))

    with pytest.raises(SecurityError, match=r"default_permission\": \"deny\""):
        open_lab(broken("allow", allow_by_default), flow)

    with pytest.raises(SecurityError, match=r"us\.pem: missing"):
        open_lab(broken("missing", lambda d: (d / "us.pem").unlink()), flow)

    def rogue_planner(d: Path) -> None:
        for suffix in (".pem", ".key"):
            shutil.copy(rogue / f"planner{suffix}", d / f"planner{suffix}")

    with pytest.raises(SecurityError, match=r"planner\.pem: not signed by .*ca\.pem"):
        open_lab(broken("rogue", rogue_planner), flow)

    with pytest.raises(SecurityError, match=r"grants nothing to '_view'"):
        open_lab(broken("no-view-policy", _drop_policy(VIEW_ID)), flow, identities=[VIEW_ID])


def _drop_policy(identity: str) -> Callable[[Path], None]:
    def change(d: Path) -> None:
        acl = json.loads((d / "acl.json").read_text())
        acl["policies"] = [p for p in acl["policies"] if identity not in p["subjects"]]
        (d / "acl.json").write_text(json.dumps(acl))

    return change


def test_run_refuses_a_broken_lab_before_starting(lab: Path, tmp_path: Path) -> None:
    out = tmp_path / "lab"
    shutil.copytree(lab, out)
    (out / "acl.json").write_text("not json")
    result = run_cli("run", FLOW_FILE, "--secure", str(out), "--no-record", "--no-zygote", timeout=120)
    assert result.returncode == 2
    assert f"sonoflow run: {out / 'acl.json'}:1:1: not valid JSON" in result.stderr
    assert "[planner]" not in result.stderr  # nothing was started


def test_a_secure_run_gives_the_same_bytes_as_a_plain_one(lab: Path, tmp_path: Path) -> None:
    plain, secure = tmp_path / "plain.mcap", tmp_path / "secure.mcap"
    first = run_cli("run", FLOW_FILE, "--record", str(plain), "--rate", "max", timeout=180)
    assert first.returncode == 0, first.stderr[-3000:]
    second = run_cli("run", FLOW_FILE, "--record", str(secure), "--rate", "max", "--secure", str(lab), timeout=180)
    assert second.returncode == 0, second.stderr[-3000:]
    got, want = payloads_by_key(secure), payloads_by_key(plain)
    assert len(want["secure/us/filtered"]) == 50
    assert got == want


def test_the_plain_router_still_takes_plain_clients() -> None:
    """--secure is opt-in: without it nothing changes (the default loopback TCP router)."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router(endpoint)
    client = open_client(endpoint)
    try:
        assert router.info.zid() in set(client.info.routers_zid())
    finally:
        client.close()
        router.close()


def test_a_flow_runs_through_an_outside_router_made_from_zenohd_json5(lab: Path, tmp_path: Path) -> None:
    """Multi-host mode: the router is zenohd's config from ``sonoflow certs``; the launcher joins it
    as ``_launcher`` with ``--connect``, as every operator does with its own certificate."""
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    conf = zenoh.Config.from_file(str(lab / "zenohd.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))  # loopback instead of every interface
    router = zenoh.open(conf)
    try:
        out = tmp_path / "outside.mcap"
        result = run_cli("run", FLOW_FILE, "--record", str(out), "--rate", "max", "--secure", str(lab),
                         "--connect", endpoint, timeout=180)
    finally:
        router.close()
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(payloads_by_key(out)["secure/us/filtered"]) == 50


def _listening_tcp_inodes() -> dict[int, int]:
    """Socket inode -> port of every listening TCP socket (IPv4 and IPv6) on this machine."""
    found = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A":  # TCP_LISTEN
                found[int(fields[9])] = int(fields[1].rsplit(":", 1)[1], 16)
    return found


def _descendants(pid: int) -> set[int]:
    parents = {}
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            ppid = next(int(line.split()[1]) for line in status.read_text().splitlines() if line.startswith("PPid:"))
        except (OSError, StopIteration, ValueError):
            continue
        parents[int(status.parent.name)] = ppid
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - found
        found |= frontier
    return found


def _listening_ports(pid: int) -> set[int]:
    listening = _listening_tcp_inodes()
    ports = set()
    for fd in Path(f"/proc/{pid}/fd").glob("*"):
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inode = int(target[8:-1])
            if inode in listening:
                ports.add(listening[inode])
    return ports


def test_the_router_is_the_only_listener_of_a_secure_flow(lab: Path) -> None:
    """A peer that tries to connect to an operator directly finds nothing listening: every operator
    process is a client, and only the launcher's router holds a listening socket."""
    proc = subprocess.Popen(
        sonoflow_cmd("run", FLOW_FILE, "--secure", str(lab), "--no-record", "--set", "planner.duration_s=600"),
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        marker = runtime_file("secure")
        deadline = time.monotonic() + 120
        while not (marker.exists() and json.loads(marker.read_text())["pid"] == proc.pid):
            assert time.monotonic() < deadline and proc.poll() is None, "the flow did not start"
            time.sleep(0.05)
        endpoint = json.loads(marker.read_text())["endpoint"]
        assert endpoint.startswith("tls/127.0.0.1:")
        watcher = open_client(client_endpoint(endpoint, lab, "_launcher"))
        running: set[str] = set()
        done = threading.Event()

        def on_status(sample: zenoh.Sample) -> None:
            status = Status.decode(sample.payload.to_bytes())
            if status is not None and status.state == "running":
                running.add(status.id)
                if running >= {"planner", "robot", "us"}:
                    done.set()

        try:
            watcher.declare_subscriber(status_key("secure"), on_status)
            assert done.wait(120), f"only {sorted(running)} ran"
            children = _descendants(proc.pid)
            assert len(children) >= 3
            assert _listening_ports(proc.pid) == {int(endpoint.rsplit(":", 1)[1])}
            assert {pid: _listening_ports(pid) for pid in children} == {pid: set() for pid in children}
            echo = run_cli("echo", "secure/robot/filtered", "--count", "1", "--timeout", "5", timeout=60)
            assert echo.returncode == 2 and "runs with --secure: pass --connect" in echo.stderr
        finally:
            watcher.close()
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, 1), err[-3000:]


def test_secure_compose_services_run_a_flow_behind_the_barrier(lab: Path, tmp_path: Path) -> None:
    """What the services of ``sonoflow compose --secure`` do, as plain processes against a router made
    from zenohd.json5: each with its own certificate, started behind the liveliness barrier."""
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    conf = zenoh.Config.from_file(str(lab / "zenohd.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(conf)
    flow = load_flow(REPO / FLOW_FILE)
    rec = tmp_path / "compose.mcap"
    text = compose_yaml(flow, FLOW_FILE, secure="lab", mount=str(lab))
    assert "ca.key" not in text  # no container gets the CA's key
    try:
        run_compose_services(text, {"tls/zenoh:7447": endpoint, "recordings/secure-rig.mcap": str(rec)})
    finally:
        router.close()
    counts = {k: len(v) for k, v in payloads_by_key(rec).items()}
    assert counts["secure/us/filtered"] == 50


def test_compose_secure_needs_a_router_certificate_for_the_router_service(lab: Path) -> None:
    result = run_cli("compose", FLOW_FILE, "--secure", str(lab), timeout=120)
    assert result.returncode == 2
    assert "router.pem: not valid for zenoh" in result.stderr and "--host zenoh" in result.stderr


def test_restarts_re_send_through_the_policy(tmp_path: Path) -> None:
    """Sim time: a restarted consumer asks its producer to re-send what its predecessor had not
    handled (``@ack``, ``@resend``); under the policy it gets it, so no input is skipped. (Where the
    re-send starts depends on which acknowledgements left before the crash, with or without
    security, so the bytes are compared with the stamps, not with another run.)"""
    flow_file = "tests/flows/fault-restart.yaml"
    lab = tmp_path / "lab"
    make_lab(load_flow(REPO / flow_file), lab)
    rec = tmp_path / "secure.mcap"
    result = run_cli("run", flow_file, "--record", str(rec), "--secure", str(lab), timeout=180)
    assert result.returncode == 1, result.stderr[-3000:]  # the policy is exhausted, as configured
    assert "[faulty] restarting (restart 2 of 2)" in result.stderr
    passed = list(read_recording(rec).messages(keys=["faults/faulty/signal"]))
    assert [m.sequence for m in passed] == list(range(1, 11)) * 3
    stamps_ms = [round(decode(m.payload, "sonoflow_msgs/msg/Sample").header.stamp.nanosec / 1e6) for m in passed]
    assert stamps_ms[:10] == list(range(0, 100, 10))
    for first in (10, 20):  # each instance starts at or before the message its predecessor died on
        assert stamps_ms[first] <= stamps_ms[first - 1] + 10
        assert stamps_ms[first:first + 10] == list(range(stamps_ms[first], stamps_ms[first] + 100, 10))
