"""Password labs (``sonoflow certs --auth password``): files, policy by user name, endpoint strings.
No sessions, so these run in the quick loop; tests/integration/test_security_password.py runs them."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
import zenoh

from sonoflow.flow import Flow, load_flow
from sonoflow.security import (
    DICTIONARY_FILE,
    SecurityError,
    access_control,
    flow_identities,
    lab_kind,
    load_dictionary,
    make_lab,
    make_password_lab,
    open_lab,
    password_config,
    password_endpoint,
    split_password_endpoint,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def rig() -> Flow:
    return load_flow(REPO / "tests" / "flows" / "secure-rig.yaml")


def test_a_password_lab_has_a_secret_per_identity_and_the_same_policy_by_user_name(rig: Flow, tmp_path: Path) -> None:
    written = make_password_lab(rig, tmp_path, consoles={"desk": ["robot.signal"]})
    names = set(flow_identities(rig, {"desk": ["robot.signal"]}))
    assert {p.name for p in written} == {f"{n}.password" for n in names} | {DICTIONARY_FILE, "acl.json",
                                                                           "zenohd.json5"}
    for path in [tmp_path / DICTIONARY_FILE, *(tmp_path / f"{n}.password" for n in names)]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    users = load_dictionary(tmp_path / DICTIONARY_FILE)
    assert set(users) == names
    assert len(set(users.values())) == len(users)  # random, one each
    assert all(len(pw) >= 32 for pw in users.values())
    assert password_config(tmp_path / "planner.password") == {"user": "planner", "password": users["planner"]}

    acl = json.loads((tmp_path / "acl.json").read_text())
    by_cert = access_control(flow_identities(rig, {"desk": ["robot.signal"]}), rig.namespace)
    assert acl["rules"] == by_cert["rules"] and acl["policies"] == by_cert["policies"]
    assert acl["subjects"] == [{"id": s["id"], "usernames": s["cert_common_names"]} for s in by_cert["subjects"]]
    assert lab_kind(tmp_path) == "password"
    assert open_lab(tmp_path, rig, identities=["desk"]).kind == "password"

    conf = zenoh.Config.from_file(str(tmp_path / "zenohd.json5"))  # Zenoh takes the outside router's file
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(tmp_path / DICTIONARY_FILE)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


def test_making_a_password_lab_again_keeps_the_passwords(rig: Flow, tmp_path: Path) -> None:
    make_password_lab(rig, tmp_path)
    before = load_dictionary(tmp_path / DICTIONARY_FILE)
    make_password_lab(rig, tmp_path, consoles={"desk": ["robot.signal"]})
    after = load_dictionary(tmp_path / DICTIONARY_FILE)
    assert {k: after[k] for k in before} == before
    assert "desk" in after


def test_certificate_labs_are_still_certificate_labs(rig: Flow, tmp_path: Path) -> None:
    make_lab(rig, tmp_path)
    assert lab_kind(tmp_path) == "cert"
    assert open_lab(tmp_path, rig).kind == "cert"


def test_the_password_file_travels_in_the_endpoint_and_is_taken_off_before_zenoh(tmp_path: Path) -> None:
    endpoint = password_endpoint("tcp/10.0.0.2:7447", tmp_path, "robot")
    assert endpoint == f"tcp/10.0.0.2:7447#sonoflow_password_file={tmp_path}/robot.password"
    assert split_password_endpoint(endpoint) == ("tcp/10.0.0.2:7447", tmp_path / "robot.password")
    assert split_password_endpoint("tls/h:1#a=1;sonoflow_password_file=/x/y.password;b=2") == \
        ("tls/h:1#a=1;b=2", Path("/x/y.password"))
    assert split_password_endpoint("tls/h:1#a=1") == ("tls/h:1#a=1", None)
    assert split_password_endpoint("tcp/h:1") == ("tcp/h:1", None)
    with pytest.raises(SecurityError, match="connects over tcp/"):
        password_endpoint("tls/h:1", tmp_path, "robot")


@pytest.mark.parametrize(("text", "error"), [
    ("planner secret\n", r":1: expected user:password"),
    ("planner:a\n:b\n", r":2: expected user:password"),
    ("planner:\n", r":1: expected user:password"),
    ("planner: a\n", r":1: spaces around"),
    ("planner:a\nplanner:b\n", r":2: user 'planner' appears twice"),
    ("\n\n", r": no user:password lines"),
])
def test_a_broken_dictionary_names_its_line(tmp_path: Path, text: str, error: str) -> None:
    path = tmp_path / DICTIONARY_FILE
    path.write_text(text)
    with pytest.raises(SecurityError, match=r"passwords\.txt" + error):
        load_dictionary(path)


def test_a_bad_password_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SecurityError, match=r"robot\.password: cannot read the password file"):
        password_config(tmp_path / "robot.password")
    (tmp_path / "robot.password").write_text("one\ntwo\n")
    with pytest.raises(SecurityError, match=r"robot\.password: expected one line"):
        password_config(tmp_path / "robot.password")
    (tmp_path / "robot.txt").write_text("secret\n")
    with pytest.raises(SecurityError, match=r"is named IDENTITY\.password"):
        password_config(tmp_path / "robot.txt")


def test_a_password_lab_with_tls_has_a_ca_and_a_router_certificate_only(rig: Flow, tmp_path: Path) -> None:
    make_password_lab(rig, tmp_path, tls=True, hosts=["rig.lab"])
    assert {p.name for p in tmp_path.glob("*.pem")} == {"ca.pem", "router.pem"}  # no client certificates
    lab = open_lab(tmp_path, rig)
    assert (lab.kind, lab.tls, lab.scheme) == ("password", True, "tls")
    endpoint = lab.client_endpoint("tls/rig.lab:7447", "robot")
    assert endpoint == (f"tls/rig.lab:7447#root_ca_certificate_file={tmp_path}/ca.pem;"
                        f"sonoflow_password_file={tmp_path}/robot.password")
    assert split_password_endpoint(endpoint) == (f"tls/rig.lab:7447#root_ca_certificate_file={tmp_path}/ca.pem",
                                                 tmp_path / "robot.password")
    conf = zenoh.Config.from_file(str(tmp_path / "zenohd.json5"))
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    with pytest.raises(SecurityError, match="add --tls or use another directory"):
        make_password_lab(rig, tmp_path)  # a plain password lab beside a CA would be read as a TLS lab


# -- compose (`sonoflow compose FLOW --secure DIR` with a password lab) ---------------------------
def _services(text: str) -> dict[str, dict]:
    import yaml

    return dict(yaml.safe_load(text)["services"])


@pytest.mark.parametrize("tls", [False, True])
def test_compose_with_a_password_lab_gives_each_service_only_its_own_password_file(
        rig: Flow, tmp_path: Path, tls: bool) -> None:
    from sonoflow.compose import compose_yaml
    from sonoflow.protocol import RECORDER_ID

    make_password_lab(rig, tmp_path, tls=tls)
    text = compose_yaml(rig, "tests/flows/secure-rig.yaml", secure="lab", auth="password", tls=tls)
    services = _services(text)
    scheme, ca = ("tls", ["./lab/ca.pem:/lab/ca.pem:ro"]) if tls else ("tcp", [])
    for service, identity in {"recorder": RECORDER_ID, **{op: op for op in rig.operators}}.items():
        spec = services[service]
        own = f"./lab/{identity}.password:/lab/{identity}.password:ro"
        assert [v for v in spec["volumes"] if v.startswith("./lab/")] == [*ca, own]
        endpoint = spec["command"][spec["command"].index("--connect") + 1]
        assert endpoint.startswith(f"{scheme}/zenoh:7447#")
        assert split_password_endpoint(endpoint)[1] == Path(f"/lab/{identity}.password")
    router = services["zenoh"]
    mounted = [v.split(":")[0].removeprefix("./lab/") for v in router["volumes"]]
    assert mounted == ([*["ca.pem", "router.pem", "router.key"]] if tls else []) + [DICTIONARY_FILE, "zenohd.json5"]
    assert f'transport/auth/usrpwd/dictionary_file:"/lab/{DICTIONARY_FILE}"' in router["command"]
    assert f'listen/endpoints:["{scheme}/0.0.0.0:7447"]' in router["command"]
    # Nothing secret in the file: no password, no CA key, no client certificate.
    for line in (tmp_path / DICTIONARY_FILE).read_text().splitlines():
        assert line.split(":", 1)[1] not in text
    assert "ca.key" not in text and "planner.key" not in text


def test_compose_without_a_lab_kind_it_knows_is_an_error(rig: Flow) -> None:
    from sonoflow.compose import compose_yaml

    with pytest.raises(ValueError, match="auth 'kerberos'"):
        compose_yaml(rig, "tests/flows/secure-rig.yaml", secure="lab", auth="kerberos")
