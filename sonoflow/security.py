"""Transport security for multi-host mode: a lab CA, one certificate per process, Zenoh access control.

``sonoflow certs FLOW --out DIR`` makes a local certificate authority and a certificate for every
identity of the flow (common name = operator id, plus the recorder, the view and the launcher), a
server certificate for the router, and ``acl.json``: Zenoh's ``access_control`` section, default deny,
derived from the flow. ``sonoflow run FLOW --secure DIR`` then runs the embedded router with a TLS
listener that demands a client certificate from that CA (mutual TLS) and enforces ``acl.json`` by
certificate common name; every process connects with its own certificate.

The policy grants each identity exactly the keys its role puts and subscribes (see node.py,
recorder.py, launcher.py): an operator publishes only its own outputs (so only the producer of the
robot's command input, and any console named for it, may command the robot), subscribes only to its
inputs, and touches the runtime's keys under ``<namespace>/@`` only where its role does. The stop
keys (``@ctl``) are put by the launcher alone; status and liveliness only under one's own id.

Zenoh behaviours the policy has to follow (found on zenoh 1.10): a *declared* publisher sends only
while it knows of a matching subscriber, and it learns of them through ``declare_subscriber``
messages the router sends it (egress), so every identity is granted egress declarations of the
flow's subscriptions, or its publications silently never leave. A rule matches a message when the
rule's key expression includes the message's; ``**`` never includes ``@``-chunks.

The certificate paths travel inside each client's endpoint string (``tls/host:port#root_ca_...``),
so the node, recorder and view processes need no option of their own for it.

The simpler option, ``sonoflow certs FLOW --out DIR --auth password``, makes a *password lab*: one
random password per identity (``NAME.password``, mode 0600), the router's dictionary
(``passwords.txt``, Zenoh's ``transport/auth/usrpwd/dictionary_file``) and the same policy with
subjects by ``usernames``. The router then listens on plain TCP: passwords authenticate, they do not
encrypt. A client's endpoint names its password file (``tcp/host:port#sonoflow_password_file=...``);
``transport.open_client`` takes that attribute off and puts user and password into the session
config, so the password itself is never on a command line.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from sonoflow.errors import SonoflowError
from sonoflow.flow import Flow
from sonoflow.protocol import RECORDER_ID, ack_key, alive_key, control_key, resend_key, status_key
from sonoflow.transport import block_wait_config

VIEW_ID = "_view"  # sonoflow.view.VIEW_ID (not imported: that module pulls in the Foxglove server)
LAUNCHER_ID = "_launcher"
"""The launcher's identity when it joins an outside router (``--connect``) instead of being it."""
ROUTER_CN = "sonoflow-router"
CA_FILE = "ca.pem"
CA_KEY_FILE = "ca.key"
ROUTER_NAME = "router"
ACL_FILE = "acl.json"
ZENOHD_FILE = "zenohd.json5"
DICTIONARY_FILE = "passwords.txt"
"""A password lab's ``user:password`` lines, read by the router only."""
PASSWORD_SUFFIX = ".password"
PASSWORD_ATTR = "sonoflow_password_file"
"""The endpoint attribute that names a client's password file (ours, taken off before Zenoh sees it)."""
LEAF_DAYS = 365
CA_DAYS = 3650
_PATH_UNSAFE = re.compile(r"[#;=]")


class SecurityError(SonoflowError):
    """A certificate directory or access-control file that cannot be used, and why."""


@dataclass(frozen=True)
class Grants:
    """What one identity may do, as key expressions per Zenoh message kind (router's view)."""

    put: set[str] = field(default_factory=set)
    """Puts it may send (ingress)."""
    subscribe: set[str] = field(default_factory=set)
    """Subscriptions it may declare, and so the puts the router may deliver to it (egress)."""
    token: set[str] = field(default_factory=set)
    """Liveliness tokens it may declare."""
    watch: set[str] = field(default_factory=set)
    """Liveliness subscriptions it may declare, and so the tokens it may be told of."""


def _data_inputs(flow: Flow, op_id: str) -> list[str]:
    return sorted({i.key for i in flow.operators[op_id].inputs.values() if i.key is not None})


