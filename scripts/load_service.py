"""A bounded load test of the planner service, on loopback only.

Starts `mrgpd serve` on a free loopback port (a child process), then runs N client threads
for D seconds, each sending a mix of valid requests (the shipped scene, a point cloud) and
hostile ones (non-rigid poses, a PNG header claiming 20000x15000 pixels, deeply nested JSON,
garbage, a wrong content type, half-sent requests that hang up, all-NaN points). Reports
p50/p95 latency of the valid requests and of all, the count per status, the 5xx count, and
the server's peak resident memory (VmHWM of the server process). Exit status 1 on any 5xx,
or when the peak memory exceeds --max-rss-mib.

    python scripts/load_service.py --clients 4 --duration 60 [--set KEY=VALUE ...]

`--tricklers N` adds N slowloris clients (half trickling a request head, half a body, a byte
every --trickle-every seconds, each reconnecting when dropped) and a prober asking /v1/health
every 0.25 s; the report gives the health latencies (p50, p95, max) and the status of each, and
the exit status is 1 when any health answer is not 200 or takes over --max-health-s.

    python scripts/load_service.py --clients 1 --tricklers 64 --duration 60
"""
from __future__ import annotations

import argparse
import base64
import http.client
import json
import os
import random
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests" / "fixtures" / "scene_packed"


def png_header_only(width: int, height: int) -> bytes:
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096)) + chunk(b"IEND", b"")


def requests_mix() -> list[tuple[str, bool, bytes, dict]]:
    """(name, valid, body, extra headers)."""
    cam = json.loads((FIXTURE / "camera.json").read_text())
    scene = {"color_png": base64.b64encode((FIXTURE / "color.png").read_bytes()).decode(),
             "depth_png": base64.b64encode((FIXTURE / "depth.png").read_bytes()).decode(), "camera": cam}
    rng = np.random.default_rng(0)
    # A box of points on a plane 0.6 m from the camera, with a block on it.
    plane = np.c_[rng.uniform(-0.2, 0.2, (4000, 2)), np.full(4000, 0.6)]
    block = np.c_[rng.uniform(-0.03, 0.03, (800, 2)), rng.uniform(0.54, 0.6, 800)]
    cloud = np.r_[plane, block].round(5).tolist()
    j = lambda d: json.dumps(d).encode()  # noqa: E731
    shear = np.eye(4)
    shear[0, 1] = 0.3
    return [
        ("scene", True, j(scene), {}),
        ("cloud", True, j({"points": cloud}), {}),
        ("scale 1.5", False, j({"points": cloud, "T_world_camera": np.diag([1.5, 1.5, 1.5, 1]).tolist()}), {}),
        ("shear", False, j({"points": cloud, "T_world_camera": shear.tolist()}), {}),
        ("T abc", False, j({"points": cloud, "T_world_camera": "abc"}), {}),
        ("fx true", False, j(dict(scene, camera=dict(cam, fx=True))), {}),
        ("huge png", False, j(dict(scene, depth_png=base64.b64encode(png_header_only(20000, 15000)).decode())), {}),
        ("nested", False, b"[" * 50000 + b"]" * 50000, {}),
        ("garbage", False, os.urandom(2000), {}),
        ("nan points", False, j({"points": [[float("nan")] * 3] * 100}), {}),
        ("text/plain", False, b"{}", {"Content-Type": "text/plain"}),
    ]


class Stats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = {"valid": [], "all": []}
        self.status: dict[str, int] = {}
        self.errors: list[str] = []

    def add(self, valid: bool, status: str, seconds: float) -> None:
        with self.lock:
            self.status[status] = self.status.get(status, 0) + 1
            self.latency["all"].append(seconds)
            if valid:
                self.latency["valid"].append(seconds)


def one_request(port: int, body: bytes, headers: dict, timeout: float) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        h = {"Content-Type": "application/json"}
        h.update(headers)
        conn.request("POST", "/v1/grasps", body=body, headers=h)
        r = conn.getresponse()
        doc = json.loads(r.read() or b"{}")
        if r.status != 200 and not isinstance(doc.get("error"), str):
            raise RuntimeError(f"status {r.status} without an error message")
        return r.status
    finally:
        conn.close()


