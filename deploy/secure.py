"""Security for several hosts from one command: signing key, TLS, credentials, ACL, Zenoh configs.

    python -m deploy.secure init --out DIR --hosts A=10.99.0.1,B=10.99.0.2,C=10.99.0.3
    python -m deploy.secure init --out DIR --inventory deploy/inventory.example.toml

writes, for a swarm whose processes are clients of a router on their own host (robots publish
through their host's router; the routers are linked to each other):

    DIR/swarm.key              the swarm's 32-byte MAVLink signing key (every process)
    DIR/ca/ca.key, ca.crt      the TLS certificate authority (ca.key stays here: copy it nowhere)
    DIR/credentials.txt        every usrpwd user:password (Zenoh's dictionary format)
    DIR/acl.json5              the access-control rules the routers enforce (for reading)
    DIR/manifest.json          hosts, endpoints, users and files per host
    DIR/hosts/<name>/          what host <name> needs, nothing more: ca.crt, host.crt, host.key
                               (its processes' TLS identity, common name <name>), router.crt,
                               router.key (its router's, common name router-<name>), swarm.key, credentials.txt (its processes' and the routers' users), router.json5 (TLS
                               listener with mutual TLS, usrpwd and the ACL, connected to the
                               routers of the hosts listed before it) and one client config per process it runs (world.json5,
                               recorder.json5, launcher.json5, robot-<id>.json5)

Copy DIR/hosts/<name>/ to host <name> and start its processes with those files, e.g.

    python -m deploy.router --zenoh-config hosts/A/router.json5
    python -m world --zenoh-config hosts/A/world.json5 --key-file hosts/A/swarm.key ...
    python -m agents.follower --id 2 --zenoh-config hosts/B/robot-2.json5 --key-file hosts/B/swarm.key

The ACL (Zenoh access_control, default deny, on every router): robot <id> may publish only its own
cmd, estimate, status and heartbeat (``swarm/<s>/<id>/...``), serve only its own command history
and declare only its own liveliness token; only the world publishes sensing (``swarm/<s>/*/bearing``,
``.../relobs``, ``swarm/<s>/250/tick``), truth (``swarm/<s>/truth/*``) and serves the scenario;
robots are never sent truth. Routers trust each other (each enforces the rules for its own clients).
docs/security.md has the details, the figures and what is not done.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import secrets
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy import inventory
from protocol import keys
from protocol.signing import generate_key, save_key
from protocol.transport.zenoh_transport import load_config_file as load_config  # a config as a dict

__all__ = ["Host", "Plan", "parse_hosts", "load_inventory", "make_plan", "acl_config", "router_config",
           "client_config", "load_config", "write", "main"]

ROLES = inventory.ROLES
DEFAULT_PORT = inventory.DEFAULT_PORT
_ROBOT_TOPICS = (keys.TOPIC_CMD, keys.TOPIC_ESTIMATE, keys.TOPIC_STATUS, keys.TOPIC_HEARTBEAT)

SecureError = inventory.InventoryError
"""Bad input: one line, printed as ``error: ...`` (the inventory's error: one parser for both)."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    port: int = DEFAULT_PORT
    runs: tuple[str, ...] = ()
    """Processes this host runs: ``world``, ``recorder``, ``launcher``, ``robot-<id>``."""

    @property
    def endpoint(self) -> str:
        a = self.address
        return f"tls/[{a}]:{self.port}" if ":" in a else f"tls/{a}:{self.port}"


@dataclass(frozen=True)
class Plan:
    swarm: str
    robots: tuple[int, ...]
    hosts: tuple[Host, ...]
    days: int = 365
    users: dict[str, str] = field(default_factory=dict)
    """username -> password, for every process role and every router (``router-<host>``)."""


parse_robots = inventory.parse_robots


def parse_hosts(text: str) -> list[Host]:
    """``A,B`` or ``A=10.99.0.1,B=10.99.0.2:7448``: names, addresses (default 127.0.0.1), ports."""
    specs, given = [], []
    for item in [t.strip() for t in text.split(",")]:
        name, _, rest = item.partition("=")
        name = inventory.check_name(name.strip())
        addr, port = rest.strip() or "127.0.0.1", None
        if rest.count(":") == 1:  # name=address:port (an IPv6 address has several colons: no port)
            addr, p = rest.split(":")
            if not p.isdigit():
                raise SecureError(f"bad port {p!r} for host {name}: an integer in 1..65535")
            port = inventory.check_port(int(p), name)
        specs.append(inventory.HostSpec(name, inventory.check_address(addr.strip(), name), port or DEFAULT_PORT))
        given.append(port is not None)
    return [Host(h.name, h.address, h.port) for h in inventory.default_ports(specs, given)]


def load_inventory(path: str | os.PathLike[str]) -> tuple[dict[str, Any], list[Host]]:
    """The ``[[hosts]]`` of an inventory (deploy/inventory.py reads them: ``name``, ``address``,
    optional ``port``, ``runs`` and ``router``) and its top-level ``swarm``/``scenario``; the
    launcher's other keys are not this command's business. Returns (``swarm``/``scenario`` if
    given, hosts)."""
    doc = inventory.read_toml(path)
    hosts = [Host(h.name, h.address, h.port, h.runs) for h in inventory.read_hosts(doc, str(Path(path)))]
    top = {k: doc[k] for k in ("swarm", "scenario") if k in doc}
    if isinstance(top.get("scenario"), str) and top["scenario"].endswith(".toml"):
        top["scenario"] = str(inventory._rel(Path(path).resolve().parent, top["scenario"], "scenario"))
    return top, hosts


def make_plan(swarm: str, robots: tuple[int, ...], hosts: list[Host], days: int = 365) -> Plan:
    """Check the hosts and give every one its processes (all of them where it names none) and
    every process and router a random password."""
    if not hosts:
        raise SecureError("no hosts")
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise SecureError(f"host names must differ (got {', '.join(names)})")
    eps = [(h.address, h.port) for h in hosts]
    if len(set(eps)) != len(eps):
        raise SecureError("two hosts on the same address and port: give them different ports")
    if not 1 <= days <= 3650:
        raise SecureError(f"--days must be 1..3650 (got {days})")
    keys.prefix(swarm)  # ValueError for a bad swarm name
    every = ROLES + tuple(f"robot-{i}" for i in robots)
    named = {r for h in hosts for r in h.runs}
    if named:
        unknown = sorted(r for r in named if r not in every)
        if unknown:
            raise SecureError(f"robot(s) {', '.join(unknown)} not in the swarm's robots {list(robots)}")
        for role in sorted(named):
            where = [h.name for h in hosts if role in h.runs]
            if len(where) > 1:
                raise SecureError(f"{role} runs on several hosts ({', '.join(where)}); each process runs once")
    hosts = [h if h.runs or named else Host(h.name, h.address, h.port, every) for h in hosts]
    users = {u: secrets.token_urlsafe(24) for u in every + tuple(f"router-{h.name}" for h in hosts)}
    return Plan(swarm, tuple(robots), tuple(hosts), days, users)


# ----------------------------------------------------------------------------------------- ACL

_ALL_MSGS = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
             "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rid: str, flows: list[str], messages: list[str], key_exprs: list[str], permission: str = "allow") -> dict:
    return {"id": rid, "messages": messages, "flows": flows, "permission": permission, "key_exprs": key_exprs}


def _where(plan: Plan) -> dict[str, list[str]]:
    return {u: [h.name for h in plan.hosts if u in h.runs] for u in plan.users if not u.startswith("router-")}


def acl_config(swarm: str, robots: tuple[int, ...], routers: list[str],
               where: dict[str, list[str]] | None = None) -> dict[str, Any]:
    """Zenoh ``access_control`` for the routers (default deny; a deny rule wins over an allow).

    Ingress (what a client may send): every process subscribes, queries and watches liveliness
    anywhere in the swarm; each publishes, serves and declares its token only on its own keys.
    Egress (what the router delivers to a client): the swarm's samples, declarations, tokens and
    replies, except truth to robots. A process is its usrpwd user *and* the certificate of a host
    it runs on (``where``: user -> host names, the common names of their host.crt); the routers are
    the common names of their router.crt (``routers``), which may do anything: usrpwd authenticates
    only the side that opens a link, a certificate both."""
    p = keys.prefix(swarm)
    everything = keys.everything(swarm)
    rules = [
        _rule("read", ["ingress"], ["declare_subscriber", "query", "declare_liveliness_subscriber",
                                    "liveliness_query"], [everything]),
        _rule("deliver", ["egress"], ["put", "declare_subscriber", "declare_queryable", "reply", "liveliness_token",
                                      "declare_liveliness_subscriber", "liveliness_query"], [everything]),
        _rule("no-truth", ["egress"], ["put"], [keys.all_truth(swarm)], "deny"),
        _rule("routers", ["ingress", "egress"], _ALL_MSGS, ["**"]),
    ]
    subjects = [{"id": "routers", "cert_common_names": list(routers)}]
    policies = [{"id": "routers", "rules": ["routers"], "subjects": ["routers"]}]

    def own(name: str, sysid: int, puts: list[str], serves: list[str]) -> None:
        subject: dict[str, Any] = {"id": name, "usernames": [name]}
        if where is not None:
            if not where.get(name):
                return  # runs on no host: no rights at all
            subject["cert_common_names"] = list(where[name])
        rules.append(_rule(f"{name}-publish", ["ingress"], ["put"], puts))
        rules.append(_rule(f"{name}-token", ["ingress"], ["liveliness_token"], [keys.alive(swarm, sysid)]))
        if serves:
            rules.append(_rule(f"{name}-serve", ["ingress"], ["declare_queryable", "reply"], serves))
            rules.append(_rule(f"{name}-asked", ["egress"], ["query"], serves))
        subjects.append(subject)
        mine = [f"{name}-publish", f"{name}-token"] + ([f"{name}-serve", f"{name}-asked"] if serves else [])
        extra = ["no-truth"] if name.startswith("robot-") else []
        policies.append({"id": name, "rules": ["read", "deliver", *mine, *extra], "subjects": [name]})

    w = keys.WORLD_ID
    own("world", w, [f"{p}/{w}/*", f"{p}/*/{keys.TOPIC_BEARING}", f"{p}/*/{keys.TOPIC_RELOBS}", keys.all_truth(swarm)],
        [keys.scenario(swarm)])
    own("recorder", keys.RECORDER_ID, [f"{p}/{keys.RECORDER_ID}/*"], [])
    own("launcher", keys.LAUNCHER_ID, [f"{p}/{keys.LAUNCHER_ID}/*"], [])
    for r in robots:
        own(f"robot-{r}", r, [keys.topic(swarm, r, t) for t in _ROBOT_TOPICS], [keys.cmd_history(swarm, r)])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# -------------------------------------------------------------------------------------- configs

def _tls(router: bool) -> dict[str, Any]:
    c = "router" if router else "host"
    t: dict[str, Any] = {"root_ca_certificate": "ca.crt", "connect_certificate": f"{c}.crt",
                         "connect_private_key": f"{c}.key", "verify_name_on_connect": True,
                         "enable_mtls": True}  # on the connecting side too, or Zenoh sends no certificate
    if router:
        t.update({"listen_certificate": "router.crt", "listen_private_key": "router.key"})
    return t


def router_config(plan: Plan, host: Host) -> dict[str, Any]:
    """Host ``host``'s router: TLS only (mutual: clients show a certificate of the swarm's CA),
    usrpwd against credentials.txt, the ACL; it connects to the routers of the hosts listed before
    it (one link per pair of hosts: two would make Zenoh refuse and retry the second for ever)."""
    before = plan.hosts[:[h.name for h in plan.hosts].index(host.name)]
    return {
        "mode": "router",
        "listen": {"endpoints": [host.endpoint]},
        "connect": {"endpoints": [h.endpoint for h in before]},
        "transport": {
            "link": {"protocols": ["tls"], "tls": _tls(router=True)},
            "auth": {"usrpwd": {"user": f"router-{host.name}", "password": plan.users[f"router-{host.name}"],
                                "dictionary_file": "credentials.txt"}},
        },
        "access_control": acl_config(plan.swarm, plan.robots, [f"router-{h.name}" for h in plan.hosts],
                                     _where(plan)),
    }


def client_config(plan: Plan, host: Host, user: str) -> dict[str, Any]:
    """A process on ``host`` as a TLS client of that host's router, as ``user``. The project's
    defaults (scouting off, connect retry, ...) are merged under it when a process loads it."""
    return {
        "mode": "client",
        "connect": {"endpoints": [host.endpoint]},
        "transport": {
            "link": {"protocols": ["tls"], "tls": _tls(router=False)},
            "auth": {"usrpwd": {"user": user, "password": plan.users[user]}},
        },
    }


# ----------------------------------------------------------------------------------------- TLS

def _crypto() -> Any:
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SecureError("the 'cryptography' package is missing: pip install -e '.[secure]'") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def make_ca(name: str, days: int) -> tuple[bytes, bytes, Any, Any]:
    """A self-signed CA (ECDSA P-256): (key PEM, certificate PEM, key, certificate)."""
    x509, hashes, serialization, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return _key_pem(key), cert.public_bytes(serialization.Encoding.PEM), key, cert


def _key_pem(key: Any) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def make_host_cert(ca_key: Any, ca_cert: Any, host: Host, days: int, common_name: str | None = None) -> tuple[bytes, bytes]:
    """A key and certificate (PEM) of host ``host``, signed by the CA: common name ``common_name``
    (default the host's name; ``router-<name>`` for its router), subject alternative names = its
    address (IP or DNS) and its name; server and client use."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    try:
        alt: list[Any] = [x509.IPAddress(ipaddress.ip_address(host.address))]
    except ValueError:
        alt = [x509.DNSName(host.address)]
    if host.name != host.address:
        alt.append(x509.DNSName(host.name))
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name or host.name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return _key_pem(key), cert.public_bytes(serialization.Encoding.PEM)


# --------------------------------------------------------------------------------------- write

def _write(path: Path, data: bytes | str, secret: bool) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)


def _json5(tree: dict[str, Any], what: str) -> str:
    return f"// {what}\n// written by python -m deploy.secure init; docs/security.md\n" + json.dumps(tree, indent=2) + "\n"


def write(plan: Plan, out: Path) -> dict[str, Any]:
    """Write every file of ``plan`` under ``out`` (which must not exist or be empty); returns the
    manifest (also written as ``out/manifest.json``)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SecureError(f"{out} exists and is not an empty folder: keys are never overwritten (pick a new --out)")
    if not out.parent.is_dir():
        raise SecureError(f"folder not found: {out.parent}")
    ca_key_pem, ca_pem, ca_key, ca_cert = make_ca(f"{plan.swarm} swarm CA", plan.days)
    out.mkdir(exist_ok=True)
    (out / "ca").mkdir()
    (out / "hosts").mkdir()
    signing = generate_key()
    save_key(out / "swarm.key", signing)
    _write(out / "ca" / "ca.key", ca_key_pem, True)
    _write(out / "ca" / "ca.crt", ca_pem, False)
    _write(out / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in plan.users.items()), True)
    _write(out / "acl.json5", _json5(router_config(plan, plan.hosts[0])["access_control"],
                                     "Zenoh access_control of every router"), False)
    manifest: dict[str, Any] = {"swarm": plan.swarm, "robots": list(plan.robots), "hosts": {}}
    for h in plan.hosts:
        d = out / "hosts" / h.name
        d.mkdir()
        _write(d / "ca.crt", ca_pem, False)
        for stem, cn in (("host", h.name), ("router", f"router-{h.name}")):
            key_pem, cert_pem = make_host_cert(ca_key, ca_cert, h, plan.days, cn)
            _write(d / f"{stem}.crt", cert_pem, False)
            _write(d / f"{stem}.key", key_pem, True)
        save_key(d / "swarm.key", signing)
        # its router checks its own processes and the other routers, nobody else
        mine = [*h.runs, *(f"router-{o.name}" for o in plan.hosts)]
        _write(d / "credentials.txt", "".join(f"{u}:{plan.users[u]}\n" for u in mine), True)
        _write(d / "router.json5", _json5(router_config(plan, h), f"router of host {h.name}"), True)
        for user in h.runs:
            _write(d / f"{user}.json5", _json5(client_config(plan, h, user), f"{user} on host {h.name}"), True)
        manifest["hosts"][h.name] = {"address": h.address, "endpoint": h.endpoint, "runs": list(h.runs),
                                     "router": f"hosts/{h.name}/router.json5",
                                     "clients": {u: f"hosts/{h.name}/{u}.json5" for u in h.runs}}
    _write(out / "manifest.json", json.dumps(manifest, indent=1) + "\n", False)
    return manifest


