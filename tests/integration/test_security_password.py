"""User/password authentication (a password lab) with default-deny access control, on real sessions.

The router is the one ``sonoflow run --secure`` embeds for a lab of ``sonoflow certs --auth
password``: plain TCP, Zenoh's ``usrpwd`` dictionary, the flow's policy by user name. As in
test_security.py every assertion is on the receiving side. Loopback only, multicast scouting off.
"""

from __future__ import annotations

import json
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
from sonoflow.protocol import RECORDER_ID, Control, control_key
from sonoflow.security import (
    DICTIONARY_FILE,
    SecureLab,
    SecurityError,
    make_password_lab,
    open_lab,
    password_endpoint,
)
from sonoflow.transport import SequencedPublisher, free_loopback_port, open_client
from tests.conftest import REPO, payloads_by_key, run_cli, sonoflow_cmd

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
    """The flow's password lab, plus a user ``intruder`` the router knows but no policy names."""
    out = tmp_path_factory.mktemp("plab")
    make_password_lab(flow, out)
    with (out / DICTIONARY_FILE).open("a") as f:
        f.write("intruder:intruder-secret\n")
    (out / "intruder.password").write_text("intruder-secret\n")
    return out


@pytest.fixture
def router(flow: Flow, lab: Path) -> Iterator[tuple[str, SecureLab]]:
    secure = open_lab(lab, flow, identities=[RECORDER_ID])
    assert secure.kind == "password"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    session = secure.open_router(endpoint)
    try:
        yield endpoint, secure
    finally:
        session.close()


