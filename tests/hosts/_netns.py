"""Several "hosts" on one machine: Linux network namespaces joined by veth pairs to a bridge.

    with NetHosts(["A", "B", "C"]) as net:        # 10.99.0.1, .2, .3 /24
        p = net.popen("B", [sys.executable, "-m", "deploy.launch", ...], log=path)
        net.cut("C")                              # take C's link down (a partition)
        net.heal("C")

Each host is a namespace with its loopback up and one veth (``eth0`` inside) whose other end sits
on a bridge in a namespace of its own (the "switch"), so nothing is added to the machine's own
network and two runs at once never see each other (every name carries a random token; the
addresses repeat, but each set lives in its own switch). A partition takes the switch's end of a
host's veth down: the host keeps its address, its packets go nowhere, as with a pulled cable.
Everything is deleted on exit, also after a failure; processes started with :meth:`popen` are
killed first (their process group). ``NetHosts.unavailable()`` says why this cannot run here
(not root, no ``ip``, no netns support), for ``pytest.skip``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

SUBNET = "10.99.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


class NetHosts:
    def __init__(self, names: Sequence[str], subnet: str = SUBNET, sysctls: dict[str, str] | None = None) -> None:
        self.token = secrets.token_hex(3)  # names stay under Linux's 15 characters
        self.names = list(names)
        self.ns = {n: f"bf{self.token}{n}" for n in self.names}
        self.switch = f"bf{self.token}sw"
        self.address = {n: f"{subnet}.{i + 1}" for i, n in enumerate(self.names)}
        self._procs: list[subprocess.Popen] = []
        self._logs: list = []
        self.sysctls = dict(sysctls or {})
        """Set in every host's namespace (e.g. ``net.ipv4.tcp_retries2``: per namespace)."""

    # ---- availability ---------------------------------------------------------------------------
    @staticmethod
    def unavailable() -> str | None:
        """None if namespaces can be made here, else the reason (for ``pytest.skip``)."""
        if os.geteuid() != 0:
            return "network namespaces need root (ip netns add)"
        if shutil.which("ip") is None:
            return "iproute2 (the ip command) is not installed"
        probe = f"bfprobe{secrets.token_hex(2)}"
        r = _ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"ip netns add fails here: {r.stderr.strip()}"
        _ip("netns", "del", probe, check=False)
        return None

    # ---- build and tear down --------------------------------------------------------------------
    def __enter__(self) -> "NetHosts":
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _veth(self, n: str) -> tuple[str, str]:
        return f"v{self.token}{n}", f"v{self.token}{n}s"  # host end (renamed eth0 inside), switch end

    def _build(self) -> None:
        sw = self.switch
        _ip("netns", "add", sw)
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for n in self.names:
            ns = self.ns[n]
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            a, b = self._veth(n)
            _ip("link", "add", a, "netns", ns, "type", "veth", "peer", "name", b, "netns", sw)
            _ip("-n", ns, "link", "set", a, "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{self.address[n]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", sw, "link", "set", b, "master", "br0")
            _ip("-n", sw, "link", "set", b, "up")
            for k, v in self.sysctls.items():
                subprocess.run(["ip", "netns", "exec", ns, "sysctl", "-q", "-w", f"{k}={v}"], check=True,
                               capture_output=True, timeout=10)

    def close(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        for p in self._procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        for f in self._logs:
            f.close()
        self._logs.clear()
        for ns in [*self.ns.values(), self.switch]:
            _ip("netns", "del", ns, check=False)  # deletes the veths inside too

    # ---- run things -----------------------------------------------------------------------------
    def cmd(self, host: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def popen(self, host: str, argv: Sequence[str], log: Path, cwd: Path | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``argv`` inside ``host`` (its own process group, output to ``log``); killed on close."""
        f = open(log, "wb")
        self._logs.append(f)
        p = subprocess.Popen(self.cmd(host, argv), stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             cwd=cwd, env=env, start_new_session=True)
        self._procs.append(p)
        return p

    def run(self, host: str, argv: Sequence[str], timeout: float = 30.0) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(host, argv), capture_output=True, text=True, timeout=timeout)

    # ---- faults ---------------------------------------------------------------------------------
    def cut(self, host: str) -> None:
        """Partition ``host`` off: its link's switch end goes down."""
        _ip("-n", self.switch, "link", "set", self._veth(host)[1], "down")

    def heal(self, host: str) -> None:
        _ip("-n", self.switch, "link", "set", self._veth(host)[1], "up")

    def reachable(self, src: str, dst: str, port: int = 9) -> bool:
        """Whether ``src`` reaches ``dst``'s address (a TCP connect: refused counts as reached)."""
        code = ("import socket,sys\ns=socket.socket();s.settimeout(1)\n"
                f"try: s.connect(({self.address[dst]!r},{port}))\n"
                "except ConnectionRefusedError: pass\nexcept OSError: sys.exit(1)")
        return self.run(src, [sys.executable, "-c", code], timeout=10).returncode == 0


def wait_all(procs: dict[str, subprocess.Popen], timeout_s: float) -> dict[str, int | None]:
    """Each process's exit code (None: still running at the deadline)."""
    deadline = time.monotonic() + timeout_s
    out: dict[str, int | None] = {}
    for name, p in procs.items():
        try:
            out[name] = p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            out[name] = None
    return out
