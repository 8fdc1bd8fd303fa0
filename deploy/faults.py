"""The fault matrix: every fault target x every fault action, each as one launcher run, judged
against what docs/faults.md promises.

    python -m deploy.faults --matrix [--clock lockstep|realtime|both] [--rows PATTERN]
                            [--duration S] [--at S] --out DIR

Each row is one fault plan (written to DIR/<clock>/<row>/plan.toml) run as
``python -m deploy.launch --faults PLAN --out DIR/<clock>/<row>`` on paper_2lm (a leader and
three followers in a chain 1 <- 2 <- 3 <- 4), with the fault at ``--at`` seconds. Targets: the
leader, a middle follower (robot:3), the last follower (robot:4), the world, the recorder and the
router, with every action protocol/scenario.py allows for them; link faults (drop, delay,
duplicate, reorder, corrupt on the frames a target sends, and a 3 s partition of robots {3, 4})
are run only when the processes apply them (``with_link_faults`` in agents/ or world/), else
listed as pending; the leader's and robot 3's kill again with ``orphan_policy = "heal"``; and a
fault-free reference run, whose lockstep speed the dead-robot rows are compared with.

Every row is judged (``judge``) on: the launcher's exit code; the smallest true distance
between two robots >= rho_min; each affected robot safe within its failsafe timeout plus one
step; every judged follower back within recover_tol_m within recover_s of the fault's end; a
WARNING naming the fault in the log that should have it; and per kind: a hang detected within
command_timeout_s (realtime) or lost_after_misses steps (lockstep), a wrong key named within 1 s,
a restarted follower never faster than before the fault, a lockstep run with a dead robot at
>= 80 % of the reference's speed. A row that cannot meet one has its reason in ``REASONS`` (shown
in the table's note column; the figures are measured in docs/faults.md).

Writes DIR/faults.json (every row: per-fault metrics, checks, verdict, exit code, wall time,
speed against the reference), DIR/faults.md (the table) and each row's figure
DIR/<clock>/<row>/faults.png. Exit 0 if every row that ran met its requirements or has a
reason, 1 otherwise, 130 on Ctrl-C (the row being run is stopped; what finished is written).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.faultjudge import REASONS, WHY, Req, _f, judge, row_ok

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["Row", "rows", "run_row", "judge", "main", "REASONS", "links_wired"]

TARGETS = {"leader": "leader", "robot3": "robot:3", "robot4": "robot:4", "world": "world",
           "recorder": "recorder", "router": "router"}
LINK_ACTIONS = ("drop", "delay", "duplicate", "reorder", "corrupt")
LINK_SENDERS = {"leader": 1, "robot3": 3, "robot4": 4, "world": 250}
HANG_S = 3.0  # stop / restart / misconfigure last this long (the "hangs of 3 s")


@dataclass(frozen=True)
class Row:
    name: str
    target: str  # FaultSpec.target ("" for a link fault, "-" for the reference)
    action: str
    duration_s: float = 0.0
    heal: bool = False
    link: dict[str, Any] = field(default_factory=dict)  # extra FaultSpec fields of a link fault
    expect_rc: int = 0

    @property
    def is_link(self) -> bool:
        return self.action in LINK_ACTIONS + ("partition",)

    @property
    def is_reference(self) -> bool:
        return self.action == "none"

    def plan_toml(self, at_s: float) -> str:
        if self.is_reference:
            return "# the fault-free reference run\n"
        lines = ["[[faults]]", f"at_s = {at_s!r}", f'action = "{self.action}"']
        if self.target:
            lines.append(f'target = "{self.target}"')
        if self.duration_s:
            lines.append(f"duration_s = {self.duration_s!r}")
        for k, v in self.link.items():
            lines.append(f"{k} = {json.dumps(v)}")
        return "\n".join(lines) + "\n"


def rows() -> list[Row]:
    """The standard matrix, in table order."""
    from protocol.faultspec import TARGET_ACTIONS

    out = [Row("reference", "-", "none")]
    for short, target in TARGETS.items():
        kind = "robot" if short in ("leader", "robot3", "robot4") else target
        for action in TARGET_ACTIONS[kind]:
            dur = HANG_S if action in ("stop", "restart", "misconfigure") else 0.0
            out.append(Row(f"{short}-{action}", target, action, dur))
    out.append(Row("leader-kill-heal", "leader", "kill", heal=True))
    out.append(Row("robot3-kill-heal", "robot:3", "kill", heal=True))
    for short, sysid in LINK_SENDERS.items():
        for action in LINK_ACTIONS:
            extra: dict[str, Any] = {"from": [sysid], "p": 0.5}
            if action == "delay":
                extra.update(delay_s=0.1, jitter_s=0.05)
            out.append(Row(f"link-{action}-{short}", "", action, HANG_S, link=extra))
    out.append(Row("partition-34", "", "partition", HANG_S, link={"groups": [[250, 1, 2], [3, 4]]}))
    return out


def links_wired(root: Path = ROOT) -> bool:
    """Do the processes apply link faults? (``with_link_faults`` called in agents/, world/ or
    protocol/cli.py; until then a link row has nothing to run.)"""
    for d in ("agents", "world"):
        for f in (root / d).rglob("*.py"):
            if "with_link_faults" in f.read_text(errors="replace"):
                return True
    cli = root / "protocol" / "cli.py"
    return cli.is_file() and "with_link_faults" in cli.read_text(errors="replace")


# ---------------------------------------------------------------------------------------- run


@dataclass
class RowResult:
    row: Row
    clock: str
    out: Path
    rc: int | None = None
    wall_s: float = 0.0
    metrics: dict[str, Any] = field(default_factory=dict)
    executed: dict[str, Any] = field(default_factory=dict)
    pending: str = ""

    @property
    def faults(self) -> list[dict[str, Any]]:
        return self.metrics.get("faults") or []

    @property
    def speed(self) -> float | None:
        """The world's own speed (simulated / wall seconds, start-up excluded)."""
        w = (self.metrics.get("launch") or {}).get("world") or {}
        v = w.get("speed_x_realtime")
        return float(v) if isinstance(v, (int, float)) else None


