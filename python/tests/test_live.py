"""The live view, end to end: a real `tightloop run --foxglove` served to a real WebSocket
client speaking Foxglove's protocol (foxglove.sdk.v1: JSON text frames for the server's
info and its channels, binary frames for the messages)."""

import asyncio
import json
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import websockets

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def connect(url: str, until: float):
    """The server is up once the run has prepared: try until `until`."""
    while True:
        try:
            return await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
        except (OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > until:
                raise
            await asyncio.sleep(0.05)


async def watch_states(url: str, seconds: float):
    """Topics advertised, and the k of every state message received in `seconds` after the
    first one."""
    ws = await connect(url, time.monotonic() + 30)
    topics, state_channel, ks, cycles = {}, None, [], []
    async with ws:
        assert ws.subprotocol == "foxglove.sdk.v1", ws.subprotocol
        deadline = time.monotonic() + 30
        while state_channel is None:
            message = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(message, str):
                op = json.loads(message)
                if op.get("op") == "advertise":
                    for c in op["channels"]:
                        topics[c["topic"]] = c
                    state_channel = topics.get("/state")
        subscriptions = [{"id": 7, "channelId": state_channel["id"]}, {"id": 8, "channelId": topics["/cycle"]["id"]}]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        first = None
        while first is None or time.monotonic() - first < seconds:
            message = await asyncio.wait_for(ws.recv(), timeout=10)
            if isinstance(message, bytes) and message[0] == 0x01:
                subscription, _log_time = struct.unpack_from("<IQ", message, 1)
                body = json.loads(message[13:])
                if subscription == 7:
                    ks.append(body["k"])
                    first = first or time.monotonic()
                else:
                    assert subscription == 8, subscription
                    cycles.append(body)
    return topics, ks, cycles


def patient_default(tmp_path: Path, *replacements) -> Path:
    """The default scenario with a trip rule the host's stalls cannot meet (these tests are of
    the live view, not of the trip), and `replacements` (old, new) applied."""
    text = (ROOT / "config" / "scenarios" / "default.toml").read_text()
    for old, new in [("trip_after_misses = 20", "trip_after_misses = 1000"), *replacements]:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


def test_a_live_run_is_served_on_foxglove_protocol_to_a_real_websocket_client(tmp_path):
    port = free_port()
    scenario = patient_default(tmp_path)
    run = subprocess.Popen(
        [str(Path(sys.executable).parent / "tightloop"), "run", "--scenario", str(scenario), "--duration", "6", "--quiet",
         "--prefix", f"tl-py-{os.getpid()}-live", "--foxglove", f"127.0.0.1:{port}", "--out", str(tmp_path / "run")],
        stdout=open(tmp_path / "supervisor.out", "w"),
        stderr=open(tmp_path / "supervisor.err", "w"),
    )
    try:
        topics, ks, cycles = asyncio.run(watch_states(f"ws://127.0.0.1:{port}", 2.0))
    finally:
        assert run.wait(timeout=120) in (0, 2), (tmp_path / "supervisor.err").read_text()
    # The recording's topics, with their schemas, plus the live ones.
    for topic in ["/state", "/torque", "/telemetry", "/host", "/events", "/status", "/deadline", "/cycle"]:
        assert topic in topics, sorted(topics)
    state = topics["/state"]
    assert state["encoding"] == "json" and state["schemaEncoding"] == "jsonschema", state
    assert "tau_applied" in json.loads(state["schema"])["properties"], state["schema"]
    # 2 s of a 1 kHz run: far more than 100 states, in order.
    assert len(ks) >= 100, len(ks)
    assert all(b > a for a, b in zip(ks, ks[1:])), ks[:20]
    # Each answered cycle's tracking error (small: the loop tracks) and the plant's jitter.
    assert len(cycles) >= 100, len(cycles)
    assert all(len(c["e"]) == 2 and all(abs(x) < 0.05 for x in c["e"]) for c in cycles), cycles[:5]
    assert all(isinstance(c["jitter_ns"], int) for c in cycles), cycles[:5]
    # The client came and went; the run still has its whole record.
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["cycles"] == 6000, report["cycles"]
    assert report["lost_samples"] == 0, report["lost_samples"]
    events = (tmp_path / "run" / "events.jsonl").read_text()
    assert '"foxglove"' in events and f"ws://127.0.0.1:{port}" in events


def test_the_terminal_shows_one_block_redrawn_in_place_in_a_pseudo_terminal(tmp_path):
    import pty
    import re
    import select

    # 3 s with the case switched at 1.5 s, a trip rule the host's stalls cannot meet, and a
    # 10 ms stop of the controller at 1 s: misses that the block must count.
    patient_default(tmp_path, ("duration_s = 10.0", "duration_s = 3.0"), ("at_s = 5.0", "at_s = 1.5"))
    master, slave = pty.openpty()
    run = subprocess.Popen(
        [str(Path(sys.executable).parent / "tightloop"), "run", "--scenario", str(tmp_path / "scenario.toml"),
         "--drill", "stop-controller@1:10",
         "--prefix", f"tl-py-{os.getpid()}-pty", "--out", str(tmp_path / "run")],
        stdin=slave, stdout=slave, stderr=slave,
    )
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:
                break  # the last process on the terminal closed it
            if not data:
                break
            chunks.append(data)
        elif run.poll() is not None:
            break
    os.close(master)
    assert run.wait(timeout=60) in (0, 2)
    text = b"".join(chunks).decode("utf-8", "replace")
    # Redrawn in place: the cursor goes back up over the block each time, many times.
    redraws = re.findall(r"\x1b\[(\d+)F\x1b\[J", text)
    assert len(redraws) >= 10, text[-2000:]
    assert all(int(n) >= 5 for n in redraws), redraws
    # No scrolling log: the per-second misses stay in the logs. The drill, which an operator
    # must see as it happens, is said above the block: the only warnings on the terminal.
    assert '"event":"misses"' not in text, text[-3000:]
    warned = [line for line in text.splitlines() if "WARN" in line]
    assert warned and all('"event":"drill"' in line for line in warned), warned
    # The last drawing, with the run's counts (the block is left on screen).
    last = text[text.rfind("tightloop  "):]
    assert "cycle 3000 of 3000" in last, last
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert re.search(r"misses (\d+)", last), last
    # The case switch as it happened.
    assert re.search(r"case switches: 1→3 at k 1\d\d\d", last), last
    # A 10 ms stop at 1 kHz: the block saw misses, as the report did.
    assert report["deadline_misses"] > 0 and int(re.search(r"misses (\d+)", last).group(1)) > 0, last
    events = (tmp_path / "run" / "events.jsonl").read_text()
    assert '"event":"misses"' in events and '"event":"drill"' in events
