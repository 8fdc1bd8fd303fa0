"""Errors of the link protocol. Everything the decoder rejects is a DecodeError."""

from __future__ import annotations


class ProtocolError(Exception):
    """Base class of every error raised by :mod:`protocol`."""


class EncodeError(ProtocolError, ValueError):
    """A message could not be encoded: a field is NaN/inf, out of range or of the wrong shape.

    Also a :class:`ValueError`, so callers validating inputs can catch either.
    """


class DecodeError(ProtocolError):
    """A frame was rejected. ``reason`` is a short machine-readable tag used for counters.

    Reasons: ``truncated``, ``bad_length``, ``bad_magic``, ``bad_flags``, ``bad_crc``,
    ``unknown_id``, ``unsigned``, ``bad_signature``, ``replay``, ``stale_timestamp``,
    ``wrong_sender``, ``bad_value``.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class SigningError(DecodeError):
    """A frame failed an authentication check (unsigned, bad signature, replay, stale timestamp)."""


class ScenarioError(ValueError):
    """A scenario file or dict is malformed; the message names the offending key."""