# ----------------------------------------------------------------------------------------- CLI

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.secure", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("init", help="write the signing key, CA, host certificates, credentials, ACL and configs",
                       description="Write the signing key, a TLS CA, per-host certificates, usrpwd credentials, "
                                   "the ACL and each host's Zenoh configs into a new folder (docs/security.md).")
    i.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder to write into")
    g = i.add_mutually_exclusive_group()
    g.add_argument("--hosts", metavar="LIST",
                   help="hosts as NAME[=ADDRESS[:PORT]],... (address default 127.0.0.1, port 7447, then 7448 ... "
                        "for hosts sharing an address); each host gets configs for every process (default: one host "
                        "'local')")
    g.add_argument("--inventory", metavar="FILE",
                   help="a TOML inventory: [[hosts]] with name, address, optional port and runs (e.g. "
                        "[\"world\", \"recorder\", \"robots:1-2\"]; a host gets configs only for what it runs); "
                        "deploy/inventory.example.toml")
    i.add_argument("--scenario", default=None, metavar="NAME|FILE",
                   help="the swarm name and robot ids come from it (default: the inventory's, else paper_2lm)")
    i.add_argument("--robots", metavar="IDS", help="robot ids instead of the scenario's, e.g. 1-4 or 1,2,5")
    i.add_argument("--swarm", metavar="NAME", help="swarm name instead of the scenario's")
    i.add_argument("--days", type=int, default=365, help="certificates' validity in days (default 365)")
    return p