def _recorded_keys(flow: Flow) -> list[str]:
    keys = set(flow.output_types())
    keys |= {i.key for op in flow.operators.values() for i in op.inputs.values() if i.kind == "key" and i.key}
    if flow.record is not None and flow.record.keys is not None:
        keys &= set(flow.record.keys)
    return sorted(keys)


def _outside_keys(flow: Flow) -> set[str]:
    """Keys the recorder and view subscribe one by one: those not under the namespace."""
    ns = flow.namespace
    keys = set(flow.output_types()) | {i.key for op in flow.operators.values() for i in op.inputs.values() if i.key}
    return {k for k in keys if not k.startswith(ns + "/")}


def operator_grants(flow: Flow, op_id: str) -> Grants:
    """An operator's node (sonoflow/node.py): its outputs, its inputs, and its own runtime keys."""
    ns = flow.namespace
    spec = flow.operators[op_id]
    g = Grants()
    for out in spec.outputs.values():
        g.put.add(out.key)
        g.subscribe.add(f"{ns}/@ack/*/{out.key}")  # sim-time credit: every consumer's acks
        for consumer in flow.consumers_of(out.key):
            g.put.add(resend_key(ns, consumer, out.key))
    for key in _data_inputs(flow, op_id):
        g.subscribe.update({key, resend_key(ns, op_id, key)})
        g.put.add(ack_key(ns, op_id, key))
    g.subscribe.update({control_key(ns, op_id), control_key(ns, "start")})
    g.put.add(status_key(ns, op_id))
    g.token.add(alive_key(ns, op_id))
    g.watch.add(alive_key(ns))  # --barrier (compose): waits for every peer's token
    return g


def recorder_grants(flow: Flow) -> Grants:
    ns = flow.namespace
    g = Grants(subscribe={f"{ns}/**", status_key(ns), control_key(ns, RECORDER_ID), *_outside_keys(flow)})
    g.put.add(status_key(ns, RECORDER_ID))
    g.put.update(ack_key(ns, RECORDER_ID, key) for key in _recorded_keys(flow))
    g.token.add(alive_key(ns, RECORDER_ID))
    return g


def view_grants(flow: Flow) -> Grants:
    """The Foxglove view only reads."""
    return Grants(subscribe={f"{flow.namespace}/**", *_outside_keys(flow)})


def launcher_grants(flow: Flow) -> Grants:
    """The launcher as a client of an outside router: start and stop signals, status, liveliness."""
    ns = flow.namespace
    g = Grants(subscribe={status_key(ns)}, watch={alive_key(ns)})
    g.put.add(control_key(ns, "start"))
    g.put.update(control_key(ns, target) for target in [*flow.operators, RECORDER_ID])
    return g


def console_grants(flow: Flow, inputs: Sequence[str]) -> Grants:
    """An operator console: may publish on the keys wired to ``inputs`` (``OP.PORT``, e.g. the
    robot's command input) and watch the flow's data and status."""
    ns = flow.namespace
    g = Grants(subscribe={f"{ns}/**", status_key(ns)})
    for item in inputs:
        g.put.add(input_key(flow, item))
    return g


def input_key(flow: Flow, item: str) -> str:
    """The key wired to input ``OP.PORT`` of the flow."""
    op_id, sep, port = item.partition(".")
    spec = flow.operators.get(op_id)
    if not sep or spec is None or port not in spec.inputs:
        known = sorted(f"{o.id}.{p}" for o in flow.operators.values() for p, i in o.inputs.items() if i.key)
        raise SecurityError(f"console input {item!r}: no such data input in flow {flow.name!r} "
                            f"(inputs: {', '.join(known)})")
    key = spec.inputs[port].key
    if key is None:
        raise SecurityError(f"console input {item!r} is a timer, not a key")
    return key


