"""Multi-process runs over tcp/127.0.0.1: a sim process, a mission process and raw zenoh clients.

The raw clients import only ``zenoh`` and ``json``: they check the wire format that outside clients rely on
(DESIGN.md's key expressions and message fields), not this project's Python classes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from server import bus
from server.cli import spawn_sim, stop_process
from server.client import Client

pytestmark = pytest.mark.e2e
REPO = Path(__file__).resolve().parents[2]
PY = sys.executable


RAW_CLIENT = textwrap.dedent(r'''
    import json, sys, threading, time, zenoh
    ep, robot, mode = sys.argv[1], sys.argv[2], sys.argv[3]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    states, events = [], []
    with zenoh.open(conf) as s:
        s.declare_subscriber(f"quadmanip/{robot}/state", lambda x: states.append(x.payload.to_bytes()))
        s.declare_subscriber(f"quadmanip/{robot}/events", lambda x: events.append(x.payload.to_bytes()))
        t0 = time.monotonic()
        while not states and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        if mode == "garbage":
            bad = [("keypoints", b"{not json"), ("keypoints", b'{"base": [{"t": 1, "position": [0, 0, 5], "quaternion": [1, 0, 0, 0]}]}'),
                   ("keypoints", b'{"base": [{"t": -1, "position": [0, 0, 0.4], "quaternion": [1, 0, 0, 0]}]}'),
                   ("keypoints", b'{"base": [{"t": 1, "position": [0, 0, 0.4], "quaternion": [0, 0, 0, 0]}]}'),
                   ("gripper", b'{"action": "crush"}'), ("sim", b'{"action": "step", "n": -5}'), ("estop", b"\x00\x01")]
            for kind, payload in bad:
                s.put(f"quadmanip/{robot}/cmd/{kind}", payload)
            t0 = time.monotonic()
            while sum(1 for e in events if json.loads(e)["level"] == "error") < len(bad) and time.monotonic() - t0 < 15:
                time.sleep(0.02)
            n0 = len(states)
            time.sleep(0.5)
            last = json.loads(states[-1])
            print(json.dumps({"errors": [json.loads(e) for e in events if json.loads(e)["level"] == "error"],
                              "state_keys": sorted(last), "base": last["base"], "t": last["t"],
                              "new_states": len(states) - n0}))
        elif mode == "operator":
            tok = s.liveliness().declare_token(f"quadmanip/{robot}/alive/operator/raw-op")
            time.sleep(0.5)
            last = json.loads(states[-1])
            x, y, z = last["base"]["position"]
            cmd = {"base": [{"t": 4.0, "position": [x, y, z - 0.05], "quaternion": [1, 0, 0, 0]}], "mode": "decoupled",
                   "start": "now"}
            s.put(f"quadmanip/{robot}/cmd/keypoints", json.dumps(cmd).encode())
            print("sent", flush=True)
            time.sleep(60)  # killed by the test
''')


def raw_client(ep: str, robot: str, mode: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", RAW_CLIENT, ep, robot, mode], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_sim(c: Client, timeout: float = 60.0) -> bus.Status:
    return c.wait_for_sim(timeout=timeout)


def test_sim_mission_and_raw_clients_in_separate_processes(tmp_path):
    ep = bus.free_endpoint()
    sim = spawn_sim(ep, robot="aliengo")
    try:
        with Client(connect=[ep], role=None) as watch:
            wait_sim(watch)
            # 1. a raw zenoh client: malformed commands all refused with error events; states keep coming
            r = raw_client(ep, "aliengo", "garbage")
            out, err = r.communicate(timeout=60)
            assert r.returncode == 0, err
            res = json.loads(out.strip().splitlines()[-1])
            assert len(res["errors"]) == 7 and all(e["what"].startswith("refused") and e["detail"] for e in res["errors"])
            assert {"t", "base", "gripper", "door_angle", "handle_angle", "q", "v", "mode"} <= set(res["state_keys"])
            assert set(res["base"]) == {"position", "quaternion"} and len(res["base"]["quaternion"]) == 4
            assert res["new_states"] > 0
            # the unreadable e-stop command engaged the e-stop (fail-safe): clear it and start again standing
            watch.wait_until("mode == 'estop'", timeout=10)
            watch.estop(clear=True)
            watch.sim("reset")
            watch.wait_until("mode == 'stand' and t < 1.0 and abs(base.position[2] - 0.38) < 0.03", timeout=30)
            # 2. a mission process against the running sim
            report = tmp_path / "squat.json"
            m = subprocess.run([PY, "-m", "server.cli", "mission", "squat", "--connect", ep, "--report", str(report)],
                               cwd=REPO, capture_output=True, text=True, timeout=240)
            rep = json.loads(report.read_text())
            assert m.returncode == 0, (rep.get("failure"), m.stderr[-2000:])
            assert rep["success"] and rep["min_base_height_m"] < 0.35 and not rep["fell"]
            assert "mission succeeded" in m.stderr
            # 3. an operator process that dies (SIGKILL) while its plan executes: the sim holds the pose
            op = raw_client(ep, "aliengo", "operator")
            assert op.stdout.readline().strip() == "sent"
            watch.wait_until("mode == 'track'", timeout=30)
            op.kill()
            op.communicate()
            s = watch.wait_until("mode == 'hold'", timeout=30)
            ev = watch.wait_event(lambda e: "operator lost" in e.what, since=0, timeout=5)
            assert "raw-op" in ev.detail and s.mode == "hold"
            st = watch.status()
            assert st.refused_commands == 7 and st.robot == "aliengo"
    finally:
        out, err = stop_process(sim, 10.0)
    assert sim.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["steps"] > 0 and summary["refused_commands"] == 7


def test_two_sim_processes_with_different_robot_names_do_not_cross_talk():
    ep_a, ep_b = bus.free_endpoint(), bus.free_endpoint()
    a = spawn_sim(ep_a, "--controller", "joint-hold", robot="alpha")
    b = spawn_sim(ep_b, "--controller", "joint-hold", robot="beta", connect=ep_a)
    try:
        with Client("alpha", connect=[ep_b], role=None) as ca, Client("beta", connect=[ep_b], role=None) as cb:
            wait_sim(ca)
            wait_sim(cb)
            ca.estop()
            ca.publish_raw("keypoints", b"junk")
            ca.wait_until("mode == 'estop'", timeout=20)
            time.sleep(0.5)
            sa, sb = ca.status(), cb.status()
            assert (sa.mode, sa.refused_commands) == ("estop", 1)
            assert (sb.mode, sb.refused_commands, sb.estop) == ("stand", 0, False)
            assert cb.wait_state().mode == "stand" and not cb.events("error")
    finally:
        stop_process(a, 10.0)
        stop_process(b, 10.0)
