"""Link protocol of the formation runtime: the one place that knows message types, key
expressions, framing and signing.

Modules (import what you need; importing the package itself loads nothing heavy):

* :mod:`protocol.messages` — frozen dataclasses (Tick, LandmarkBearing, RelativeObservation,
  UnicycleCommand, PoseEstimate, RelativeStateEstimate, AgentStatus, TruePose, TruePoses,
  FaultEvent, Heartbeat); stdlib only, safe for cores.
* :mod:`protocol.keys` — every Zenoh key expression.
* :mod:`protocol.mavlink` — :class:`~protocol.mavlink.Codec`: messages <-> signed MAVLink 2 frames.
* :mod:`protocol.signing` — swarm keys, anti-replay rules.
* :mod:`protocol.seq` — sequence-number loss/duplicate/reorder counters.
* :mod:`protocol.bus` — :class:`~protocol.bus.Bus`: typed, signed messages over a transport.
* :mod:`protocol.channel` — the bounded ring between a transport's threads and a node's loop.
* :mod:`protocol.transport` — the transport interface, Zenoh (:mod:`.zenoh_transport`), an
  in-process hub (:mod:`.memory`), key-expression matching; fault layers wrap a transport.
* :mod:`protocol.angles` — the one angle ``wrap``.
* :mod:`protocol.errors` — ProtocolError, EncodeError, DecodeError, SigningError.
* :mod:`protocol.scenario` — the scenario file (owned by the scenario module).

``protocol`` imports nothing from agents/, world/ or deploy/.
"""