def flow_identities(flow: Flow, consoles: Mapping[str, Sequence[str]] | None = None) -> dict[str, Grants]:
    """Every identity of the flow and what it may do; ``consoles`` maps a console name to the
    inputs (``OP.PORT``) it may publish on."""
    ids: dict[str, Grants] = {op: operator_grants(flow, op) for op in flow.operators}
    ids[RECORDER_ID] = recorder_grants(flow)
    ids[VIEW_ID] = view_grants(flow)
    ids[LAUNCHER_ID] = launcher_grants(flow)
    for name, inputs in (consoles or {}).items():
        if name in ids:
            raise SecurityError(f"console name {name!r} is already an identity of the flow")
        ids[name] = console_grants(flow, inputs)
    for name in ids:
        check_identity_name(name)
    return ids


def check_identity_name(name: str) -> None:
    if not name or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
        raise SecurityError(f"identity {name!r}: use letters, digits, '_', '.' and '-' "
                            "(it names files and a certificate)")


def access_control(identities: dict[str, Grants], namespace: str, *,
                   subject_field: str = "cert_common_names") -> dict[str, Any]:
    """Zenoh's ``access_control`` section: default deny, one subject per identity (its certificate
    common name, or with ``subject_field="usernames"`` its user name), one rule per identity and
    message kind."""
    declared = set().union(*(g.subscribe for g in identities.values())) | {status_key(namespace)}
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rule_id: str, messages: list[str], flows: list[str], keys: Iterable[str]) -> str | None:
        exprs = sorted(keys)
        if not exprs:
            return None
        rules.append({"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": exprs})
        return rule_id

    for name, g in sorted(identities.items()):
        own = [
            rule(f"{name}/put", ["put", "delete"], ["ingress"], g.put),
            rule(f"{name}/subscribe", ["declare_subscriber"], ["ingress"], g.subscribe),
            rule(f"{name}/receive", ["put", "delete"], ["egress"], g.subscribe),
            # Without these a declared publisher never learns of its subscribers and sends nothing.
            rule(f"{name}/learn-subscribers", ["declare_subscriber"], ["egress"], declared) if g.put else None,
            rule(f"{name}/token", ["liveliness_token"], ["ingress"], g.token),
            rule(f"{name}/watch", ["declare_liveliness_subscriber"], ["ingress"], g.watch),
            rule(f"{name}/tokens", ["liveliness_token"], ["egress"], g.watch),
        ]
        subjects.append({"id": name, subject_field: [name]})
        policies.append({"id": name, "subjects": [name], "rules": [r for r in own if r is not None]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# -- certificates -----------------------------------------------------------------------------------
def _crypto() -> Any:
    try:
        import cryptography  # noqa: F401
    except ImportError as exc:  # pragma: no cover - an install problem, said plainly
        raise SecurityError("certificates need the 'cryptography' package: pip install cryptography") from exc
    from cryptography import x509

    return x509


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _write_pem(path: Path, data: bytes, *, private: bool = False) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(out: Path, *, common_name: str = "sonoflow lab CA", days: int = CA_DAYS) -> tuple[Any, Any]:
    """A self-signed CA (``ca.pem``, ``ca.key``) that may sign leaf certificates only."""
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    out.mkdir(parents=True, exist_ok=True)
    _write_pem(out / CA_FILE, _cert_pem(cert))
    _write_pem(out / CA_KEY_FILE, _key_pem(key), private=True)
    return cert, key


def issue(out: Path, name: str, common_name: str, ca: tuple[Any, Any], *, server_names: Sequence[str] = (),
          days: int = LEAF_DAYS) -> Path:
    """``NAME.pem``/``NAME.key`` signed by ``ca``: a client certificate, or with ``server_names``
    (DNS names or IP addresses) the router's server certificate."""
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_cert, ca_key = ca
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server_names else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1)).not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if server_names:
        alt: list[Any] = []
        for host in server_names:
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                alt.append(x509.DNSName(host))
        builder = builder.add_extension(x509.SubjectAlternativeName(alt), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    _write_pem(out / f"{name}.pem", _cert_pem(cert))
    _write_pem(out / f"{name}.key", _key_pem(key), private=True)
    return out / f"{name}.pem"


def load_ca(out: Path) -> tuple[Any, Any]:
    x509 = _crypto()
    from cryptography.hazmat.primitives import serialization

    cert = x509.load_pem_x509_certificate((out / CA_FILE).read_bytes())
    key = serialization.load_pem_private_key((out / CA_KEY_FILE).read_bytes(), password=None)
    return cert, key


def make_lab(flow: Flow, out: Path, *, consoles: Mapping[str, Sequence[str]] | None = None,
             hosts: Sequence[str] = (), listen: str = "tls/0.0.0.0:7447") -> list[Path]:
    """Everything ``run --secure`` needs in ``out``: the CA (kept if there is one), the router's
    certificate, one per identity, ``acl.json`` and a ``zenohd.json5`` for an outside router."""
    _check_dir_path(out)
    out.mkdir(parents=True, exist_ok=True)
    ca = load_ca(out) if (out / CA_FILE).exists() and (out / CA_KEY_FILE).exists() else make_ca(out)
    identities = flow_identities(flow, consoles)
    written = [out / CA_FILE]
    written.append(issue(out, ROUTER_NAME, ROUTER_CN, ca, server_names=["localhost", "127.0.0.1", *hosts]))
    for name in identities:
        written.append(issue(out, name, name, ca))
    acl = access_control(identities, flow.namespace)
    (out / ACL_FILE).write_text(json.dumps(acl, indent=2) + "\n")
    written.append(out / ACL_FILE)
    zenohd = {"mode": "router", "listen": {"endpoints": [listen]}, "scouting": {"multicast": {"enabled": False}},
              "transport": {"link": {"protocols": ["tls"], "tls": router_tls(out)}}, "access_control": acl}
    (out / ZENOHD_FILE).write_text(json.dumps(zenohd, indent=2) + "\n")
    written.append(out / ZENOHD_FILE)
    return written


def make_password_lab(flow: Flow, out: Path, *, consoles: Mapping[str, Sequence[str]] | None = None,
                      listen: str | None = None, tls: bool = False, hosts: Sequence[str] = ()) -> list[Path]:
    """A password lab in ``out``: ``NAME.password`` per identity (kept if there is one), the router's
    ``passwords.txt``, ``acl.json`` by user name and a ``zenohd.json5`` for an outside router.
    ``tls``: also a CA and the router's certificate, so the links are encrypted (server-side TLS:
    clients check the router, the router checks passwords)."""
    import secrets

    _check_dir_path(out)
    out.mkdir(parents=True, exist_ok=True)
    identities = flow_identities(flow, consoles)
    if not tls and (out / CA_FILE).exists():
        raise SecurityError(f"{out}: has a CA ({CA_FILE}), so `run --secure` would take it for a TLS lab; "
                            "add --tls or use another directory")
    written: list[Path] = []
    if tls:
        ca = load_ca(out) if (out / CA_FILE).exists() and (out / CA_KEY_FILE).exists() else make_ca(out)
        written.append(out / CA_FILE)
        written.append(issue(out, ROUTER_NAME, ROUTER_CN, ca, server_names=["localhost", "127.0.0.1", *hosts]))
    lines = []
    for name in identities:
        path = out / f"{name}{PASSWORD_SUFFIX}"
        password = read_password(path) if path.is_file() else secrets.token_urlsafe(24)
        _write_secret(path, password + "\n")
        lines.append(f"{name}:{password}")
        written.append(path)
    _write_secret(out / DICTIONARY_FILE, "\n".join(lines) + "\n")
    written.append(out / DICTIONARY_FILE)
    acl = access_control(identities, flow.namespace, subject_field="usernames")
    (out / ACL_FILE).write_text(json.dumps(acl, indent=2) + "\n")
    written.append(out / ACL_FILE)
    link: dict[str, Any] = {"protocols": ["tls" if tls else "tcp"]}
    if tls:
        link["tls"] = {**router_tls(out), "enable_mtls": False}
    zenohd = {"mode": "router", "listen": {"endpoints": [listen or f"{link['protocols'][0]}/0.0.0.0:7447"]},
              "scouting": {"multicast": {"enabled": False}},
              "transport": {"link": link,
                            "auth": {"usrpwd": {"dictionary_file": str((out / DICTIONARY_FILE).resolve())}}},
              "access_control": acl}
    (out / ZENOHD_FILE).write_text(json.dumps(zenohd, indent=2) + "\n")
    written.append(out / ZENOHD_FILE)
    return written


def _write_secret(path: Path, text: str) -> None:
    """Created 0600 from the start: the secret is never readable by others, not even for a moment."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_CREAT


def read_password(path: Path) -> str:
    """The one line of a ``NAME.password`` file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the password file: {exc.strerror} "
                            "(make the lab with `sonoflow certs FLOW --out DIR --auth password`)") from exc
    password = text.strip()
    if not password or "\n" in password or ":" in password:
        raise SecurityError(f"{path}: expected one line with the password (no ':'), got "
                            f"{len(text.splitlines())} lines")
    return password


