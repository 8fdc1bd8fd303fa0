"""The launcher's processes: :class:`Child` (one OS process, its log, what the fault plan did to it)
and the checks made before a run starts (output paths, the router's port)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Child", "check_output_dir", "wait_port"]


def _fifo(prio: int) -> None:
    """SCHED_FIFO at ``prio`` in the child before it runs (its threads, Zenoh's among them, inherit
    it); the launcher checked the privilege beforehand (deploy.priorities.fifo_priorities)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError):
        pass


def _nice(incr: int) -> None:
    """os.nice in the child before it runs; a raise the launcher could not do (no privilege) is
    skipped, the launcher decided that beforehand (deploy.priorities) and said so."""
    try:
        os.nice(incr)
    except OSError:
        pass


RUNNING: list = [None]
"""The launcher (or host runner) this process runs, whose kill_all a second Ctrl-C calls."""


def install_interrupts() -> None:
    """Ctrl-C and SIGTERM raise KeyboardInterrupt the first time (the launcher's clean stop);
    from then on another one kills every child at once (:func:`arm_second_interrupt`)."""
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, _interrupt)


def _interrupt(signum, frame) -> None:
    """The first Ctrl-C (or SIGTERM): from now on another one kills at once, wherever it lands
    (the clean stop, or the unwinding before it)."""
    arm_second_interrupt()
    raise KeyboardInterrupt


def arm_second_interrupt() -> None:
    signal.signal(signal.SIGINT, _second_interrupt)
    signal.signal(signal.SIGTERM, _second_interrupt)


def _second_interrupt(signum, frame) -> None:
    """Ctrl-C while the first one's clean stop runs: kill every child, one line, exit 130."""
    launcher = RUNNING[0]
    if launcher is not None:
        launcher.kill_all()
    os.write(2, b"interrupted again: killed every process (the log may be cut: python -m deploy.record --recover)\n")
    os._exit(130)


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    essential: bool = True
    nice: int = 0
    fifo: int = 0  # SCHED_FIFO priority (0: the normal class), --sched-fifo
    returncode: int | None = None
    # The fault plan ended (or will end) this process: its exit is not a failure of the run.
    planned_exit: bool = False
    expect_rc: int | None = None  # a clone must be refused: exit 5
    faulted: bool = False  # stopped or misconfigured by the plan: not waited for at the end
    sysid: int = 0  # its system id (robots, world, recorder), for its liveliness token
    _fh: object = field(default=None, repr=False)

    def start(self, cwd: Path, argv: list[str] | None = None) -> None:
        """Start (or start again: the log is appended to, after a marker line) with ``argv``
        (default: its own)."""
        again = self.proc is not None
        self._fh = open(self.log_path, "ab" if again else "wb")
        if again:
            self._fh.write(f"---- started again by the fault plan: {' '.join(argv or self.argv)}\n".encode())
            self._fh.flush()
        self.returncode = None
        incr, fifo = self.nice, self.fifo

        def pre() -> None:
            if incr:
                _nice(incr)
            if fifo:
                _fifo(fifo)
        self.proc = subprocess.Popen(argv or self.argv, stdout=self._fh, stderr=subprocess.STDOUT, cwd=cwd,
                                     stdin=subprocess.DEVNULL, preexec_fn=pre if (incr or fifo) else None)

    def poll(self) -> int | None:
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is not None and self.returncode is None:
            self.returncode = rc
            self._fh.close()
        return rc

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        if self.proc is None:
            return None
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        return self.poll()

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    " + line for line in lines[-n:])


def wait_port(endpoint: str, timeout_s: float) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def check_output_dir(out: Path) -> str | None:
    """None if ``out`` (and its logs/ folder) can be created and written, else a one-line reason.
    Every output of the run (bus.mcap, world_summary.json, metrics.json, logs/, the key) is in it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "logs").mkdir(exist_ok=True)
    except OSError as e:
        return f"cannot create output directory {out}: {e.strerror or e}"
    for d in (out, out / "logs"):
        probe = d / f".write-test-{os.getpid()}"
        try:
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            return f"output directory {d} is not writable: {e.strerror or e}"
    for name in ("bus.mcap", "world_summary.json", "metrics.json", "scenario.json", "scenario.toml",
                 "faults_executed.json"):
        f = out / name
        if f.exists() and (f.is_dir() or not os.access(f, os.W_OK)):
            return f"cannot write {f}: {'a directory' if f.is_dir() else 'not writable'}"
    return None
