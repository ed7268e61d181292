"""Load on the viewer's server over loopback (the suite's test_server_holds_under_load, larger).

Opens IDLE idle connections, SLOW half-sent uploads and HALF half-sent heads, then sends REQUESTS
requests (every 4th a compute, the others /api/info) over CLIENTS client threads that retry a 503
after 0.1 s; reports the answers by status, the wall time, the server's counters, the threads it
used and its latency afterwards. Only 127.0.0.1; every loop is bounded.

Usage::

    python bench/viewer_load.py --requests 2000 --clients 100 --idle 2000 --slow 100

Writes bench/results/viewer_load.json.
"""

from __future__ import annotations

import argparse
import http.client
import json
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _fake_three(d: Path) -> Path:
    for rel in ("package.json", "build/three.module.js", "build/three.core.js", "examples/jsm/controls/OrbitControls.js"):
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_text("{}" if rel.endswith(".json") else "export {};\n")
    return d


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--idle", type=int, default=2000)
    parser.add_argument("--slow", type=int, default=100)
    parser.add_argument("--half", type=int, default=100)
    parser.add_argument("--workers", type=int, default=8)
    parser.add_argument("--read-timeout", type=float, default=2.0)
    args = parser.parse_args()
    import torch

    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.viz.viewer import ViewerApp, make_server
    from facefactor.workflow import train_run

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="facefactor-load-") as d:
        root = Path(d)
        store = synthesize(SynthConfig(preset="fw", source="procedural", ids=6, resolution=24), root / "store",
                           progress=lambda m: None)
        run = train_run("pca", store, root / "run", overrides=["latent=6"])
        app = ViewerApp([run], [store], n_directions=3)
        srv = make_server(app, "127.0.0.1", 0, three_dir=_fake_three(root / "three"), workers=args.workers,
                          read_timeout=args.read_timeout, idle_timeout=60.0)
        srv.start_background()
        threads0 = threading.active_count()
        socks = [socket.create_connection(("127.0.0.1", srv.port), timeout=10) for _ in range(args.idle)]
        for _ in range(args.slow):
            c = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
            c.sendall(f"POST /api/upload?run=0&name=s.obj HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
                      f"X-Facefactor-Token: {srv.token}\r\nContent-Length: 1000000\r\n\r\nv 0 0 0\n".encode())
            socks.append(c)
        for _ in range(args.half):
            c = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
            c.sendall(b"GET /api/info HTTP/1.1\r\nHost: 127.0")
            socks.append(c)
        server_threads = threading.active_count() - threads0
        body = json.dumps({"run": 0, "face": {"store": 0, "index": 1}}).encode()

        def request(i: int) -> list:
            got = []
            for _ in range(200):
                try:
                    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
                    if i % 4 == 0:
                        conn.request("POST", "/api/compute", body, {"Content-Type": "application/json",
                                                                    "X-Facefactor-Token": srv.token})
                    else:
                        conn.request("GET", "/api/info")
                    r = conn.getresponse()
                    r.read()
                    conn.close()
                    got.append(r.status)
                except OSError as err:
                    got.append(type(err).__name__)
                if got[-1] != 503:
                    break
                time.sleep(0.1)
            return got

        t0 = time.monotonic()
        with ThreadPoolExecutor(args.clients) as pool:
            answers = list(pool.map(request, range(args.requests)))
        wall = time.monotonic() - t0
        statuses = Counter(str(s) for a in answers for s in a)
        final = Counter(str(a[-1]) for a in answers)
        deadline = time.monotonic() + 3 * args.read_timeout + 5
        while srv.stats["timed_out"] < args.slow + args.half and time.monotonic() < deadline:
            time.sleep(0.1)
        t1 = time.monotonic()
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
        conn.request("GET", "/api/info")
        after_status = conn.getresponse().status
        latency = time.monotonic() - t1
        for c in socks:
            c.close()
        srv.shutdown()
        srv.server_close()
    doc = {"command": " ".join(sys.argv), "requests": args.requests, "clients": args.clients, "idle": args.idle,
           "slow_uploads": args.slow, "half_heads": args.half, "workers": args.workers,
           "answers_by_status": dict(statuses), "final_status": dict(final), "wall_s": round(wall, 2),
           "server_threads_while_connections_open": server_threads, "server_stats": dict(srv.stats),
           "after": {"status": after_status, "latency_ms": round(latency * 1000, 1)}}
    print(json.dumps(doc, indent=1))
    (ROOT / "bench" / "results" / "viewer_load.json").write_text(json.dumps(doc, indent=1) + "\n")
    ok = set(statuses) <= {"200", "503"} and set(final) == {"200"} and after_status == 200 and latency < 1.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
