"""pymavlink interop for the project dialect: the HMAC-first signing fix and a ready MAVLink object.

Importing this loads the full generated module (protocol/dialect/formation.py, common.xml and all,
about 75 MB): robots and the world never need it; the codec in protocol/mavlink.py runs on the
compact layout table protocol/dialect/layouts.py. Use this for tools that speak pymavlink (ground
stations, tests against the reference implementation).
"""

from __future__ import annotations

from hashlib import sha256 as _sha256
from hmac import compare_digest as _compare

from protocol.dialect import formation as _dialect
from protocol.signing import check_key, now_10us

__all__ = ["FixedSigningMAVLink", "make_pymavlink", "dialect"]


class FixedSigningMAVLink(_dialect.MAVLink):
    """pymavlink ``MAVLink`` (project dialect) that verifies the HMAC before the timestamp.

    Stock ``MAVLink.check_signature`` stores the stream timestamp first, so a forged frame
    with a timestamp in the future blocks every later genuine frame of that stream. Here
    a frame whose HMAC fails is rejected without touching ``signing.stream_timestamps``.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        if key is None or not _compare(_sha256(bytes(key) + bytes(msgbuf[:-6])).digest()[:6], bytes(msgbuf[-6:])):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


def make_pymavlink(
    sysid: int, compid: int = 1, key: bytes | None = None, link_id: int = 0, *, fixed: bool = True
) -> _dialect.MAVLink:
    """A pymavlink MAVLink object of the project dialect with signing set up as the spec asks
    (own timestamp = now, outgoing frames signed, unsigned frames refused)."""
    cls = FixedSigningMAVLink if fixed else _dialect.MAVLink
    mav = cls(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    if key is not None:
        mav.signing.secret_key = check_key(key)
        mav.signing.link_id = link_id
        mav.signing.timestamp = now_10us()
        mav.signing.sign_outgoing = True
    return mav


dialect = _dialect
"""The generated pymavlink module, for interop code (field enums, MAVLink_message classes)."""
