"""protocol.transport.keyexpr (the memory transport's matcher) agrees with Zenoh's own."""

from __future__ import annotations

import itertools

import pytest
import zenoh

from protocol import keys
from protocol.transport.keyexpr import intersects, is_concrete, validate

S = "kx"
EXPRS = [
    keys.cmd(S, 3), keys.cmd(S, 4), keys.all_of_topic(S, keys.TOPIC_CMD), keys.all_alive(S), keys.alive(S, 3),
    keys.everything(S), keys.tick(S), keys.truth(S, 1), keys.all_truth(S), keys.status(S, keys.WORLD_ID),
    "a/b/c", "a/*/c", "a/**", "**", "a/**/c", "a/b$*/c", "a/$*c/c", "a/x$*y", "a/x$*", "a/$*y", "b/**/c/**",
    "a/b", "a", "**/c", "a/*", "*/*",
]


@pytest.mark.parametrize("a,b", list(itertools.combinations_with_replacement(EXPRS, 2)))
def test_intersects_agrees_with_zenoh(a: str, b: str) -> None:
    want = zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))
    assert intersects(a, b) == want == intersects(b, a), (a, b)


def test_concrete_and_validate() -> None:
    assert is_concrete(keys.cmd(S, 3)) and not is_concrete(keys.all_alive(S))
    for bad in ("", "/a", "a/", "a//b", "a/b*", "a/?", "a/#"):
        with pytest.raises(ValueError, match="bad key expression"):
            validate(bad)
    assert validate("a/$*x/**") == "a/$*x/**"
