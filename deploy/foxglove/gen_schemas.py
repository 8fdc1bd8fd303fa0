"""Regenerate the Foxglove JSON schemas in ``deploy/foxglove/schemas/`` from the foxglove-sdk package.

    python -m deploy.foxglove.gen_schemas            # rewrite the committed files
    python -m deploy.foxglove.gen_schemas --check    # exit 1 if a committed file differs

Foxglove's well-known schemas are defined once, upstream, and published both as protobuf
descriptors (inside the ``foxglove-sdk`` wheel: ``foxglove.messages.<Name>.get_schema()``, a
FileDescriptorSet) and as JSON schemas (generated from the same definitions). The wheel ships only
the protobuf form, so this module turns the descriptors into JSON schemas with the upstream
generator's rules (every field required; float64 -> number; uint32 -> integer >= 0; bytes ->
base64 string; Timestamp -> "time" {sec, nsec}; Duration -> "duration"; enums -> oneOf of consts
titled ``foxglove.<Message><Enum>``; repeated -> array). Field descriptions are not in the
descriptors and so not in these files; apart from ``description`` and ``$comment`` they equal
upstream's ``schemas/jsonschema/*.json`` (compared for the two used here: docs/foxglove.md).
The recorder loads the committed files and needs no foxglove-sdk; ``tests/unit/test_scene.py``
regenerates them when foxglove-sdk is installed and compares.

The protobuf wire format is read by hand (a few lines: varints and length-delimited fields of
``descriptor.proto``), so no protobuf package is needed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["SCHEMAS", "SCHEMA_DIR", "generate", "main"]

SCHEMAS = ("FrameTransforms", "SceneUpdate")
"""The well-known schemas the scene uses (file ``<Name>.json``, schema name ``foxglove.<Name>``)."""

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"

# descriptor.proto field types (FieldDescriptorProto.Type)
_DOUBLE, _FLOAT, _INT64, _UINT64, _INT32, _FIXED64, _FIXED32, _BOOL, _STRING = 1, 2, 3, 4, 5, 6, 7, 8, 9
_MESSAGE, _BYTES, _UINT32, _ENUM = 11, 12, 13, 14
_REPEATED = 3


def _fields(buf: bytes) -> list[tuple[int, Any]]:
    """(field number, value) of one protobuf message: ints for varints, bytes for length-delimited."""
    out: list[tuple[int, Any]] = []
    i, n = 0, len(buf)

    def varint() -> int:
        nonlocal i
        v = shift = 0
        while True:
            b = buf[i]
            i += 1
            v |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return v

    while i < n:
        tag = varint()
        num, wire = tag >> 3, tag & 7
        if wire == 0:
            out.append((num, varint()))
        elif wire == 2:
            ln = varint()
            out.append((num, buf[i:i + ln]))
            i += ln
        elif wire == 1:
            out.append((num, buf[i:i + 8]))
            i += 8
        elif wire == 5:
            out.append((num, buf[i:i + 4]))
            i += 4
        else:
            raise ValueError(f"protobuf wire type {wire} not expected in a descriptor")
    return out


def _index(fds: bytes) -> tuple[dict[str, list], dict[str, list[tuple[str, int]]]]:
    """Messages (full name -> fields [(name, number, label, type, type_name)]) and enums
    (full name -> [(value name, number)]) of a FileDescriptorSet."""
    messages: dict[str, list] = {}
    enums: dict[str, list[tuple[str, int]]] = {}

    def enum(prefix: str, buf: bytes) -> None:
        f = _fields(buf)
        name = next(v.decode() for k, v in f if k == 1)
        vals = []
        for k, v in f:
            if k == 2:
                ef = dict(_fields(v))
                vals.append((ef[1].decode(), ef.get(2, 0)))
        enums[f"{prefix}.{name}"] = vals

    def message(prefix: str, buf: bytes) -> None:
        f = _fields(buf)
        name = next(v.decode() for k, v in f if k == 1)
        full = f"{prefix}.{name}"
        flds = []
        for k, v in f:
            if k == 2:
                ff = dict(_fields(v))
                flds.append((ff[1].decode(), ff.get(3, 0), ff.get(4, 1), ff.get(5, 0), ff.get(6, b"").decode()))
            elif k == 3:
                message(full, v)
            elif k == 4:
                enum(full, v)
        messages[full] = flds

    for k, v in _fields(fds):
        if k != 1:
            continue
        ff = _fields(v)
        pkg = next((x.decode() for n, x in ff if n == 2), "")
        for n, x in ff:
            if n == 4:
                message("." + pkg, x)
            elif n == 5:
                enum("." + pkg, x)
    return messages, enums


_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _title(full: str) -> str:
    """``.foxglove.SceneEntityDeletion.Type`` -> ``foxglove.SceneEntityDeletionType``."""
    parts = full.lstrip(".").split(".")
    return parts[0] + "." + "".join(parts[1:])


def _message_schema(full: str, messages: dict[str, list], enums: dict[str, list]) -> dict[str, Any]:
    props: dict[str, Any] = {}
    for name, _num, label, typ, type_name in messages[full]:
        t: dict[str, Any]
        if typ in (_DOUBLE, _FLOAT):
            t = {"type": "number"}
        elif typ in (_UINT32, _FIXED32, _UINT64, _FIXED64):
            t = {"type": "integer", "minimum": 0}
        elif typ in (_INT32, _INT64):
            t = {"type": "integer"}
        elif typ == _BOOL:
            t = {"type": "boolean"}
        elif typ == _STRING:
            t = {"type": "string"}
        elif typ == _BYTES:
            t = {"type": "string", "contentEncoding": "base64"}
        elif typ == _ENUM:
            t = {"title": _title(type_name),
                 "oneOf": [{"title": vn, "const": vv} for vn, vv in enums[type_name]]}
        elif typ == _MESSAGE:
            if type_name == ".google.protobuf.Timestamp":
                t = json.loads(json.dumps(_TIME))
            elif type_name == ".google.protobuf.Duration":
                t = json.loads(json.dumps(_DURATION))
            else:
                t = _message_schema(type_name, messages, enums)
        else:
            raise ValueError(f"{full}.{name}: protobuf type {typ} not handled")
        if label == _REPEATED:
            t = {"type": "array", "items": t}
        props[name] = t
    return {"title": _title(full), "type": "object", "properties": props,
            "required": [f[0] for f in messages[full]]}


def generate(name: str) -> dict[str, Any]:
    """The JSON schema of ``foxglove.<name>``, from foxglove-sdk's protobuf descriptor."""
    import foxglove.messages as fm  # the optional extra: only this generator needs it

    schema = getattr(fm, name).get_schema()
    messages, enums = _index(bytes(schema.data))
    return _message_schema(f".foxglove.{name}", messages, enums)


def render(schema: dict[str, Any]) -> str:
    return json.dumps(schema, indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.foxglove.gen_schemas", description=__doc__.split("\n\n")[0],
                                epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="compare with the committed files instead of writing them")
    p.add_argument("--out", default=str(SCHEMA_DIR), metavar="DIR", help=f"where to write (default {SCHEMA_DIR})")
    args = p.parse_args(argv)
    try:
        import foxglove.messages  # noqa: F401
    except ImportError:
        print("error: foxglove-sdk is not installed: pip install -e '.[live]'", file=sys.stderr)
        return 2
    out = Path(args.out)
    bad = []
    for name in SCHEMAS:
        text = render(generate(name))
        f = out / f"{name}.json"
        if args.check:
            if not f.is_file() or f.read_text() != text:
                bad.append(f.name)
        else:
            out.mkdir(parents=True, exist_ok=True)
            f.write_text(text)
    if bad:
        print(f"differ from foxglove-sdk's descriptors: {', '.join(bad)} (rerun without --check)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
