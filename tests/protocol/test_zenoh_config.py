"""A user's Zenoh config file is merged over the project's defaults (make_config, deploy.router),
not a replacement of them: scouting and shared memory stay off, a client keeps retrying its router."""

from __future__ import annotations

import json
import threading
import time

import pytest

from deploy.router import build_parser, router_config
from protocol.transport.zenoh_transport import free_tcp_endpoint, load_config_file, make_config, open_session


def _get(cfg, key):
    return json.loads(cfg.get_json(key))


def test_file_keeps_the_project_defaults_it_does_not_set(tmp_path) -> None:
    ep = free_tcp_endpoint()
    f = tmp_path / "client.json5"
    f.write_text(f'{{ mode: "client", connect: {{ endpoints: ["{ep}"] }} }}  // JSON5: comments, unquoted keys')
    c = make_config(config_file=f)
    assert _get(c, "mode") == "client"
    assert _get(c, "connect/endpoints") == [ep]
    assert _get(c, "scouting/multicast/enabled") is False
    assert _get(c, "transport/shared_memory/enabled") is False
    assert _get(c, "connect/timeout_ms") == 10_000  # retries: the router may start later
    assert _get(c, "connect/retry")["period_max_ms"] == 1000
    assert _get(c, "listen/endpoints") == []  # a client listens on nothing


def test_file_wins_for_its_keys_and_flags_win_over_the_file(tmp_path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(json.dumps({"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:1"], "timeout_ms": 2500},
                             "transport": {"link": {"tx": {"lease": 3000}}}}))
    c = make_config(config_file=f)
    assert _get(c, "connect/timeout_ms") == 2500
    assert _get(c, "transport/link/tx/lease") == 3000
    assert _get(c, "transport/shared_memory/enabled") is False
    c = make_config(config_file=f, mode="peer", lease_ms=1500, listen=["tcp/127.0.0.1:0"], connect=["tcp/127.0.0.1:2"])
    assert _get(c, "mode") == "peer" and _get(c, "transport/link/tx/lease") == 1500
    assert _get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"] and _get(c, "connect/endpoints") == ["tcp/127.0.0.1:2"]
    assert _get(make_config(config_file=tmp_path / "z.json5", mode=None), "mode") == "client"


def test_relative_paths_in_the_file_are_relative_to_it(tmp_path) -> None:
    d = tmp_path / "hosts" / "A"
    d.mkdir(parents=True)
    f = d / "c.json5"
    f.write_text('{ transport: { link: { tls: { root_ca_certificate: "ca.crt", connect_certificate: "/abs/h.crt" } },'
                 ' auth: { usrpwd: { dictionary_file: "../creds.txt" } } } }')
    t = load_config_file(f)
    assert t["transport"]["link"]["tls"]["root_ca_certificate"] == str(d / "ca.crt")
    assert t["transport"]["link"]["tls"]["connect_certificate"] == "/abs/h.crt"
    assert t["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(tmp_path / "hosts" / "creds.txt")


@pytest.mark.parametrize("text, why", [("{ mode: ", "not valid JSON5"), ("[1, 2]", "must be a JSON5 object"),
                                       ('{ mode: "satellite" }', "zenoh mode must be"),
                                       ('{ no_such_key: 1 }', "Zenoh refuses this config")])
def test_bad_files_are_one_value_error_naming_the_file(tmp_path, text, why) -> None:
    f = tmp_path / "bad.json5"
    f.write_text(text)
    with pytest.raises(ValueError, match=why) as e:
        make_config(config_file=f)
    assert "bad.json5" in str(e.value) and "\n" not in str(e.value)


def test_router_config_merges_too(tmp_path) -> None:
    f = tmp_path / "router.json5"
    f.write_text('{ transport: { link: { tx: { lease: 4000 } } } }')
    c = router_config(build_parser().parse_args(["--zenoh-config", str(f)]))
    assert _get(c, "mode") == "router" and _get(c, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(c, "scouting/multicast/enabled") is False and _get(c, "transport/shared_memory/enabled") is False
    assert _get(c, "transport/link/tx/lease") == 4000
    f.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:7500"] } }')
    c = router_config(build_parser().parse_args(["--zenoh-config", str(f)]))
    assert _get(c, "mode") == "router" and _get(c, "listen/endpoints") == ["tcp/127.0.0.1:7500"]
    c = router_config(build_parser().parse_args(["--zenoh-config", str(f), "--listen", "tcp/127.0.0.1:7501"]))
    assert _get(c, "listen/endpoints") == ["tcp/127.0.0.1:7501"]


def test_a_client_from_a_file_waits_for_a_router_that_starts_later(tmp_path) -> None:
    """Before the merge, a client configured by file alone failed at once (Zenoh's client default)."""
    ep = free_tcp_endpoint()
    f = tmp_path / "client.json5"
    f.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [ep]}}))
    result: dict = {}

    def client() -> None:
        t0 = time.monotonic()
        try:
            s = open_session(make_config(config_file=f))
            result["waited"] = time.monotonic() - t0
            s.close()
        except Exception as e:  # pragma: no cover - the failure this test is about
            result["error"] = repr(e)

    th = threading.Thread(target=client)
    th.start()
    time.sleep(1.0)
    router = open_session(make_config(mode="router", listen=[ep]))
    try:
        th.join(15)
    finally:
        router.close()
    assert "error" not in result, result
    assert result["waited"] >= 0.9