def half_sent(port: int) -> None:
    """Headers promising a body, a few bytes of it, then hang up."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 100000\r\n\r\n{\"points\": [[0.1, ")


def client(port: int, mix, stats: Stats, stop_at: float, seed: int, timeout: float) -> None:
    rnd = random.Random(seed)
    while time.time() < stop_at:
        if rnd.random() < 0.1:
            half_sent(port)
            stats.add(False, "half-sent", 0.0)
            continue
        name, valid, body, headers = rnd.choice(mix)
        t = time.perf_counter()
        try:
            status = str(one_request(port, body, headers, timeout))
        except Exception as e:  # a timeout or a dropped connection is a failure of the service
            status = f"client error {type(e).__name__}"
            with stats.lock:
                stats.errors.append(f"{name}: {e}")
        stats.add(valid, status, time.perf_counter() - t)


def trickler(port: int, body: bool, every: float, stop_at: float, drops: list) -> None:
    """A slowloris client: a request head (or, with `body`, a head promising 1,000 bytes and then
    the body) a byte every `every` seconds; dropped by the server, it connects again."""
    while time.time() < stop_at:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
                if body:
                    s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                              b"Content-Length: 1000\r\n\r\n")
                else:
                    s.sendall(b"GET /v1/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                while time.time() < stop_at:
                    time.sleep(every)
                    s.sendall(b" " if body else b"X")
        except OSError:
            drops.append(time.time())  # list.append is atomic: no lock
            time.sleep(0.05)


def health_prober(port: int, stop_at: float, out: list) -> None:
    """(seconds, status) of a /v1/health request every 0.25 s until `stop_at`."""
    while time.time() < stop_at:
        t = time.perf_counter()
        try:
            status = one_request_get(port, timeout=10)
        except OSError as e:
            status = f"client error {type(e).__name__}"
        out.append((time.perf_counter() - t, status))
        time.sleep(0.25)


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of load (at most 600)")
    ap.add_argument("--timeout", type=float, default=120.0, help="client timeout per request, seconds")
    ap.add_argument("--max-rss-mib", type=float, default=3072.0, help="fail when the server's peak RSS exceeds this")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="config overrides for the server (e.g. runtime.threads=1)")
    ap.add_argument("--json", default=None, help="also write the report here")
    ap.add_argument("--tricklers", type=int, default=0, help="slowloris clients beside the others (0..256)")
    ap.add_argument("--trickle-every", type=float, default=15.0, help="seconds between a trickler's bytes")
    ap.add_argument("--max-health-s", type=float, default=1.0, help="with --tricklers: fail when health takes longer")
    a = ap.parse_args()
    if not (1 <= a.clients <= 64) or not (0 < a.duration <= 600) or not (0 <= a.tricklers <= 256):
        ap.error("--clients must be 1..64, --tricklers 0..256 and --duration 0..600 s")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    argv = [sys.executable, "-m", "mrgpd.cli", "serve", "--host", "127.0.0.1", "--port", str(port)]
    for o in a.overrides:
        argv += ["--set", o]
    server = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = server.stdout.readline()
        if "listening" not in line:
            print(f"server did not start: {line}{server.stderr.read()}", file=sys.stderr)
            return 1
        rss_idle = peak_rss_mib(server.pid)
        mix = requests_mix()
        stats = Stats()
        stop_at = time.time() + a.duration
        threads = [threading.Thread(target=client, args=(port, mix, stats, stop_at, i, a.timeout))
                   for i in range(a.clients)]
        health_times: list = []
        drops: list = []
        if a.tricklers:
            threads += [threading.Thread(target=trickler, args=(port, i % 2 == 1, a.trickle_every, stop_at, drops),
                                         daemon=True) for i in range(a.tricklers)]
            threads.append(threading.Thread(target=health_prober, args=(port, stop_at, health_times)))
        t0 = time.time()
        for t in threads:
            t.start()
        for t in threads:
            t.join(a.duration + 60)
        wall = time.time() - t0
        health = one_request_get(port)
        peak = peak_rss_mib(server.pid)
    finally:
        server.terminate()
        try:
            _, err = server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            _, err = server.communicate()
    q = lambda v, p: round(float(np.percentile(v, p)), 3) if v else None  # noqa: E731
    five = sum(n for s, n in stats.status.items() if s.startswith("5"))
    report = {"clients": a.clients, "duration_s": round(wall, 1), "requests": len(stats.latency["all"]),
              "status": dict(sorted(stats.status.items())), "5xx": five, "client_errors": stats.errors[:10],
              "latency_valid_s": {"p50": q(stats.latency["valid"], 50), "p95": q(stats.latency["valid"], 95),
                                  "n": len(stats.latency["valid"])},
              "latency_all_s": {"p50": q(stats.latency["all"], 50), "p95": q(stats.latency["all"], 95)},
              "server_peak_rss_mib": round(peak, 1), "server_rss_after_start_mib": round(rss_idle, 1),
              "max_rss_mib": a.max_rss_mib, "health_after": health,
              "server_tracebacks": err.count("Traceback"), "load_average": list(os.getloadavg())}
    if a.tricklers:
        secs = [t for t, _ in health_times]
        report["tricklers"] = {"n": a.tricklers, "byte_every_s": a.trickle_every, "dropped_and_reconnected": len(drops),
                               "health_s": {"p50": q(secs, 50), "p95": q(secs, 95),
                                            "max": round(max(secs), 3) if secs else None, "n": len(secs)},
                               "health_status": {str(k): sum(1 for _, s in health_times if s == k)
                                                 for k in {s for _, s in health_times}}}
    print(json.dumps(report, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    ok = five == 0 and not stats.errors and peak <= a.max_rss_mib and health == 200
    if a.tricklers:
        ok = ok and bool(health_times) and all(s == 200 and t <= a.max_health_s for t, s in health_times)
    return 0 if ok else 1


def one_request_get(port: int, timeout: float = 30) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request("GET", "/v1/health")
        return conn.getresponse().status
    finally:
        conn.close()


if __name__ == "__main__":
    sys.exit(main())
