"""Run one inventory on several network-namespace hosts: ``deploy.launch --inventory --host`` in each."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from _netns import NetHosts, wait_all

ROOT = Path(__file__).resolve().parents[2]


def inventory_text(net: NetHosts, runs: dict[str, list[str]], *, mode: str = "client",
                   routers: dict[str, bool] | None = None, extra: str = "", key_file: str = "swarm.key") -> str:
    """An inventory for ``net``'s hosts: ``runs`` per host, Zenoh ``mode``, which hosts run a router."""
    lines = [f'zenoh_mode = "{mode}"', f'key_file = "{key_file}"', extra]
    for name in net.names:
        lines += ["[[hosts]]", f'name = "{name}"', f'address = "{net.address[name]}"',
                  f"runs = {runs.get(name, [])!r}".replace("'", '"')]
        if routers is not None and not routers.get(name, True):
            lines.append("router = false")
    return "\n".join(lines) + "\n"


def write_inventory(tmp: Path, text: str) -> Path:
    from protocol.signing import generate_key, save_key

    if not (tmp / "swarm.key").exists():
        save_key(tmp / "swarm.key", generate_key())
    inv = tmp / "hosts.toml"
    inv.write_text(text)
    return inv


def start_host(net: NetHosts, host: str, inv: Path, tmp: Path, *extra: str) -> subprocess.Popen:
    argv = ["nice", "-n", "19", sys.executable, "-m", "deploy.launch", "--inventory", str(inv), "--host", host,
            "--out", str(tmp / host), "--quiet", *extra]
    return net.popen(host, argv, tmp / f"launch-{host}.log", cwd=ROOT)


def run_hosts(net: NetHosts, inv: Path, tmp: Path, order: list[str] | None = None, gap_s: float = 0.0,
              timeout_s: float = 240.0) -> dict[str, int | None]:
    """Start every host's launcher (in ``order``, ``gap_s`` apart) and wait for them all."""
    procs = {}
    for h in order or net.names:
        procs[h] = start_host(net, h, inv, tmp)
        time.sleep(gap_s)
    return wait_all(procs, timeout_s)


def logs(tmp: Path, host: str) -> str:
    out = [(tmp / f"launch-{host}.log").read_text(errors="replace")]
    for f in sorted((tmp / host / "logs").glob("*.log")) if (tmp / host / "logs").is_dir() else []:
        out.append(f"--- {f.name}\n" + f.read_text(errors="replace")[-3000:])
    return "\n".join(out)[-12000:]