def load_dictionary(path: Path) -> dict[str, str]:
    """The router's ``user:password`` lines, checked as Zenoh needs them; errors name the line."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the password dictionary: {exc.strerror}") from exc
    users: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue  # Zenoh skips blank lines too
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise SecurityError(f"{path}:{number}: expected user:password, got {line[:40]!r}")
        if user != user.strip() or password != password.strip():
            raise SecurityError(f"{path}:{number}: spaces around the user or password (Zenoh would keep them)")
        if user in users:  # Zenoh silently keeps one of them
            raise SecurityError(f"{path}:{number}: user {user!r} appears twice")
        users[user] = password
    if not users:
        raise SecurityError(f"{path}: no user:password lines")
    return users


def split_password_endpoint(endpoint: str) -> tuple[str, Path | None]:
    """``endpoint`` without our password-file attribute, and that file (None: there is none)."""
    base, sep, config = endpoint.partition("#")
    if not sep:
        return endpoint, None
    found: Path | None = None
    kept = []
    for item in config.split(";"):
        key, _, value = item.partition("=")
        if key == PASSWORD_ATTR:
            found = Path(value)
        elif item:
            kept.append(item)
    return (f"{base}#{';'.join(kept)}" if kept else base), found


def password_config(path: Path) -> dict[str, str]:
    """Zenoh's client ``transport/auth/usrpwd`` settings from a ``NAME.password`` file: user NAME."""
    name = path.name.removesuffix(PASSWORD_SUFFIX)
    if not path.name.endswith(PASSWORD_SUFFIX) or not name:
        raise SecurityError(f"{path}: a password file is named IDENTITY{PASSWORD_SUFFIX}")
    return {"user": name, "password": read_password(path)}