def _base_scenario(row: Row, scenario: str, out: Path) -> str:
    if not row.heal:
        return scenario
    from dataclasses import replace

    from protocol.scenario import load, to_toml

    sc = load(scenario)
    sc = sc.replace(failsafe=replace(sc.failsafe, orphan_policy="heal"))
    f = out / "scenario_heal.toml"
    f.write_text(to_toml(sc))
    return str(f)


_CHILD: list[subprocess.Popen | None] = [None]


def run_row(row: Row, clock: str, out: Path, duration_s: float = 12.0, at_s: float = 4.0,
            scenario: str = "paper_2lm", seed: int | None = None, timeout_s: float = 300.0,
            wired: bool | None = None) -> RowResult:
    """Run one row through the launcher (a subprocess) into ``out`` and read back what it wrote."""
    out.mkdir(parents=True, exist_ok=True)
    res = RowResult(row, clock, out)
    if row.is_link and not (links_wired() if wired is None else wired):
        res.pending = ("pending: link faults are not applied by the processes yet (no with_link_faults "
                       "in agents/, world/, protocol/cli.py)")
        return res
    plan = out / "plan.toml"
    plan.write_text(row.plan_toml(at_s))
    argv = [sys.executable, "-m", "deploy.launch", "--scenario", _base_scenario(row, scenario, out),
            "--out", str(out), "--duration", str(duration_s), "--clock", clock, "--quiet"]
    if not row.is_reference:
        argv += ["--faults", str(plan)]
    if seed is not None:
        argv += ["--seed", str(seed)]
    for stale in ("metrics.json", "faults_executed.json", "world_summary.json"):
        (out / stale).unlink(missing_ok=True)
    t0 = time.monotonic()
    with open(out / "launch.log", "wb") as fh:
        p = subprocess.Popen(argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        _CHILD[0] = p
        try:
            res.rc = p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)  # the launcher's clean stop: it still writes its log
            try:
                res.rc = p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                res.rc = p.wait()
        except KeyboardInterrupt:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
            raise
        finally:
            _CHILD[0] = None
    res.wall_s = time.monotonic() - t0
    for name, attr in (("metrics.json", "metrics"), ("faults_executed.json", "executed")):
        f = out / name
        if f.is_file():
            try:
                setattr(res, attr, json.loads(f.read_text()))
            except ValueError:
                pass
    return res


# ---------------------------------------------------------------------------------------- judge


def row_doc(res: RowResult, reqs: list[Req], ref_speed: float | None) -> dict[str, Any]:
    m = res.metrics
    return {"row": res.row.name, "clock": res.clock, "target": res.row.target, "action": res.row.action,
            "duration_s": res.row.duration_s, "heal": res.row.heal, "pending": res.pending or None,
            "exit_code": res.rc, "wall_s": round(res.wall_s, 2), "faults": res.faults,
            "verdict": (m.get("verdict") or {}).get("passed"), "verdict_failed": (m.get("verdict") or {}).get("failed"),
            "speed_x_realtime": res.speed,
            "speed_vs_reference": (round(res.speed / ref_speed, 3) if res.speed and ref_speed else None),
            "checks": [q.to_dict() for q in reqs], "ok": row_ok(reqs),
            "figure": str(res.out / "faults.png") if (res.out / "faults.png").is_file() else None}


