"""Pure: which robots the world admits, waits for and moves, and why (no I/O, no clock).

The world's failsafes, as rules over the events its shell sees:

* admission: a robot takes part once its liveliness token is up AND a correctly signed frame from
  it has been verified (a token alone is unsigned: a process with a wrong key or none must not
  stall a lockstep swarm); its token vanishing ends that (it is stopped at once);
* lockstep: a robot that misses ``lost_after_misses`` command deadlines in a row is declared lost:
  stopped (v = w = 0) and no longer waited for, so the others go on at full speed;
* realtime: a robot whose newest command is more than ``command_timeout_steps`` old is stopped
  (a hung controller must not drive on its last command);
* either way a command for a recent step (the current one or the one before) takes it back.

Every transition is returned as an :class:`Event` for the shell to log and count.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Event", "Watchdog"]


@dataclass(frozen=True, slots=True)
class Event:
    """What changed for robot ``sysid`` at step ``step``: admitted, gone, lost, stopped or back."""

    kind: str
    sysid: int
    step: int
    detail: str = ""


@dataclass
class Watchdog:
    robot_ids: tuple[int, ...]
    lost_after_misses: int
    command_timeout_steps: int
    tokens: set[int] = field(default_factory=set)
    verified: set[int] = field(default_factory=set)
    admitted: set[int] = field(default_factory=set)  # token + a verified frame (robots and others)
    lost: dict[int, str] = field(default_factory=dict)  # robot -> why it is stopped and not waited for
    misses: dict[int, int] = field(default_factory=dict)  # lockstep deadlines missed in a row

    def __post_init__(self) -> None:
        if self.lost_after_misses < 1 or self.command_timeout_steps < 1:
            raise ValueError("lost_after_misses and command_timeout_steps must be >= 1")
        self.misses = {r: 0 for r in self.robot_ids}

    # ---- presence ------------------------------------------------------------------------------
    def token(self, sysid: int, alive: bool, step: int) -> list[Event]:
        if alive:
            self.tokens.add(sysid)
            return self._admit(sysid, step)
        self.tokens.discard(sysid)
        self.verified.discard(sysid)  # a new process with this id must prove itself again
        self.lost.pop(sysid, None)
        self.misses[sysid] = 0
        if sysid in self.admitted:
            self.admitted.discard(sysid)
            return [Event("gone", sysid, step, "its liveliness token vanished")]
        return []

    def verify(self, sysid: int, step: int) -> list[Event]:
        """A correctly signed frame from ``sysid`` arrived."""
        if sysid in self.verified:
            return []
        self.verified.add(sysid)
        return self._admit(sysid, step)

    def _admit(self, sysid: int, step: int) -> list[Event]:
        if sysid in self.tokens and sysid in self.verified and sysid not in self.admitted:
            self.admitted.add(sysid)
            return [Event("admitted", sysid, step)]
        return []

    def unverified(self) -> set[int]:
        """Processes whose token is up but none of whose frames has verified yet."""
        return self.tokens - self.verified

    # ---- commands ------------------------------------------------------------------------------
    def moving(self, rid: int) -> bool:
        """True if the world applies ``rid``'s commands (admitted and not lost)."""
        return rid in self.admitted and rid not in self.lost

    def awaited(self, rid: int) -> bool:
        """True if a lockstep world waits for ``rid``'s command."""
        return self.moving(rid)

    def command(self, rid: int, cmd_step: int, step: int) -> list[Event]:
        """A valid command of ``cmd_step`` from ``rid`` arrived while the world is at ``step``."""
        self.misses[rid] = 0
        out = self.verify(rid, step)
        if rid in self.lost and cmd_step >= step - 1:
            why = self.lost.pop(rid)
            out.append(Event("back", rid, step, f"a command for step {cmd_step} (it was {why})"))
        return out

    def deadline_missed(self, rids: list[int], step: int) -> list[Event]:
        """Lockstep: ``rids`` sent no command for ``step`` in time."""
        out = []
        for r in rids:
            self.misses[r] += 1
            if self.misses[r] >= self.lost_after_misses and r not in self.lost:
                why = f"{self.misses[r]} command deadlines missed in a row"
                self.lost[r] = why
                out.append(Event("lost", r, step, why))
        return out

    def check_age(self, newest: dict[int, int], step: int) -> list[Event]:
        """Realtime: stop every moving robot whose newest command step is too old at ``step``."""
        out = []
        for r in self.robot_ids:
            age = step - newest.get(r, -1)
            if self.moving(r) and age > self.command_timeout_steps:
                why = f"no command for {age} steps (newest: step {newest.get(r, -1)})"
                self.lost[r] = why
                out.append(Event("stopped", r, step, why))
        return out