# -- using a lab directory --------------------------------------------------------------------------
def _check_dir_path(out: Path) -> None:
    if _PATH_UNSAFE.search(str(out.resolve() if not out.is_absolute() else out)):
        raise SecurityError(f"{out}: a certificate directory path may not contain '#', ';' or '=' "
                            "(it travels inside Zenoh endpoint strings)")


def router_tls(out: Path | str) -> dict[str, Any]:
    """The router's TLS settings; ``out`` as a string is taken as it is (a path inside a container)."""
    d = Path(out).resolve() if isinstance(out, Path) else Path(out)
    return {"root_ca_certificate": str(d / CA_FILE), "listen_certificate": str(d / f"{ROUTER_NAME}.pem"),
            "listen_private_key": str(d / f"{ROUTER_NAME}.key"), "enable_mtls": True,
            "close_link_on_expiration": True}


def client_endpoint(endpoint: str, out: Path | str, identity: str) -> str:
    """``endpoint`` (``tls/host:port``) with the CA and ``identity``'s certificate and key attached,
    as Zenoh reads per-endpoint TLS settings. ``out`` as a string is taken as it is (a path inside
    a container); a Path is resolved here."""
    d = Path(out).resolve() if isinstance(out, Path) else Path(out)
    _check_dir_path(d)
    if not endpoint.startswith("tls/"):
        raise SecurityError(f"{endpoint}: a secure flow connects over tls/, not {endpoint.split('/', 1)[0]}/")
    base = endpoint.split("#", 1)[0]
    return (f"{base}#root_ca_certificate_file={d / CA_FILE};connect_certificate_file={d / identity}.pem;"
            f"connect_private_key_file={d / identity}.key;enable_mtls=true")


