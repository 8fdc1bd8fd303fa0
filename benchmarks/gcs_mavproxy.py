"""MAVProxy, headless, as the swarm's ground station: it detects the four vehicles, holds robot 3
and resumes it, and reports its link statistics.

    pip install -e ".[gcs]"                                   # MAVProxy (optional extra)
    python benchmarks/gcs_mavproxy.py [--port 14550] [--out DIR]

Starts ``python -m deploy.launch --clock realtime --gcs udpout:127.0.0.1:PORT`` and
``mavproxy.py --master=udpin:127.0.0.1:PORT`` (no console, no map; its commands come on stdin: no
terminal needed), waits for ``Detected vehicle 4:1``, sends ``vehicle 3``, ``mode HOLD``, then
``mode FOLLOW``, ``vehicle 1``, ``link``, stops both with SIGINT, and prints MAVProxy's output with the time of each
line. Exit 0 if MAVProxy detected vehicles 1-4 and no other, both mode changes were ACCEPTED and
the link lost nothing. docs/gcs.md has a run's output.
"""

from __future__ import annotations

import argparse
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=14550, help="UDP port MAVProxy listens on (default 14550)")
    p.add_argument("--out", metavar="DIR", help="the run's output directory (default: a temporary one)")
    p.add_argument("--duration", type=float, default=25.0, help="simulated (= wall) seconds of the run (default 25)")
    args = p.parse_args()
    mavproxy = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
    if not Path(mavproxy).exists():
        print("error: mavproxy.py not found: pip install -e '.[gcs]'", file=sys.stderr)
        return 2
    tmp = tempfile.mkdtemp(prefix="gcs-mavproxy-")
    out = Path(args.out or tmp)
    launch = subprocess.Popen([sys.executable, "-m", "deploy.launch", "--out", str(out / "run"), "--quiet",
                               "--clock", "realtime", "--duration", str(args.duration), "--no-report",
                               "--gcs", f"udpout:127.0.0.1:{args.port}"], cwd=ROOT, stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=open(Path(tmp) / "launch.log", "w"))
    mp = subprocess.Popen([mavproxy, f"--master=udpin:127.0.0.1:{args.port}", f"--state-basedir={tmp}"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          bufsize=1, cwd=tmp)
    lines: list[str] = []
    t0 = time.monotonic()

    def reader() -> None:
        assert mp.stdout is not None
        for line in mp.stdout:
            lines.append(line.rstrip())
            print(f"{time.monotonic() - t0:6.2f}  {line.rstrip()[:160]}", flush=True)

    threading.Thread(target=reader, daemon=True).start()

    def wait_for(text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in x for x in lines):
                return True
            time.sleep(0.05)
        return False

    def say(cmd: str, pause_s: float) -> None:
        print(f"{time.monotonic() - t0:6.2f}  >>> {cmd}", flush=True)
        assert mp.stdin is not None
        mp.stdin.write(cmd + "\n")
        mp.stdin.flush()
        time.sleep(pause_s)

    try:
        found = wait_for("Detected vehicle 4:1", 60.0)
        if found:
            time.sleep(2.0)
            say("vehicle 3", 0.5)
            say("mode HOLD", 3.0)
            say("mode FOLLOW", 2.0)
            say("vehicle 1", 1.0)
            say("link", 1.0)
    finally:
        for proc in (mp, launch):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (mp, launch):
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if not args.out:
            shutil.rmtree(tmp, ignore_errors=True)
    vehicles = sorted({int(m.group(1)) for x in lines for m in [re.search(r"Detected vehicle (\d+):", x)] if m})
    acks = [x for x in lines if "COMMAND_ACK: DO_SET_MODE" in x]
    link = [x for x in lines if re.search(r"link \d+ OK", x)]
    lost = [int(m.group(1)) for x in link for m in [re.search(r" (\d+) lost", x)] if m]
    ok = vehicles == [1, 2, 3, 4] and len(acks) == 2 and all("ACCEPTED" in a for a in acks) and lost == [0]
    print(f"\nvehicles detected: {vehicles}; mode ACKs: {[a.split(': ')[-1] for a in acks]}; link: "
          f"{link[0].strip() if link else 'no statistics'}; {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
