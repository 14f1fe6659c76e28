"""The access policy derived from a flow, and the lab files: no sessions, so these run in the quick loop."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from sonoflow.flow import Flow, load_flow
from sonoflow.protocol import RECORDER_ID
from sonoflow.security import (
    LAUNCHER_ID,
    VIEW_ID,
    SecurityError,
    access_control,
    check_certificate,
    client_endpoint,
    flow_identities,
    load_ca,
    make_lab,
    open_lab,
    parse_consoles,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def rig() -> Flow:
    return load_flow(REPO / "tests" / "flows" / "secure-rig.yaml")


def _allowed(acl: dict, identity: str, message: str, flow: str) -> set[str]:
    rules = {r["id"]: r for r in acl["rules"]}
    names = next(p["rules"] for p in acl["policies"] if p["subjects"] == [identity])
    return {k for n in names for k in rules[n]["key_exprs"]
            if message in rules[n]["messages"] and flow in rules[n]["flows"]}


def _includes(expr: str, key: str) -> bool:
    return bool(zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)))


def test_only_the_producer_of_the_robots_command_input_may_put_it(rig: Flow) -> None:
    acl = access_control(flow_identities(rig), rig.namespace)
    command = rig.operators["robot"].inputs["signal"].key
    assert command == "secure/planner/signal"
    may_put = {s["id"] for s in acl["subjects"]
               if any(_includes(e, command) for e in _allowed(acl, s["id"], "put", "ingress"))}
    assert may_put == {"planner"}


def test_each_operator_puts_its_outputs_and_its_own_runtime_keys_only(rig: Flow) -> None:
    acl = access_control(flow_identities(rig), rig.namespace)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert _allowed(acl, "robot", "put", "ingress") == {
        "secure/robot/filtered",                        # its output
        "secure/@resend/us/secure/robot/filtered",      # re-sends to its restarted consumer
        "secure/@ack/robot/secure/planner/signal",      # how far it took its input
        "secure/@status/robot",
    }
    assert _allowed(acl, "robot", "declare_subscriber", "ingress") == {
        "secure/planner/signal", "secure/@resend/robot/secure/planner/signal",
        "secure/@ack/*/secure/robot/filtered", "secure/@ctl/robot", "secure/@ctl/start",
    }
    assert _allowed(acl, "robot", "liveliness_token", "ingress") == {"secure/@alive/robot"}


def test_no_one_but_the_launcher_may_put_a_stop_or_start(rig: Flow) -> None:
    acl = access_control(flow_identities(rig), rig.namespace)
    for subject in acl["subjects"]:
        puts = _allowed(acl, subject["id"], "put", "ingress")
        stops = {e for e in puts if _includes(e, "secure/@ctl/robot") or _includes(e, "secure/@ctl/start")}
        assert stops == (set() if subject["id"] != LAUNCHER_ID else {"secure/@ctl/robot", "secure/@ctl/start"})


def test_the_view_only_reads_and_the_recorder_acknowledges_what_it_records(rig: Flow) -> None:
    acl = access_control(flow_identities(rig), rig.namespace)
    assert _allowed(acl, VIEW_ID, "put", "ingress") == set()
    assert _allowed(acl, VIEW_ID, "put", "egress") == {"secure/**"}
    acks = {e for e in _allowed(acl, RECORDER_ID, "put", "ingress") if "/@ack/" in e}
    assert acks == {f"secure/@ack/_recorder/{k}" for k in rig.output_types()}


def test_a_console_may_command_the_input_it_is_named_for(rig: Flow) -> None:
    acl = access_control(flow_identities(rig, parse_consoles(["desk=robot.signal"])), rig.namespace)
    assert _allowed(acl, "desk", "put", "ingress") == {"secure/planner/signal"}
    with pytest.raises(SecurityError, match=r"console input 'robot.comand': no such data input .*robot\.signal"):
        flow_identities(rig, {"desk": ["robot.comand"]})
    with pytest.raises(SecurityError, match="already an identity"):
        flow_identities(rig, {"planner": ["robot.signal"]})
    with pytest.raises(SecurityError, match=r"expected NAME=OP\.PORT"):
        parse_consoles(["desk"])


def test_the_generated_sections_are_what_zenoh_accepts(rig: Flow, tmp_path: Path) -> None:
    make_lab(rig, tmp_path)
    conf = zenoh.Config()
    conf.insert_json5("access_control", (tmp_path / "acl.json").read_text())
    zenohd = zenoh.Config.from_file(str(tmp_path / "zenohd.json5"))
    assert json.loads(zenohd.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(zenohd.get_json("access_control/default_permission")) == "deny"


def test_every_identity_gets_a_certificate_from_the_lab_ca(rig: Flow, tmp_path: Path) -> None:
    make_lab(rig, tmp_path)
    ca_cert, _ = load_ca(tmp_path)
    for name in [*rig.operators, RECORDER_ID, VIEW_ID, LAUNCHER_ID]:
        check_certificate(tmp_path, name, ca_cert)
        assert (tmp_path / f"{name}.key").stat().st_mode & 0o077 == 0  # private keys are the owner's only
    first = (tmp_path / "ca.pem").read_bytes()
    make_lab(rig, tmp_path)  # again: the CA stays, so certificates issued before stay valid
    assert (tmp_path / "ca.pem").read_bytes() == first
    assert open_lab(tmp_path, rig, identities=[RECORDER_ID]).dir == tmp_path


def test_the_certificates_travel_in_the_endpoint(tmp_path: Path) -> None:
    endpoint = client_endpoint("tls/127.0.0.1:7447", tmp_path, "robot")
    base, _, settings = endpoint.partition("#")
    assert base == "tls/127.0.0.1:7447"
    assert dict(s.split("=", 1) for s in settings.split(";")) == {
        "root_ca_certificate_file": str(tmp_path.resolve() / "ca.pem"),
        "connect_certificate_file": str(tmp_path.resolve() / "robot.pem"),
        "connect_private_key_file": str(tmp_path.resolve() / "robot.key"),
        "enable_mtls": "true",
    }
    with pytest.raises(SecurityError, match="over tls/, not tcp/"):
        client_endpoint("tcp/127.0.0.1:7447", tmp_path, "robot")
    with pytest.raises(SecurityError, match="may not contain"):
        client_endpoint("tls/127.0.0.1:7447", tmp_path / "a;b", "robot")


def test_the_view_id_is_the_views_own() -> None:
    from sonoflow.view import VIEW_ID as views_own

    assert views_own == VIEW_ID