def password_endpoint(endpoint: str, out: Path | str, identity: str, *, tls: bool = False) -> str:
    """``endpoint`` (``tcp/host:port``, or ``tls/`` with the lab CA attached) naming ``identity``'s
    password file, which the client reads (``transport.open_client``); ``out`` as a string is taken
    as it is."""
    d = Path(out).resolve() if isinstance(out, Path) else Path(out)
    _check_dir_path(d)
    scheme = "tls" if tls else "tcp"
    if not endpoint.startswith(f"{scheme}/"):
        raise SecurityError(f"{endpoint}: this password lab connects over {scheme}/, not {endpoint.split('/', 1)[0]}/")
    ca = f"root_ca_certificate_file={d / CA_FILE};" if tls else ""
    return f"{endpoint.split('#', 1)[0]}#{ca}{PASSWORD_ATTR}={d / identity}{PASSWORD_SUFFIX}"


def lab_kind(out: Path) -> str:
    """``password`` for a lab of ``--auth password`` (it has ``passwords.txt``; with ``--tls`` a CA
    too), else ``cert``."""
    return "password" if (out / DICTIONARY_FILE).exists() else "cert"


def load_acl(out: Path) -> dict[str, Any]:
    """``acl.json``, checked for the shape Zenoh needs; errors name the file, line and column."""
    path = out / ACL_FILE
    try:
        text = path.read_text()
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the access-control file: {exc.strerror} "
                            "(make it with `sonoflow certs FLOW --out DIR`)") from exc
    try:
        acl = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SecurityError(f"{path}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from exc
    if not isinstance(acl, dict):
        raise SecurityError(f"{path}: expected an object with enabled, default_permission, rules, subjects, policies")
    if acl.get("enabled") is not True or acl.get("default_permission") != "deny":
        raise SecurityError(f"{path}: a secure flow needs \"enabled\": true and \"default_permission\": \"deny\"")
    for section in ("rules", "subjects", "policies"):
        if not isinstance(acl.get(section), list):
            raise SecurityError(f"{path}: \"{section}\" must be a list")
    rule_ids = {r.get("id") for r in acl["rules"] if isinstance(r, dict)}
    subject_ids = {s.get("id") for s in acl["subjects"] if isinstance(s, dict)}
    for i, policy in enumerate(acl["policies"]):
        if not isinstance(policy, dict):
            raise SecurityError(f"{path}: policies[{i}] must be an object")
        for rid in policy.get("rules", []):
            if rid not in rule_ids:
                raise SecurityError(f"{path}: policies[{i}] names rule {rid!r}, which no rule has as its id")
        for sid in policy.get("subjects", []):
            if sid not in subject_ids:
                raise SecurityError(f"{path}: policies[{i}] names subject {sid!r}, which no subject has as its id")
    return acl


def _zenoh_reason(exc: BaseException) -> str:
    """The message inside a Zenoh config error, without its Rust source location."""
    found = re.search(r'msg: "(.*?)(?: at /[^"]*)?", location', str(exc))
    return found.group(1) if found else str(exc)


def _acl_problem(acl: dict[str, Any]) -> str | None:
    """Which entry of an access-control section Zenoh refuses, and why (None: each entry alone is fine)."""
    for section in ("rules", "subjects", "policies"):
        for i, entry in enumerate(acl.get(section, [])):
            probe = {"enabled": True, "default_permission": "deny", "rules": [], "subjects": [], "policies": []}
            probe[section] = [entry]
            try:
                zenoh.Config().insert_json5("access_control", json.dumps(probe))
            except zenoh.ZError as exc:
                label = entry.get("id") if isinstance(entry, dict) else None
                return f"{section}[{i}]{f' (id {label!r})' if label else ''}: {_zenoh_reason(exc)}"
    return None


def acl_subjects(acl: dict[str, Any], field: str = "cert_common_names") -> set[str]:
    """The certificate common names (or ``usernames``) the policy grants anything to."""
    granted = {sid for p in acl["policies"] if isinstance(p, dict) and p.get("rules") for sid in p.get("subjects", [])}
    return {cn for s in acl["subjects"] if isinstance(s, dict) and s.get("id") in granted
            for cn in s.get(field, [])}


def check_certificate(out: Path, name: str, ca_cert: Any, *, common_name: str | None = None) -> None:
    """``NAME.pem`` exists, is signed by the lab CA, is valid now and names ``common_name``."""
    x509 = _crypto()
    from cryptography.x509.oid import NameOID

    pem, key = out / f"{name}.pem", out / f"{name}.key"
    for path in (pem, key):
        if not path.is_file():
            raise SecurityError(f"{path}: missing (make the lab's certificates with `sonoflow certs FLOW --out {out}`)")
    try:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
    except ValueError as exc:
        raise SecurityError(f"{pem}: not a PEM certificate: {exc}") from exc
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{pem}: not signed by {out / CA_FILE} ({exc})") from exc
    except Exception as exc:  # cryptography's InvalidSignature
        raise SecurityError(f"{pem}: not signed by {out / CA_FILE} (bad signature: {type(exc).__name__})") from exc
    now = datetime.datetime.now(datetime.UTC)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise SecurityError(f"{pem}: valid only from {cert.not_valid_before_utc:%Y-%m-%d} to "
                            f"{cert.not_valid_after_utc:%Y-%m-%d}; issue a new one with `sonoflow certs`")
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    wanted = common_name or name
    if names != [wanted]:
        raise SecurityError(f"{pem}: common name {names} is not {wanted!r}")


@dataclass(frozen=True)
class SecureLab:
    """A checked certificate (or password) directory and its access-control policy, for one flow."""

    dir: Path
    acl: dict[str, Any]
    kind: str = "cert"
    """``cert``: mutual TLS; ``password``: Zenoh's user/password over plain TCP (or TLS)."""
    tls: bool = True
    """Links are TLS (always for ``cert``; for ``password`` when the lab has a CA)."""

    @property
    def scheme(self) -> str:
        """The link protocol the router listens on and clients connect with."""
        return "tls" if self.tls else "tcp"

    def client_endpoint(self, endpoint: str, identity: str) -> str:
        if self.kind == "password":
            return password_endpoint(endpoint, self.dir, identity, tls=self.tls)
        return client_endpoint(endpoint, self.dir, identity)

    def router_config(self, listen_endpoint: str, *, lossless: bool = False) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router"))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([listen_endpoint]))
        conf.insert_json5("connect/endpoints", "[]")
        conf.insert_json5("transport/link/protocols", json.dumps([self.scheme]))
        conf.insert_json5("transport/link/tx/queue/size/data", "16")  # as transport._config
        for path, value in block_wait_config(lossless).items():
            conf.insert_json5(path, value)
        if self.kind == "password":
            dictionary = str((self.dir / DICTIONARY_FILE).resolve())
            conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(dictionary))
        if self.tls:
            mtls = {"enable_mtls": self.kind == "cert"}  # a password lab has no client certificates
            for name, value in {**router_tls(self.dir), **mtls}.items():
                conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
        try:
            conf.insert_json5("access_control", json.dumps(self.acl))
        except zenoh.ZError as exc:
            raise SecurityError(f"{self.dir / ACL_FILE}: {_acl_problem(self.acl) or _zenoh_reason(exc)}") from exc
        return conf

    def open_router(self, listen_endpoint: str, *, lossless: bool = False) -> zenoh.Session:
        """The embedded router: TLS with client certificates from the lab CA (or user/password
        over TCP), default-deny ACL."""
        if not listen_endpoint.startswith(f"{self.scheme}/"):
            raise SecurityError(f"{listen_endpoint}: a secure router of this lab listens on {self.scheme}/ only")
        conf = self.router_config(listen_endpoint, lossless=lossless)
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            raise SecurityError(f"the secure router did not start ({self.dir}): {exc}") from exc


