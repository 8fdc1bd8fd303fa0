"""The launcher's signing key: --key-file, --passphrase, and the scenario's [bus] settings honoured
or refused with a one-line reason (never ignored)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from _procs import ROOT
from deploy.logread import load_log
from protocol.signing import generate_key, key_from_passphrase, load_key, save_key

PAPER = ROOT / "deploy" / "scenarios" / "paper_2lm.toml"


def _scenario(tmp_path: Path, bus: str, name: str = "sc") -> Path:
    text = PAPER.read_text().replace('[bus]\nswarm = "formation"\nsigning = true', "[bus]\n" + bus)
    assert text != PAPER.read_text()
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def _launch(tmp_path: Path, *extra: str, timeout: float = 120) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "deploy.launch", "--out", str(tmp_path / "run"), "--quiet", *extra]
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("case, expect", [
    ("both", "--key-file and --passphrase contradict each other"),
    ("nosign", "--no-signing and --passphrase contradict each other"),
    ("missing", "signing key file not found"),
    ("scenario-off", "has bus.signing = false but --key-file asks for a signed run"),
    ("scenario-file", "are different files"),
    ("scenario-missing", "signing key file not found"),
])
def test_contradictory_or_missing_keys_are_refused_in_one_line(tmp_path: Path, case: str, expect: str) -> None:
    key = tmp_path / "k.key"
    save_key(key, generate_key())
    other = tmp_path / "other.key"
    save_key(other, generate_key())
    args = {
        "both": ["--key-file", str(key), "--passphrase", "x"],
        "nosign": ["--no-signing", "--passphrase", "x"],
        "missing": ["--key-file", str(tmp_path / "nope.key")],
        "scenario-off": ["--scenario", "OFF", "--key-file", str(key)],
        "scenario-file": ["--scenario", "OTHER", "--key-file", str(key)],
        "scenario-missing": ["--scenario", "GONE"],
    }[case]
    bus = {"OFF": "signing = false", "OTHER": f'key_file = "{other}"', "GONE": f'key_file = "{tmp_path / "gone.key"}"'}
    args = [str(_scenario(tmp_path, bus[a])) if a in bus else a for a in args]
    r = _launch(tmp_path, *args, timeout=60)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], r.stderr
    assert not (tmp_path / "run" / "logs" / "world.log").exists()  # refused before anything started


def test_a_passphrase_signs_the_run_with_its_sha256(tmp_path: Path) -> None:
    r = _launch(tmp_path, "--passphrase", "correct horse", "--duration", "1", "--no-report")
    assert r.returncode == 0, r.stderr[-3000:]
    assert load_key(tmp_path / "run" / "swarm.key") == key_from_passphrase("correct horse")
    log = load_log(tmp_path / "run" / "bus.mcap")
    assert log.metadata["run"]["signing"] == "on"
    assert not log.rejected and sum(len(v) for v in log.frames.values()) > 500


def test_a_scenario_key_file_is_used_and_bus_signing_false_runs_unsigned(tmp_path: Path) -> None:
    key = tmp_path / "swarm-own.key"
    save_key(key, generate_key())
    sc = _scenario(tmp_path, f'swarm = "formation"\nkey_file = "{key}"')
    r = _launch(tmp_path, "--scenario", str(sc), "--duration", "1", "--no-report")
    assert r.returncode == 0, r.stderr[-3000:]
    assert not (tmp_path / "run" / "swarm.key").exists()  # the user's key, not a copy
    log = load_log(tmp_path / "run" / "bus.mcap")
    assert log.metadata["run"]["signing"] == "on" and not log.rejected
    assert json.loads(log.metadata["run"]["argv"]).count(str(key)) == 1  # the recorder got that key file

    sc_off = _scenario(tmp_path, "signing = false", "off")
    r = _launch(tmp_path, "--scenario", str(sc_off), "--duration", "1", "--no-report")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "signing OFF (scenario 'paper_2lm' has bus.signing = false)" in r.stderr
    assert load_log(tmp_path / "run" / "bus.mcap").metadata["run"]["signing"] == "off"