def table(docs: list[dict[str, Any]], clock: str) -> str:
    head = ("| row | clock | detected (s) | safe (s) | recovered (s) | min sep (m) | max rho err (m) | frames lost "
            "| verdict | note |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for d in docs:
        if d["clock"] != clock:
            continue
        f = d["faults"][0] if d["faults"] else {}
        if d["pending"]:
            lines.append(f"| {d['row']} | {clock} | - | - | - | - | - | - | - | {d['pending']} |")
            continue
        sep = f.get("min_separation_m") if f else None
        if sep is None:
            sep = next((c["value"] for c in d["checks"] if c["name"] == "min_separation"), None)
        failed = [c for c in d["checks"] if c["passed"] is False]
        noted = [c for c in d["checks"] if (c["passed"] is None or c["name"] == "speed_bound") and c["note"]
                 and c["name"] != "lockstep_speed"]
        notes = [f"FAIL {c['name']} ({_f(c['value'])} vs {_f(c['limit'])})" for c in failed]
        notes += [f"{c['name']}: {c['note']}" for c in noted]
        if d.get("speed_vs_reference") is not None and d["row"] != "reference" and clock == "lockstep":
            notes.append(f"speed {d['speed_vs_reference']:.2f}x ref")
        if d["row"] == "reference" and d.get("speed_x_realtime"):
            notes.append(f"{d['speed_x_realtime']:.2f}x real time")
        if d["exit_code"] not in (None, 0):
            notes.append(f"exit {d['exit_code']}")
        verdict = "PASS" if d["verdict"] else ("FAIL " + ",".join(d["verdict_failed"] or [])) if d["verdict"] is False \
            else "-"
        safe = _f(f.get("safe_after_s")) + (f" / {_f(f.get('safe_limit_s'))}" if f.get("safe_limit_s") else "")
        lines.append(f"| {d['row']} | {clock} | {_f(f.get('detected_after_s'))} | {safe} | "
                     f"{_f(f.get('recovered_after_s'))} | {_f(sep, nd=3)} | {_f(f.get('max_rho_error_m'), nd=3)} | "
                     f"{f.get('frames_lost', '-') if f else '-'} | {verdict} | {'; '.join(notes)} |")
    return "\n".join(lines)


def write_outputs(out: Path, docs: list[dict[str, Any]], clocks: list[str], args: dict[str, Any]) -> None:
    (out / "faults.json").write_text(json.dumps({"args": args, "rows": docs}, indent=1, default=str))
    parts = [f"# Fault matrix\n\n`python -m deploy.faults {args.get('cmdline', '')}` "
             f"({time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores)\n"]
    for c in clocks:
        parts.append(f"\n## {c}\n\n{table(docs, c)}\n")
    used = {q["note"].split("(", 1)[1].split(":", 1)[0] for d in docs for q in d["checks"]
            if q["passed"] is None and q["note"].startswith("not met (")}
    if used:
        parts.append("\nReasons:\n\n" + "".join(f"- {k}: {WHY[k]}.\n" for k in WHY if k in used))
    (out / "faults.md").write_text("".join(parts))


# ---------------------------------------------------------------------------------------- main


def rejudge(out: Path, clocks: list[str], chosen: list[Row]) -> list[dict[str, Any]]:
    """Judge the rows already run in ``out`` again (their per-fault metrics recomputed from each
    bus.mcap), without running anything: after a change of the metrics or of REASONS."""
    from deploy.logread import fault_events, load_log, run_from_log, bus_health
    from deploy.report import _fault_section

    old = {}
    f = out / "faults.json"
    if f.is_file():
        old = {(d["clock"], d["row"]): d for d in json.loads(f.read_text()).get("rows", ())}
    docs, ref = [], {}
    for clock in clocks:
        for row in chosen:
            d = out / clock / row.name
            prev = old.get((clock, row.name), {})
            res = RowResult(row, clock, d, prev.get("exit_code"), prev.get("wall_s") or 0.0,
                            pending=prev.get("pending") or "")
            for name, attr in (("metrics.json", "metrics"), ("faults_executed.json", "executed")):
                if (d / name).is_file():
                    setattr(res, attr, json.loads((d / name).read_text()))
            if res.metrics and (d / "bus.mcap").is_file() and not row.is_reference:
                logd = load_log(d / "bus.mcap")
                run = run_from_log(logd)
                ev = fault_events(logd)
                if res.executed.get("executed"):
                    ev = res.executed["executed"]
                res.metrics["faults"], _ = _fault_section(logd, run, bus_health(logd, run.scenario), ev, d)
                (d / "metrics.json").write_text(json.dumps(res.metrics, indent=1, default=str))
            if row.is_reference:
                ref[clock] = res.speed
            if not res.metrics and not res.pending and not prev:
                continue
            docs.append(row_doc(res, judge(res, ref.get(clock)), ref.get(clock)))
    return docs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m deploy.faults", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--matrix", action="store_true", help="run the standard matrix (required: the only mode)")
    p.add_argument("--clock", choices=("lockstep", "realtime", "both"), default="both",
                   help="which clock(s) to run every row in (default both)")
    p.add_argument("--rows", metavar="PATTERN", default="*",
                   help="shell pattern(s), comma-separated, of the rows to run (e.g. 'robot3-*,leader-kill'); "
                        "the reference run always runs when a dead-robot row does (its speed is compared)")
    p.add_argument("--duration", type=float, default=12.0, metavar="S",
                   help="each run's simulated seconds (default 12: the fault at 4 s, a 3 s hang, 5 s to recover)")
    p.add_argument("--at", type=float, default=4.0, metavar="S", help="when each fault starts (default 4 s)")
    p.add_argument("--scenario", default="paper_2lm", help="base scenario (default paper_2lm: its rows' targets)")
    p.add_argument("--list", action="store_true", help="print the rows and exit")
    p.add_argument("--rejudge", action="store_true",
                   help="run nothing: recompute the per-fault metrics of the rows already in --out and "
                        "write faults.json / faults.md again")
    p.add_argument("--out", metavar="DIR", help="output directory (required with --matrix)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    patterns = [x.strip() for x in args.rows.split(",") if x.strip()]
    chosen = [r for r in rows() if any(fnmatch.fnmatch(r.name, pt) for pt in patterns)]
    if args.list:
        for r in chosen:
            print(r.name)
        return 0
    if not args.matrix or not args.out:
        print("error: --matrix and --out DIR are required (--help explains)", file=sys.stderr)
        return 2
    if not chosen:
        print(f"error: no row matches {args.rows!r} (--list shows them)", file=sys.stderr)
        return 2
    needs_ref = any(r.action in ("kill", "term") and not r.is_link for r in chosen)
    if needs_ref and not any(r.is_reference for r in chosen):
        chosen.insert(0, rows()[0])
    clocks = ["lockstep", "realtime"] if args.clock == "both" else [args.clock]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    wired = links_wired()
    if args.rejudge:
        prev = json.loads((out / "faults.json").read_text()).get("args", {}) if (out / "faults.json").is_file() else {}
        docs = rejudge(out, clocks, chosen)
        write_outputs(out, docs, clocks, prev or {"cmdline": " ".join(argv if argv is not None else sys.argv[1:])})
        bad = sum(not d["ok"] for d in docs)
        print(f"rejudged {len(docs)} rows in {out}: {bad} not meeting a requirement without a reason", file=sys.stderr)
        return 0 if bad == 0 else 1
    from tqdm import tqdm

    docs: list[dict[str, Any]] = []
    ref: dict[str, float | None] = {}
    meta = {"cmdline": " ".join(argv if argv is not None else sys.argv[1:]), "duration_s": args.duration,
            "at_s": args.at, "scenario": args.scenario, "links_wired": wired}
    jobs = [(c, r) for c in clocks for r in chosen]
    bad = 0
    bar = tqdm(jobs, unit="row", dynamic_ncols=True, file=sys.stderr)
    try:
        for clock, row in bar:
            bar.set_description(f"{clock} {row.name}")
            res = run_row(row, clock, out / clock / row.name, args.duration, args.at, args.scenario, wired=wired)
            if row.is_reference:
                ref[clock] = res.speed
            reqs = judge(res, ref.get(clock))
            bad += not row_ok(reqs)
            docs.append(row_doc(res, reqs, ref.get(clock)))
            write_outputs(out, docs, clocks, meta)
            failed = [q.name for q in reqs if q.passed is False]
            bar.write(f"{clock:9s} {row.name:24s} rc={res.rc} {res.wall_s:5.1f} s "
                      + ("pending" if res.pending else ("ok" if not failed else "FAIL " + ",".join(failed))))
    except KeyboardInterrupt:
        bar.close()
        write_outputs(out, docs, clocks, meta)
        print(f"interrupted: {len(docs)} rows written to {out / 'faults.md'}", file=sys.stderr)
        return 130
    bar.close()
    print(f"wrote {out / 'faults.md'} and {out / 'faults.json'} ({len(docs)} rows, {bad} not meeting a requirement "
          "without a reason)", file=sys.stderr)
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
