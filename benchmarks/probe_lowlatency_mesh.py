"""Probe: do 5 Zenoh peers that meet through a hub all see each other's liveliness tokens?

    .venv/bin/python benchmarks/probe_lowlatency_mesh.py 10             # lowlatency transport (QoS off)
    LL=0 .venv/bin/python benchmarks/probe_lowlatency_mesh.py 10        # Zenoh's default transport
    HUB=router .venv/bin/python benchmarks/probe_lowlatency_mesh.py 10  # the hub a router (as the launcher's)

Each trial opens a hub session listening on 127.0.0.1, starts 5 processes that connect to it as
peers (they link to each other by gossip), each declaring a token and watching everyone's; a trial
passes when every process sees all 5 tokens within 8 s. Why it is here: the lowlatency transport
runs the paper scenario ~15 % faster (docs/processes.md), but this mesh misses tokens in some
trials with it (2026-12-14, zenoh 1.x: peer hub 12 of 14 trials passed, router hub 6 of 10) and
never without it (8 of 8), so it is not the project's default. Run it again on a new Zenoh.
"""

import json, os, subprocess, sys, time
PY = "/work/main/.venv/bin/python"
LL = os.environ.get("LL", "1") == "1"
EXTRA = json.loads(os.environ.get("EXTRA", "{}"))
child = r'''
import sys, time, json, zenoh, protocol.bus
ep, me, n, ll, extra = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1", json.loads(sys.argv[5])
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false"); c.insert_json5("transport/shared_memory/enabled", "false")
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]'); c.insert_json5("connect/endpoints", json.dumps([ep]))
if ll:
    c.insert_json5("transport/unicast/lowlatency", "true"); c.insert_json5("transport/unicast/qos/enabled", "false")
for k, v in extra.items(): c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
tok = s.liveliness().declare_token(f"m/alive/{me}")
seen = set()
sub = s.liveliness().declare_subscriber("m/alive/*", lambda smp: seen.add(str(smp.key_expr)), history=True)
t0 = time.monotonic()
while len(seen) < n and time.monotonic() - t0 < 8: time.sleep(0.01)
print(me, len(seen), round(time.monotonic() - t0, 2), flush=True)
time.sleep(1.0)
s.close()
'''
ok = 0
for trial in range(int(sys.argv[1])):
    import zenoh, protocol.bus
    port = 30000 + (os.getpid() * 7 + trial * 13) % 20000
    ep = f"tcp/127.0.0.1:{port}"
    c = zenoh.Config(); c.insert_json5("scouting/multicast/enabled", "false"); c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([ep]))
    if LL:
        c.insert_json5("transport/unicast/lowlatency", "true"); c.insert_json5("transport/unicast/qos/enabled", "false")
    for k, v in EXTRA.items(): c.insert_json5(k, json.dumps(v))
    if os.environ.get("HUB") == "router": c.insert_json5("mode", "\"router\"")
    hub = zenoh.open(c)
    n = 5
    ps = [subprocess.Popen([PY, "-c", child, ep, str(i), str(n), "1" if LL else "0", json.dumps(EXTRA)], stdout=subprocess.PIPE, text=True) for i in range(n)]
    outs = [p.communicate(timeout=30)[0].strip() for p in ps]
    full = all(o.split()[1] == str(n) for o in outs if o)
    ok += full
    print("trial", trial, "all saw all" if full else "STALL", outs, flush=True)
    hub.close()
print("ok", ok)
