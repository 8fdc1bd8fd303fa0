"""Zenoh key-expression matching in pure Python, for transports that are not Zenoh.

A key expression is ``/``-separated chunks; ``*`` matches exactly one chunk, ``**`` any number
of chunks (zero included), and ``$*`` inside a chunk any run of characters within that chunk
(Zenoh's DSL, https://zenoh.io/docs/manual/abstractions/). :func:`intersects` answers whether
two expressions share at least one concrete key, which is the test Zenoh itself applies between
a publication and a subscription. tests/protocol/test_transport_keyexpr.py checks it against
``zenoh.KeyExpr.intersects``.
"""

from __future__ import annotations

import re
from functools import lru_cache

__all__ = ["intersects", "is_concrete", "validate"]

_CHUNK_RE = re.compile(r"^[^*$#?]+$")


def validate(key: str) -> str:
    """``key`` if it is a well-formed key expression, else ValueError naming what is wrong."""
    if not key or key.startswith("/") or key.endswith("/") or "//" in key:
        raise ValueError(f"bad key expression {key!r}: empty chunk or leading/trailing '/'")
    for c in key.split("/"):
        if c in ("*", "**"):
            continue
        if "$*" in c:
            if "*" in c.replace("$*", ""):
                raise ValueError(f"bad key expression {key!r}: '*' in chunk {c!r}")
            continue
        if not _CHUNK_RE.match(c):
            raise ValueError(f"bad key expression {key!r}: chunk {c!r} has a reserved character")
    return key


def is_concrete(key: str) -> bool:
    """True if ``key`` names exactly one key (no wildcard)."""
    return "*" not in key


@lru_cache(maxsize=4096)
def _chunk_re(chunk: str) -> re.Pattern[str]:
    return re.compile("^" + ".*".join(re.escape(p) for p in chunk.split("$*")) + "$")


def _chunks_intersect(a: str, b: str) -> bool:
    if a == "*" or b == "*" or a == b:
        return True
    if "$*" in a and "$*" in b:
        # both patterns: they intersect unless their fixed prefixes or suffixes disagree
        pa, sa = a.split("$*")[0], a.split("$*")[-1]
        pb, sb = b.split("$*")[0], b.split("$*")[-1]
        n, m = min(len(pa), len(pb)), min(len(sa), len(sb))
        return pa[:n] == pb[:n] and (m == 0 or sa[-m:] == sb[-m:])
    if "$*" in a:
        return bool(_chunk_re(a).match(b))
    if "$*" in b:
        return bool(_chunk_re(b).match(a))
    return False


@lru_cache(maxsize=65536)
def intersects(a: str, b: str) -> bool:
    """True if key expressions ``a`` and ``b`` match at least one common concrete key."""
    return _match(tuple(a.split("/")), tuple(b.split("/")))


@lru_cache(maxsize=65536)
def _match(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a:
        return all(c == "**" for c in b)
    if not b:
        return all(c == "**" for c in a)
    if a[0] == "**":
        # '**' takes no chunk of b, or one more chunk of b (staying available)
        return _match(a[1:], b) or _match(a, b[1:]) or (b[0] == "**" and _match(a[1:], b[1:]))
    if b[0] == "**":
        return _match(a, b[1:]) or _match(a[1:], b)
    return _chunks_intersect(a[0], b[0]) and _match(a[1:], b[1:])
