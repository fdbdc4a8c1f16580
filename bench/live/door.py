#!/usr/bin/env python3
"""The live server's front door under attack (docs/recording.md, "Bounded at the door").

Runs `tightloop run --foxglove` for 8 s at 1 kHz, attacked and not, interleaved, and prints one
JSON line per run: the supervisor's peak RSS, the clients the door took, and the report's
counts. The attack: 200 clients within a second, 40 of them holding the header of a frame of
15 MiB - 1 B and 1 MiB of it, the rest shaking hands and subscribing to every topic, reading
nothing. Standard library only.

    python3 bench/live/door.py [--tightloop target/release/tightloop] [--rounds 3]
"""
import argparse, json, os, re, socket, struct, subprocess, tempfile, time

UPGRADE = (b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
           b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")


def masked(payload, opcode=1):
    n, mask = len(payload), b"\1\2\3\4"
    if n < 126:
        head = bytes([0x80 | opcode, 0x80 | n])
    elif n < 65536:
        head = bytes([0x80 | opcode, 0x80 | 126]) + struct.pack(">H", n)
    else:
        head = bytes([0x80 | opcode, 0x80 | 127]) + struct.pack(">Q", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def hwm_kib(pid):
    try:
        return int(re.search(r"VmHWM:\s+(\d+)", open(f"/proc/{pid}/status").read()).group(1))
    except (OSError, AttributeError):
        return 0


def attack(port, clients=200, partial=40):
    socks, taken = [], 0
    for i in range(clients):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=2)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.sendall(UPGRADE)
            if i < partial:
                s.sendall(bytes([0x82, 0xff]) + struct.pack(">Q", 15 * 2**20 - 1) + b"\1\2\3\4" + bytes(2**20))
            else:
                data, until = b"", time.time() + 1
                while b'"advertise"' not in data and time.time() < until:
                    d = s.recv(65536)
                    if not d:
                        break
                    data += d
                if data.startswith(b"HTTP/1.1 101"):
                    taken += 1
                    ids = [int(x) for x in re.findall(rb'"id":(\d+),"topic"', data)]
                    subs = [{"id": k + 1, "channelId": c} for k, c in enumerate(ids)]
                    s.sendall(masked(json.dumps({"op": "subscribe", "subscriptions": subs}).encode()))
            socks.append(s)
        except OSError:
            pass
    return socks, taken


def one(tightloop, port, attacked):
    out = tempfile.mkdtemp(prefix="door-")
    run = subprocess.Popen([tightloop, "run", "--foxglove", f"127.0.0.1:{port}", "--duration", "8", "--prefix",
                            "door", "--quiet", "--out", out], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(2.0)
    socks, taken = attack(port) if attacked else ([], 0)
    peak = 0
    while run.poll() is None:
        peak = max(peak, hwm_kib(run.pid))
        time.sleep(0.2)
    err = run.stderr.read().decode(errors="replace").splitlines()
    for s in socks:
        s.close()
    r = json.load(open(os.path.join(out, "report.json")))
    keys = ["verdict", "cycles", "answered_on_time", "answered_late", "unanswered", "skipped_cycles",
            "lost_cycles", "deadline_misses", "unexplained_misses"]
    return {"attacked": attacked, "clients_taken": taken, "peak_rss_mib": round(peak / 1024, 1),
            "door_lines": sum(1 for l in err if l.startswith("foxglove: dropped")),
            "log_lines": sum(1 for l in err if "ERROR" in l or "more log lines like this" in l),
            **{k: r.get(k) for k in keys}}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tightloop", default="target/release/tightloop")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--port", type=int, default=18765)
    a = p.parse_args()
    port = a.port
    for r in range(a.rounds):
        for attacked in ([True, False] if r % 2 == 0 else [False, True]):
            print(json.dumps(one(a.tightloop, port, attacked)), flush=True)
            port += 1


if __name__ == "__main__":
    main()
