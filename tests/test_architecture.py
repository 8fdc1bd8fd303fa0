"""The folder tree is the architecture: enforce its arrows by reading every module's imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agents", "world", "protocol", "deploy")
IO_LIBS = {"zenoh", "pymavlink", "mcap", "mcap_zstd_support", "msgpack", "socket", "time", "threading"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _modules(pkg: str) -> list[Path]:
    return sorted((ROOT / pkg).rglob("*.py"))


def _is_core(path: Path) -> bool:
    rel = path.relative_to(ROOT).as_posix()
    return (
        rel.startswith("agents/estimation/")
        or rel.startswith("agents/control/")
        or rel in {"world/kinematics.py", "world/sensing.py", "world/core.py", "world/watchdog.py",
                   "agents/leader/core.py", "agents/follower/core.py"}
    )


def test_every_package_has_modules():
    for pkg in PACKAGES:
        assert _modules(pkg), f"{pkg}/ holds no module"


@pytest.mark.parametrize("pkg,forbidden", [("agents", {"world", "deploy"}), ("world", {"agents", "deploy"}),
                                           ("protocol", {"agents", "world", "deploy"})])
def test_import_direction(pkg, forbidden):
    bad = [(p.relative_to(ROOT).as_posix(), sorted(_imports(p) & forbidden)) for p in _modules(pkg)
           if _imports(p) & forbidden]
    assert not bad, f"{pkg}/ must not import {sorted(forbidden)}: {bad}"


def test_cores_do_no_io():
    cores = [p for pkg in ("agents", "world") for p in _modules(pkg) if _is_core(p)]
    assert len(cores) >= 3
    bad = [(p.relative_to(ROOT).as_posix(), sorted(_imports(p) & IO_LIBS)) for p in cores if _imports(p) & IO_LIBS]
    assert not bad, f"cores must not import bus, log or clock modules: {bad}"


def test_only_keys_module_spells_key_expressions():
    offenders = []
    for pkg in PACKAGES:
        for p in _modules(pkg):
            if p.name == "keys.py" and p.parent.name == "protocol":
                continue
            if '"swarm/' in p.read_text(encoding="utf-8") or "'swarm/" in p.read_text(encoding="utf-8"):
                offenders.append(p.relative_to(ROOT).as_posix())
    assert not offenders, f"key expressions spelt outside protocol/keys.py: {offenders}"
