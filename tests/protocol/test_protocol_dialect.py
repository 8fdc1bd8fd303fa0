"""The committed generated dialect is exactly what mavgen makes of the committed XML."""

from __future__ import annotations

from pathlib import Path

from protocol import messages as m
from protocol.dialect import formation as d
from protocol.dialect.generate import OUTPUT, generate


def test_regenerated_dialect_equals_committed(tmp_path: Path) -> None:
    out = generate(tmp_path / "formation.py")
    assert out.read_bytes() == OUTPUT.read_bytes(), "run: python -m protocol.dialect.generate"


def test_generation_is_wire_protocol_2() -> None:
    assert d.WIRE_PROTOCOL_VERSION == "2.0"


def test_project_ids_in_reserved_range_and_match_dataclasses() -> None:
    ours = {k: v for k, v in d.mavlink_map.items() if 59000 <= k <= 59099}
    assert sorted(ours) == list(range(59000, 59012))
    for cls in m.ALL_MESSAGES:
        assert cls.MSG_ID in d.mavlink_map, cls
    # no project message outside the range
    names = {v.msgname for v in ours.values()}
    assert names == {
        "FORMATION_TICK", "LANDMARK_BEARING", "RELATIVE_OBSERVATION", "UNICYCLE_COMMAND",
        "POSE_ESTIMATE", "RELATIVE_STATE_ESTIMATE", "AGENT_STATUS", "TRUE_POSE", "TRUE_POSES",
        "FAULT_EVENT", "OPERATOR_HOLD", "LEADER_WAYPOINTS",
    }


def test_physical_quantities_are_double() -> None:
    for cls in d.mavlink_map.values():
        if not 59000 <= cls.id <= 59099:
            continue
        types = dict(zip(cls.fieldnames, cls.fieldtypes))
        for name, t in types.items():
            if name.endswith(("_m", "_rad", "_s", "_mps", "_radps")):
                assert t == "double", (cls.msgname, name, t)


def test_messages_constants_match_dialect() -> None:
    assert m.MAV_TYPE_GROUND_ROVER == d.MAV_TYPE_GROUND_ROVER
    assert m.MAV_TYPE_GCS == d.MAV_TYPE_GCS
    assert m.MAV_TYPE_ONBOARD_CONTROLLER == d.MAV_TYPE_ONBOARD_CONTROLLER
    assert m.MAV_AUTOPILOT_GENERIC == d.MAV_AUTOPILOT_GENERIC
    assert m.MAV_AUTOPILOT_INVALID == d.MAV_AUTOPILOT_INVALID
    assert m.MAV_STATE_ACTIVE == d.MAV_STATE_ACTIVE
    assert m.MAV_STATE_CRITICAL == d.MAV_STATE_CRITICAL
    assert m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED == d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for mode in m.FormationMode:
        assert getattr(d, f"FORMATION_MODE_{mode.name}") == mode.value
    for enum, prefix in ((m.FaultAction, "FAULT_ACTION"), (m.FaultPhase, "FAULT_PHASE"), (m.FaultTarget, "FAULT_TARGET")):
        assert {e.name: e.value for e in enum} == {k[len(prefix) + 1:]: v for k, v in vars(d).items()
                                                   if k.startswith(prefix + "_") and not k.endswith("_ENUM_END")}


def test_regenerated_layout_table_equals_committed(tmp_path: Path) -> None:
    from protocol.dialect.generate import LAYOUTS, generate_layouts

    out = generate_layouts(OUTPUT, tmp_path / "layouts.py")
    assert out.read_bytes() == LAYOUTS.read_bytes(), "run: python -m protocol.dialect.generate"


def test_codec_does_not_load_the_full_generated_module() -> None:
    """Robots import the codec; the 1.8 MB generated module (~75 MB resident) must stay out."""
    import subprocess
    import sys

    code = ("import sys, protocol.mavlink, protocol.bus; "
            "print('protocol.dialect.formation' in sys.modules, 'pymavlink' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["False", "False"], r.stdout


def test_layout_table_matches_the_generated_classes() -> None:
    from protocol.dialect.layouts import LAYOUTS

    for name, e in LAYOUTS.items():
        cls = getattr(d, f"MAVLink_{name.lower()}_message")
        assert (e["id"], e["crc_extra"], e["format"]) == (cls.id, cls.crc_extra, cls.unpacker.format)
        assert e["ordered_fieldnames"] == list(cls.ordered_fieldnames)
