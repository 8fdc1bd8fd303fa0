"""Regenerate the Python MAVLink 2 module of the project dialect.

    python -m protocol.dialect.generate            # rewrites protocol/dialect/formation.py
    python -m protocol.dialect.generate OUT.py     # writes elsewhere (the test compares)

The XML files (formation.xml and the common.xml/standard.xml/minimal.xml it
includes, copied from pymavlink 2.4.50) live next to this script, so the output
depends only on this folder and the installed pymavlink generator. Generation
is deterministic; tests/protocol/test_dialect.py regenerates into a temporary
folder and compares byte for byte with the committed module.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "formation.xml"
OUTPUT = HERE / "formation.py"


def generate(output: Path | str = OUTPUT) -> Path:
    """Run mavgen (wire protocol 2.0, Python3, schema validation) on formation.xml.

    Wire protocol 2.0 matters: 1.0 silently drops message ids above 255.
    """
    from pymavlink.generator import mavgen

    output = Path(output)
    opts = mavgen.Opts(str(output), wire_protocol="2.0", language="Python3", validate=True, strict_units=True)
    # mavgen names the files it read by the paths it was given: run from HERE with
    # a relative path so the generated header does not contain the checkout path.
    cwd = os.getcwd()
    buf = io.StringIO()
    try:
        os.chdir(HERE)
        with contextlib.redirect_stdout(buf):
            ok = mavgen.mavgen(opts, [XML.name])
    finally:
        os.chdir(cwd)
    if ok is False:
        raise RuntimeError(f"mavgen failed on {XML}:\n{buf.getvalue()}")
    return output


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = generate(Path(argv[0]).resolve() if argv else OUTPUT)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
