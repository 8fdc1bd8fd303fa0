"""Transports under the typed bus: the interface (:mod:`.base`), Zenoh (:mod:`.zenoh_transport`),
an in-process hub (:mod:`.memory`), and pure key-expression matching (:mod:`.keyexpr`).

``protocol.transport`` itself imports no Zenoh: the memory transport works without it.
"""

from protocol.transport.base import Handle, QueryError, Receiver, Sample, Sender, Transport
from protocol.transport.memory import MemoryHub, MemoryTransport

__all__ = ["Handle", "MemoryHub", "MemoryTransport", "QueryError", "Receiver", "Sample", "Sender", "Transport"]
