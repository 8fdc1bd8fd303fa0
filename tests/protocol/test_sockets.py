"""protocol/transport/sockets.py: Zenoh's 10 s TCP linger, switched off in the router's process."""

from __future__ import annotations

import os
import socket
import struct
import sys
import time

import pytest

from protocol.transport.sockets import Unlinger, unlinger_tcp_sockets

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/fd")


def _linger(s: socket.socket) -> tuple[int, int]:
    return struct.unpack("ii", s.getsockopt(socket.SOL_SOCKET, socket.SO_LINGER, 8))


def _lingering_tcp() -> list[tuple[int, int]]:
    """(fd, linger seconds) of this process's TCP sockets with SO_LINGER on."""
    out = []
    for name in os.listdir("/proc/self/fd"):
        try:
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                continue
            s = socket.socket(fileno=os.dup(int(name)))
        except OSError:
            continue
        with s:
            if s.type == socket.SOCK_STREAM and s.family == socket.AF_INET:
                on, secs = _linger(s)
                if on:
                    out.append((int(name), secs))
    return out


def test_it_switches_off_a_linger_and_leaves_the_socket_open() -> None:
    srv = socket.create_server(("127.0.0.1", 0))
    cli = socket.create_connection(srv.getsockname())
    acc, _ = srv.accept()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        cli.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 10))
        assert unlinger_tcp_sockets() >= 1
        assert _linger(cli)[0] == 0  # off (Linux keeps the seconds)
        assert unlinger_tcp_sockets() == 0  # nothing left to switch
        cli.sendall(b"still open")
        assert acc.recv(16) == b"still open"
    finally:
        for s in (cli, acc, srv, udp):
            s.close()


def test_zenoh_lingers_its_tcp_links_and_the_unlinger_switches_them_off() -> None:
    from protocol.transport.zenoh_transport import free_tcp_endpoint, make_config, open_session

    ep = free_tcp_endpoint()
    router = open_session(make_config(mode="router", listen=[ep]))
    client = open_session(make_config(mode="client", connect=[ep]))
    u = Unlinger(period_s=0.05)
    try:
        lingering = _lingering_tcp()
        # the premise (zenoh-link-tcp, TCP_LINGER_TIMEOUT): both ends of the client's link linger 10 s
        assert len(lingering) >= 2 and all(secs == 10 for _, secs in lingering), lingering
        u.start()
        t_end = time.monotonic() + 5.0
        while _lingering_tcp() and time.monotonic() < t_end:
            time.sleep(0.05)
        assert _lingering_tcp() == []
        assert u.switched >= 2
        # the link still works
        got = []
        sub = router.declare_subscriber("t/x", lambda s: got.append(s.payload.to_bytes()))
        t_end = time.monotonic() + 5.0
        while not got and time.monotonic() < t_end:
            client.put("t/x", b"hi")
            time.sleep(0.05)
        assert got and got[0] == b"hi"
        sub.undeclare()
    finally:
        u.stop()
        client.close()
        router.close()