def quick_client(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Session:
    """A client that gives up after 2 s, with the given credentials (None: none at all)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "2000")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    if password is not None:
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


class Inbox:
    """What one receiving session got."""

    def __init__(self) -> None:
        self.got: list[bytes] = []
        self.arrived = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.arrived:
            self.got.append(sample.payload.to_bytes())
            self.arrived.notify_all()

    def wait_for(self, payload: bytes, timeout_s: float = WAIT_S) -> bool:
        with self.arrived:
            return self.arrived.wait_for(lambda: payload in self.got, timeout_s)

    def payloads(self) -> set[bytes]:
        with self.arrived:
            return set(self.got)


def keep_putting(put: Callable[[], None], done: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        put()
        time.sleep(0.05)


def test_the_planners_password_commands_the_robot_and_nobody_elses(router: tuple[str, SecureLab],
                                                                   lab: Path) -> None:
    """The planner, by its password, reaches the robot; an authenticated user without a policy and a
    flow member without the right (``us``) put the command key in vain, and cannot send a stop."""
    endpoint, secure = router
    robot = open_client(secure.client_endpoint(endpoint, "robot"))
    intruder = open_client(password_endpoint(endpoint, lab, "intruder"))  # the router lets it in
    us = open_client(secure.client_endpoint(endpoint, "us"))
    planner = open_client(secure.client_endpoint(endpoint, "planner"))
    try:
        inbox, stops, overheard = Inbox(), Inbox(), Inbox()
        robot.declare_subscriber(COMMAND_KEY, inbox)
        robot.declare_subscriber(control_key("secure", "robot"), stops)
        intruder.declare_subscriber("secure/**", overheard)
        for _ in range(20):
            intruder.put(COMMAND_KEY, b"intruder")
            intruder.put(control_key("secure", "robot"), Control.STOP.encode())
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
        assert inbox.payloads() == {b"planner", b"planner-last"}
        assert stops.payloads() == set()
        assert overheard.payloads() <= {b"intruder"}  # only its own puts, delivered inside its session
    finally:
        for session in (planner, us, intruder, robot):
            session.close()


def test_a_wrong_password_or_no_credentials_cannot_connect(router: tuple[str, SecureLab], lab: Path,
                                                           tmp_path: Path) -> None:
    endpoint, secure = router
    robot = open_client(secure.client_endpoint(endpoint, "robot"))
    try:
        inbox = Inbox()
        robot.declare_subscriber(COMMAND_KEY, inbox)
        with pytest.raises(zenoh.ZError, match="Timeout"):
            quick_client(endpoint, "planner", "not-the-password")
        with pytest.raises(zenoh.ZError, match="Timeout"):
            quick_client(endpoint)
        with pytest.raises(zenoh.ZError, match="Timeout"):
            quick_client(endpoint, "nobody", "whatever")
        forged = tmp_path / "planner.password"  # the planner's name with a guessed password, the sonoflow way
        forged.write_text("guessed\n")
        with pytest.raises(zenoh.ZError, match="Timeout"):
            quick_client_from_file(endpoint, forged)
        assert inbox.payloads() == set()
        planner = quick_client(endpoint, "planner", (lab / "planner.password").read_text().strip())
        planner.close()  # the right password on the same router does connect
    finally:
        robot.close()


def quick_client_from_file(endpoint: str, password_file: Path) -> zenoh.Session:
    """``open_client``'s reading of a password endpoint, with a 2 s timeout."""
    from sonoflow.security import password_config, split_password_endpoint

    base, path = split_password_endpoint(f"{endpoint}#sonoflow_password_file={password_file}")
    assert base == endpoint and path == password_file
    auth = password_config(path)
    return quick_client(base, auth["user"], auth["password"])


def test_a_broken_password_lab_gives_a_clear_error(flow: Flow, lab: Path, tmp_path: Path) -> None:
    def broken(name: str, change: Callable[[Path], None]) -> Path:
        out = tmp_path / name
        shutil.copytree(lab, out)
        change(out)
        return out

    def colon_missing(d: Path) -> None:
        lines = (d / DICTIONARY_FILE).read_text().splitlines()
        lines[2] = lines[2].replace(":", " ")
        (d / DICTIONARY_FILE).write_text("\n".join(lines) + "\n")

    with pytest.raises(SecurityError, match=r"passwords\.txt:3: expected user:password"):
        open_lab(broken("colon", colon_missing), flow)
    with pytest.raises(SecurityError, match=r"passwords\.txt:3: user 'robot' appears twice"):
        open_lab(broken("twice", lambda d: (d / DICTIONARY_FILE).write_text("robot:a\n\nrobot:b\n")), flow)
    with pytest.raises(SecurityError, match=r"passwords\.txt: no user:password lines"):
        open_lab(broken("empty", lambda d: (d / DICTIONARY_FILE).write_text("\n")), flow)
    with pytest.raises(SecurityError, match=r"robot\.password: does not match 'robot'"):
        open_lab(broken("mismatch", lambda d: (d / "robot.password").write_text("other\n")), flow)
    with pytest.raises(SecurityError, match=r"us\.password: cannot read the password file"):
        open_lab(broken("missing", lambda d: (d / "us.password").unlink()), flow)
    with pytest.raises(SecurityError, match=r"ca\.pem: not a PEM certificate"):  # a CA makes it a TLS lab
        open_lab(broken("bad-ca", lambda d: (d / "ca.pem").write_text("")), flow)

    def drop_us(d: Path) -> None:
        acl = json.loads((d / "acl.json").read_text())
        acl["policies"] = [p for p in acl["policies"] if "us" not in p["subjects"]]
        (d / "acl.json").write_text(json.dumps(acl))

    with pytest.raises(SecurityError, match=r"grants nothing to user 'us'"):
        open_lab(broken("no-policy", drop_us), flow)
    # What our check guards against: Zenoh itself refuses the router, with a less helpful message.
    unchecked = broken("zenoh-only", lambda d: (d / DICTIONARY_FILE).write_text("planner secret\n"))
    with pytest.raises(SecurityError, match=r"router did not start.*Invalid user-password dictionary file"):
        SecureLab(dir=unchecked, acl=json.loads((unchecked / "acl.json").read_text()), kind="password",
                  tls=False).open_router(
            f"tcp/127.0.0.1:{free_loopback_port()}")


def test_run_refuses_a_broken_dictionary_before_starting(lab: Path, tmp_path: Path) -> None:
    out = tmp_path / "lab"
    shutil.copytree(lab, out)
    (out / DICTIONARY_FILE).write_text("planner=secret\n")
    result = run_cli("run", FLOW_FILE, "--secure", str(out), "--no-record", "--no-zygote", timeout=120)
    assert result.returncode == 2
    assert f"sonoflow run: {out / DICTIONARY_FILE}:1: expected user:password" in result.stderr
    assert "[planner]" not in result.stderr  # nothing was started


def test_a_password_run_gives_the_same_bytes_as_a_plain_one(lab: Path, tmp_path: Path) -> None:
    """Every process (operators, recorder) authenticates with its own password and is allowed what
    the flow needs: the recording equals a plain run's."""
    plain, secure = tmp_path / "plain.mcap", tmp_path / "secure.mcap"
    first = run_cli("run", FLOW_FILE, "--record", str(plain), "--rate", "max", timeout=180)
    assert first.returncode == 0, first.stderr[-3000:]
    second = run_cli("run", FLOW_FILE, "--record", str(secure), "--rate", "max", "--secure", str(lab), timeout=180)
    assert second.returncode == 0, second.stderr[-3000:]
    got, want = payloads_by_key(secure), payloads_by_key(plain)
    assert len(want["secure/us/filtered"]) == 50
    assert got == want


def test_a_flow_runs_through_an_outside_router_made_from_the_password_zenohd_json5(lab: Path,
                                                                                    tmp_path: Path) -> None:
    """Multi-host mode: zenohd's config from ``certs --auth password``; the launcher joins as
    ``_launcher`` with its own password, as every operator does."""
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    conf = zenoh.Config.from_file(str(lab / "zenohd.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(conf)
    try:
        out = tmp_path / "outside.mcap"
        result = run_cli("run", FLOW_FILE, "--record", str(out), "--rate", "max", "--secure", str(lab),
                         "--connect", endpoint, timeout=180)
    finally:
        router.close()
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(payloads_by_key(out)["secure/us/filtered"]) == 50


def _stage_mounts(volumes: list[str], compose_dir: Path, mount: str, into: Path) -> None:
    """What compose's bind mounts give a container: only the listed files, under ``into`` instead
    of ``mount``."""
    for volume in volumes:
        host, target, *_ = volume.split(":")
        if not target.startswith(mount + "/"):
            continue
        dest = into / target.removeprefix(mount + "/")
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(compose_dir / host, dest)


def _router_from_command(argv: list[str]) -> zenoh.Config:
    """zenohd's ``-c FILE --cfg KEY:JSON5 ...`` as a router config (the image's zenohd is not here)."""
    conf: zenoh.Config | None = None
    items = iter(argv)
    for arg in items:
        if arg == "-c":
            conf = zenoh.Config.from_file(next(items))
        elif arg == "--cfg":
            assert conf is not None, "the router command gives --cfg before -c"
            key, value = next(items).split(":", 1)
            conf.insert_json5(key, value)
        else:
            raise AssertionError(f"unexpected router argument {arg!r}")
    assert conf is not None
    return conf


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_password_compose_services_run_a_flow_behind_the_barrier(flow: Flow, tmp_path: Path, tls: bool) -> None:
    """The services of ``sonoflow compose --secure`` for a password lab, as plain processes, each
    seeing only the files compose mounts for it (the lab itself is gone, so zenohd.json5's own
    dictionary path is dead and the router works only through the command's --cfg); the router is
    zenohd's command applied to a session config. The planner's commands reach the robot (its
    filtered output is recorded), and the flow records all of it."""
    made = tmp_path / "compose" / "lab"
    make_password_lab(flow, made, tls=tls)
    mount = "/lab"
    text = compose_yaml(flow, FLOW_FILE, secure="lab", mount=mount, auth="password", tls=tls)
    import yaml

    services = yaml.safe_load(text)["services"]
    roots = {}
    for name, spec in services.items():
        roots[name] = tmp_path / "containers" / name
        _stage_mounts(spec.get("volumes", []), made.parent, mount, roots[name])
    shutil.rmtree(made)
    scheme = "tls" if tls else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{free_loopback_port()}"
    router_argv = [a.replace(mount + "/", f"{roots['zenoh']}/").replace(f"{scheme}/0.0.0.0:7447", endpoint)
                   for a in services["zenoh"]["command"]]
    router = zenoh.open(_router_from_command(router_argv))
    rec = tmp_path / "compose.mcap"
    procs: dict[str, subprocess.Popen[str]] = {}
    recorder: subprocess.Popen[str] | None = None
    try:
        for name, spec in services.items():
            if name == "zenoh":
                continue
            argv = [a.replace(f"{scheme}/zenoh:7447", endpoint).replace(mount + "/", f"{roots[name]}/")
                    .replace("recordings/secure-rig.mcap", str(rec)) for a in spec["command"]]
            assert not any(p.read_text().strip() in " ".join(argv)
                           for p in roots[name].glob("*.password")), "a password on a command line"
            procs[name] = subprocess.Popen([sonoflow_cmd()[0], *argv[1:]], cwd=REPO, stdout=subprocess.PIPE,
                                           stderr=subprocess.STDOUT, text=True)
        recorder = procs.pop("recorder")
        for p in procs.values():
            out, _ = p.communicate(timeout=120)
            assert p.returncode == 0, out[-3000:]
        time.sleep(0.5)
        recorder.send_signal(signal.SIGTERM)
        out, _ = recorder.communicate(timeout=30)
        assert recorder.returncode == 0, out[-3000:]
    finally:
        for p in [*procs.values(), *([recorder] if recorder is not None else [])]:
            if p.poll() is None:
                p.kill()
                p.communicate()
        router.close()
    counts = {k: len(v) for k, v in payloads_by_key(rec).items()}
    assert counts[COMMAND_KEY] == 50
    assert counts["secure/robot/filtered"] == 50  # the robot got every command of the planner
    assert counts["secure/us/filtered"] == 50


def test_compose_takes_a_password_lab_and_a_tls_one_needs_the_router_service_name(lab: Path, tls_lab: Path) -> None:
    result = run_cli("compose", FLOW_FILE, "--secure", str(lab))
    assert result.returncode == 0, result.stderr
    assert "#sonoflow_password_file=/lab/planner.password" in result.stdout
    assert (lab / "planner.password").read_text().strip() not in result.stdout
    result = run_cli("compose", FLOW_FILE, "--secure", str(tls_lab))
    assert result.returncode == 2
    assert "router.pem: not valid for zenoh" in result.stderr and "--host zenoh" in result.stderr


# -- passwords over TLS (`certs --auth password --tls`) -------------------------------------------
@pytest.fixture(scope="module")
def tls_lab(flow: Flow, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plab-tls")
    make_password_lab(flow, out, tls=True)
    return out


def tls_client(endpoint: str, lab: Path, user: str | None, password: str | None) -> zenoh.Session:
    """A TLS client that trusts the lab CA, with the given credentials, giving up after 2 s."""
    return quick_client(f"{endpoint}#root_ca_certificate_file={lab / 'ca.pem'}", user, password)


def test_passwords_over_tls_command_the_robot_and_shut_out_the_rest(flow: Flow, tls_lab: Path) -> None:
    secure = open_lab(tls_lab, flow, identities=[RECORDER_ID])
    assert (secure.kind, secure.scheme) == ("password", "tls")
    port = free_loopback_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = secure.open_router(endpoint)
    try:
        robot = open_client(secure.client_endpoint(endpoint, "robot"))
        planner = open_client(secure.client_endpoint(endpoint, "planner"))
        try:
            inbox = Inbox()
            robot.declare_subscriber(COMMAND_KEY, inbox)
            publisher = SequencedPublisher(planner, COMMAND_KEY, "sonoflow_msgs/msg/Sample")
            keep_putting(lambda: publisher.put(b"planner"), lambda: inbox.wait_for(b"planner", 0))
            assert inbox.wait_for(b"planner"), "the planner's command did not reach the robot over TLS"
            planner_password = (tls_lab / "planner.password").read_text().strip()
            with pytest.raises(zenoh.ZError, match="Timeout"):
                tls_client(endpoint, tls_lab, "planner", "not-the-password")
            with pytest.raises(zenoh.ZError, match="Timeout"):
                tls_client(endpoint, tls_lab, None, None)
            with pytest.raises(zenoh.ZError, match="Timeout"):  # the right password, but not over TLS
                quick_client(f"tcp/127.0.0.1:{port}", "planner", planner_password)
            time.sleep(0.3)
            assert inbox.payloads() == {b"planner"}
        finally:
            planner.close()
            robot.close()
    finally:
        router.close()


def test_a_flow_runs_with_passwords_over_tls(tls_lab: Path, tmp_path: Path) -> None:
    out = tmp_path / "tls.mcap"
    result = run_cli("run", FLOW_FILE, "--record", str(out), "--rate", "max", "--secure", str(tls_lab), timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    assert len(payloads_by_key(out)["secure/us/filtered"]) == 50