def open_lab(out: Path | str, flow: Flow, *, identities: Iterable[str] = ()) -> SecureLab:
    """Check ``out`` before anything starts: the CA, the router's certificate, ``acl.json``, and a
    certificate from the CA plus a policy for every process of the flow that will connect."""
    out = Path(out)
    if not out.is_dir():
        raise SecurityError(f"{out}: no such certificate directory (make one with `sonoflow certs FLOW --out {out}`)")
    _check_dir_path(out)
    if lab_kind(out) == "password":
        return _open_password_lab(out, flow, identities)
    x509 = _crypto()
    try:
        ca_cert = x509.load_pem_x509_certificate((out / CA_FILE).read_bytes())
    except OSError as exc:
        raise SecurityError(f"{out / CA_FILE}: cannot read the lab CA: {exc.strerror}") from exc
    except ValueError as exc:
        raise SecurityError(f"{out / CA_FILE}: not a PEM certificate: {exc}") from exc
    acl = load_acl(out)
    check_certificate(out, ROUTER_NAME, ca_cert, common_name=ROUTER_CN)
    granted = acl_subjects(acl)
    for name in [*flow.operators, *identities]:
        if name not in granted:
            raise SecurityError(f"{out / ACL_FILE}: grants nothing to {name!r}, so it could not take part; "
                                f"regenerate it with `sonoflow certs FLOW --out {out}`")
        check_certificate(out, name, ca_cert)
    return SecureLab(dir=out, acl=acl)