def init(args: argparse.Namespace) -> tuple[Plan, dict[str, Any]]:
    from protocol.scenario import ScenarioError, load

    top: dict[str, Any] = {}
    if args.inventory:
        top, hosts = load_inventory(args.inventory)
    else:
        hosts = parse_hosts(args.hosts) if args.hosts else [Host("local", "127.0.0.1")]
    scenario = args.scenario or top.get("scenario") or "paper_2lm"
    try:
        sc = load(scenario)
    except ScenarioError as e:
        raise SecureError(str(e)) from None
    robots = parse_robots(args.robots) if args.robots else tuple(sorted(r.id for r in sc.robots))
    swarm = args.swarm or top.get("swarm") or sc.bus.swarm
    try:
        plan = make_plan(swarm, robots, hosts, args.days)
    except ValueError as e:
        raise SecureError(str(e)) from None
    return plan, write(plan, Path(args.out))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from protocol.cli import die

    try:
        plan, manifest = init(args)
    except SecureError as e:
        die(str(e))
    except OSError as e:
        die(f"cannot write {args.out}: {e}")
    print(f"wrote {args.out}: swarm {plan.swarm!r}, robots {list(plan.robots)}, "
          f"{len(plan.hosts)} host(s), {len(plan.users)} users")
    for name, h in manifest["hosts"].items():
        print(f"  {name}: router {h['endpoint']}  runs {', '.join(h['runs'])}  -> copy {args.out}/hosts/{name}/")
    print(f"  keep {args.out}/ca/ca.key off the hosts; docs/security.md says which process uses which file")
    return 0


if __name__ == "__main__":
    sys.exit(main())
