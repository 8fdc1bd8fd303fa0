"""Why a Zenoh session did not open, in one line.

Zenoh reports every failed connect the same way ("Unable to connect to any of [...]. Timeout!"),
whether nothing listens, TLS is on one side only, a certificate is not trusted or the router refused
the credentials. :func:`explain_open_failure` probes the config's first connect endpoint itself
(a TCP connect, then TLS handshakes with the config's CA and certificate, all with short timeouts)
and names the likely cause. What it cannot see (the router's own checks after a good TLS
handshake) it names as the remaining cause: the usrpwd credentials.
"""

from __future__ import annotations

import json
import re
import socket
import ssl
from typing import Any

__all__ = ["explain_open_failure", "parse_endpoint"]

_PROBE_S = 1.0


def parse_endpoint(endpoint: str) -> tuple[str, str, int] | None:
    """``tls/host:port#...`` -> (protocol, host, port); None for anything else (unix sockets, ...)."""
    m = re.fullmatch(r"(tcp|tls)/(\[[^\]]+\]|[^:/\[\]]+):(\d+)(?:[#?].*)?", endpoint.strip())
    if not m:
        return None
    return m[1], m[2].strip("[]"), int(m[3])


def _get(cfg: Any, key: str) -> Any:
    try:
        return json.loads(cfg.get_json(key))
    except Exception:
        return None


def _endpoints(cfg: Any) -> list[str]:
    eps = _get(cfg, "connect/endpoints")
    if isinstance(eps, dict):  # Zenoh's per-mode form
        eps = eps.get(_get(cfg, "mode") or "peer", [])
    return [e for e in eps or [] if isinstance(e, str)]


def _short(error: BaseException | str) -> str:
    """Zenoh's message without its source location, on one line."""
    text = re.sub(r"\s+at /\S+:\d+\.?", "", str(error))
    return " ".join(text.split())


def _handshake(host: str, port: int, ctx: ssl.SSLContext, server_name: str | None) -> None:
    """A TLS handshake, then a short read so that a refusal the server sends after it (TLS 1.3:
    a rejected client certificate) surfaces here. Raises ssl.SSLError / OSError."""
    with socket.create_connection((host, port), timeout=_PROBE_S) as raw:
        with ctx.wrap_socket(raw, server_hostname=server_name) as s:
            s.settimeout(0.3)
            try:
                s.recv(1)
            except (socket.timeout, TimeoutError):
                pass  # nothing to read: the server kept the link, as a Zenoh listener does


def _tls_cause(host: str, port: int, ep: str, cfg: Any) -> str | None:
    tls = _get(cfg, "transport/link/tls") or {}
    ca = tls.get("root_ca_certificate")
    # 1. does the other side speak TLS at all?
    anything = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    anything.check_hostname = False
    anything.verify_mode = ssl.CERT_NONE
    try:
        with socket.create_connection((host, port), timeout=_PROBE_S) as raw:
            with anything.wrap_socket(raw, server_hostname=None):
                pass
    except (ssl.SSLError, ConnectionError, socket.timeout, TimeoutError):
        return f"TLS on this side only: {ep} does not speak TLS (a plain tcp/ listener? use tcp/, or give it a tls/ listener)"
    # 2. is its certificate one this side trusts, for this name?
    trusted = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    trusted.check_hostname = bool(tls.get("verify_name_on_connect", True))
    try:
        if ca:
            trusted.load_verify_locations(cafile=ca)
        else:
            trusted.load_default_certs()
    except (OSError, ssl.SSLError) as e:
        return f"cannot read root_ca_certificate {ca}: {e}"
    mtls = bool(tls.get("enable_mtls")) and tls.get("connect_certificate") and tls.get("connect_private_key")
    if mtls:
        try:
            trusted.load_cert_chain(tls["connect_certificate"], tls["connect_private_key"])
        except (OSError, ssl.SSLError) as e:
            return f"cannot read connect_certificate/connect_private_key ({tls['connect_certificate']}): {e}"
    try:
        _handshake(host, port, trusted, host)
    except ssl.SSLCertVerificationError as e:
        what = e.verify_message or str(e)
        if "hostname" in what.lower() or "ip address mismatch" in what.lower():
            return f"the certificate of {ep} does not name {host!r} ({what}): connect by the name or address it was made for"
        src = f"root_ca_certificate {ca}" if ca else "the system's CAs (no root_ca_certificate set)"
        return f"untrusted certificate: {ep}'s certificate is not signed by {src} ({what})"
    except ssl.SSLError as e:
        why = (e.reason or str(e)).lower()
        if "certificate" in why or "unknown ca" in why or "alert" in why:
            if mtls:
                return (f"{ep} refuses this side's certificate ({e.reason}): connect_certificate is not signed by "
                        f"the CA it trusts")
            return (f"{ep} wants a client certificate (mutual TLS; {e.reason}): set enable_mtls, "
                    f"connect_certificate and connect_private_key")
        return f"TLS handshake with {ep} failed: {e.reason or e}"
    except OSError:
        pass  # closed after the handshake: fall through to the session level
    return None


def _plain_speaks_tls(host: str, port: int) -> bool:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    try:
        with socket.create_connection((host, port), timeout=_PROBE_S) as raw:
            with ctx.wrap_socket(raw, server_hostname=None):
                return True
    except (OSError, ssl.SSLError):
        return False


def explain_open_failure(cfg: Any, error: BaseException | str) -> str:
    """One line: the endpoint and the likely cause of ``error`` (what ``zenoh.open(cfg)`` raised)."""
    message = _short(error)
    eps = _endpoints(cfg)
    if "Unable to connect" not in message or not eps:
        return message  # not a failed connect (a bad listen endpoint, ...): Zenoh's own words
    ep = eps[0]
    parsed = parse_endpoint(ep)
    if parsed is None:
        return f"{ep}: {message}"
    proto, host, port = parsed
    try:
        socket.create_connection((host, port), timeout=_PROBE_S).close()
    except OSError as e:
        return f"{ep}: nothing answers there ({e.strerror or e}): is its router running and reachable?"
    user = (_get(cfg, "transport/auth/usrpwd") or {}).get("user")
    if proto == "tls":
        cause = _tls_cause(host, port, ep, cfg)
        if cause:
            return cause
        tls_ok = "TLS is fine, "
    else:
        if _plain_speaks_tls(host, port):
            return f"TLS on the other side only: {ep} speaks TLS: connect with tls/ and the swarm's CA"
        tls_ok = ""
    if user:
        return (f"{ep}: {tls_ok}the router refused the session: wrong credentials for user {user!r}? "
                f"(or a router that cannot read its dictionary_file)")
    return f"{ep}: {tls_ok}the router refused the session: it wants usrpwd credentials (user, password) and none are set"