def _open_password_lab(out: Path, flow: Flow, identities: Iterable[str]) -> SecureLab:
    """A password lab: the dictionary parses, and every process has a policy by user name and a
    password file that matches its dictionary line."""
    users = load_dictionary(out / DICTIONARY_FILE)
    acl = load_acl(out)
    granted = acl_subjects(acl, "usernames")
    for name in [*flow.operators, *identities]:
        if name not in granted:
            raise SecurityError(f"{out / ACL_FILE}: grants nothing to user {name!r}, so it could not take part; "
                                f"regenerate it with `sonoflow certs FLOW --out {out} --auth password`")
        path = out / f"{name}{PASSWORD_SUFFIX}"
        if name not in users:
            raise SecurityError(f"{out / DICTIONARY_FILE}: has no line for {name!r}")
        if read_password(path) != users[name]:
            raise SecurityError(f"{path}: does not match {name!r}'s line in {out / DICTIONARY_FILE}")
    tls = (out / CA_FILE).exists()
    if tls:  # --tls: the router's certificate from the lab CA, as for a certificate lab
        x509 = _crypto()
        try:
            ca_cert = x509.load_pem_x509_certificate((out / CA_FILE).read_bytes())
        except ValueError as exc:
            raise SecurityError(f"{out / CA_FILE}: not a PEM certificate: {exc}") from exc
        check_certificate(out, ROUTER_NAME, ca_cert, common_name=ROUTER_CN)
    return SecureLab(dir=out, acl=acl, kind="password", tls=tls)


def check_router_names(out: Path, names: Sequence[str]) -> None:
    """The router's certificate is valid for each of ``names`` (a client verifies the name it dials)."""
    x509 = _crypto()
    path = out / f"{ROUTER_NAME}.pem"
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except OSError as exc:
        raise SecurityError(f"{path}: cannot read the router's certificate: {exc.strerror}") from exc
    try:
        alt = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        alt = x509.SubjectAlternativeName([])
    known = {str(n) for n in alt.get_values_for_type(x509.DNSName)}
    known |= {str(a) for a in alt.get_values_for_type(x509.IPAddress)}
    missing = [n for n in names if n not in known]
    if missing:
        raise SecurityError(f"{path}: not valid for {', '.join(missing)} (it names {', '.join(sorted(known))}); "
                            f"issue it again with `sonoflow certs FLOW --out {out} --host {missing[0]}`")


def parse_consoles(items: Sequence[str]) -> dict[str, list[str]]:
    """``NAME=OP.PORT[,OP.PORT...]`` items (repeatable per name) into name -> inputs."""
    consoles: dict[str, list[str]] = {}
    for item in items:
        name, sep, inputs = item.partition("=")
        if not sep or not name or not inputs:
            raise SecurityError(f"--console {item!r}: expected NAME=OP.PORT, e.g. console=robot.command")
        consoles.setdefault(name, []).extend(i for i in inputs.split(",") if i)
    return consoles
