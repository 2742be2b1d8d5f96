"""Hostile but fair requests to the planner service (issue 18): each a 4xx with {"error": ...},
no 500 with exception text, no traceback per disconnect, bounded waits, and /v1/health still
answering afterwards. Fuzzed bodies use hypothesis."""
from __future__ import annotations

import base64
import http.client
import json
import select
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mrgpd.config import load_config
from mrgpd.service import GraspService, RequestError, make_server

from test_hostile_cli import NON_RIGID, png_header_only

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


def _cfg():
    cfg = load_config(None, ["segmentation.kind=geometric", "scoring.kind=antipodal", "candidates.num_samples=60",
                             "runtime.threads=1"])
    return cfg


def _serve(service, **kw):
    server = make_server(service, "127.0.0.1", 0, **kw)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@pytest.fixture(scope="module")
def service():
    return GraspService(_cfg())


@pytest.fixture(scope="module")
def addr(service):
    server = _serve(service, read_timeout=1.0)
    yield server.server_address
    server.shutdown()
    server.server_close()


def call(addr, method, path, body=None, headers=None, timeout=60):
    conn = http.client.HTTPConnection(*addr, timeout=timeout)
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    h = {"Content-Type": "application/json"} if data is not None else {}
    h.update(headers or {})
    conn.request(method, path, body=data, headers=h)
    r = conn.getresponse()
    raw = r.read()
    conn.close()
    return r.status, (json.loads(raw) if raw else None)


def healthy(addr) -> bool:
    return call(addr, "GET", "/v1/health") == (200, {"status": "ok"})


from test_service import scene_body  # the shipped scene as a request body


def cloud_points() -> list:
    rng = np.random.default_rng(0)
    return rng.uniform([-0.15, -0.1, 0.5], [0.15, 0.1, 0.7], (3000, 3)).tolist()


def camera_with(**fields):
    cam = json.loads((FIXTURE / "camera.json").read_text())
    cam.update(fields)
    return cam


HOSTILE = {
    **{f"points+T {k}": ({"points": "CLOUD", "T_world_camera": m.tolist()}, "T_world_camera", "rigid")
       for k, m in NON_RIGID.items()},
    "points+T abc": ({"points": "CLOUD", "T_world_camera": "abc"}, "T_world_camera", "4x4"),
    "points+T nan": ({"points": "CLOUD", "T_world_camera": [[float("nan")] * 4] * 4}, "T_world_camera", "NaN"),
    "camera T abc": ("SCENE", {"camera": camera_with(T_world_camera="abc")}, "T_world_camera"),
    "camera T scale": ("SCENE", {"camera": camera_with(T_world_camera=NON_RIGID["scale 1.5"].tolist())}, "rigid"),
    "fx true": ("SCENE", {"camera": camera_with(fx=True)}, "fx"),
    "fx string": ("SCENE", {"camera": camera_with(fx="540")}, "fx"),
    "all-NaN points": ({"points": [[float("nan")] * 3] * 50}, "points", "NaN"),
    "points in mm": ({"points": "CLOUD_MM"}, "points", "millimetres"),
    "points bools": ({"points": [[True, 0.1, 0.5]] * 50}, "points", "true/false"),
    "target ''": ({"points": "CLOUD", "target": ""}, "target", "class"),
    "target []": ({"points": "CLOUD", "target": []}, "target", "class"),
    "huge color png": ("SCENE", {"color_png": base64.b64encode(png_header_only(20000, 15000, 8, 2)).decode()},
                       "max_image_pixels"),
    "huge depth png": ("SCENE", {"depth_png": base64.b64encode(png_header_only(20000, 15000)).decode()},
                       "20000x15000"),
    "not a png": ("SCENE", {"depth_png": base64.b64encode(b"GIF89a....").decode()}, "not a PNG"),
}


def _body(spec):
    first, second, *_ = spec
    if first == "SCENE":
        return scene_body(**second)
    body = dict(first)
    if body.get("points") == "CLOUD":
        body["points"] = cloud_points()
    elif body.get("points") == "CLOUD_MM":
        body["points"] = (np.array(cloud_points()) * 1000).tolist()
    return body


@pytest.mark.parametrize("case", list(HOSTILE), ids=list(HOSTILE))
def test_hostile_request_gets_422(addr, case):
    spec = HOSTILE[case]
    words = spec[1:] if spec[0] != "SCENE" else spec[2:]
    t = time.perf_counter()
    status, doc = call(addr, "POST", "/v1/grasps", _body(spec))
    assert status == 422, doc
    assert isinstance(doc["error"], str) and "\n" not in doc["error"]
    for w in words:
        assert w in doc["error"], doc["error"]
    assert time.perf_counter() - t < 20
    assert healthy(addr)


def test_deeply_nested_json_is_400(addr):
    status, doc = call(addr, "POST", "/v1/grasps", b"[" * 100000 + b"]" * 100000)
    assert status == 400 and "nested" in doc["error"]
    assert healthy(addr)


def test_head_health(addr):
    conn = http.client.HTTPConnection(*addr, timeout=10)
    conn.request("HEAD", "/v1/health")
    r = conn.getresponse()
    assert r.status == 200 and r.read() == b""
    conn.close()


def test_half_sent_requests_time_out_without_tracebacks(addr, capfd):
    socks = []
    for i in range(20):  # headers promise a body that never comes; some close early
        s = socket.create_connection(addr, timeout=10)
        s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1000\r\n\r\n{\"points\": ")
        if i % 2:
            s.close()
        else:
            socks.append(s)
    assert healthy(addr)
    t = time.perf_counter()
    for s in socks:  # the server drops each after its 1 s read timeout, or (beyond the queue) answers 503 at once
        first = s.recv(65536)
        assert first == b"" or first.startswith(b"HTTP/1.0 503 ") and b"busy" in first
        while first:
            first = s.recv(65536)
        s.close()
    assert time.perf_counter() - t < 10
    assert healthy(addr)
    err = capfd.readouterr().err
    assert "Traceback" not in err


def test_connection_cap_drops_the_longest_idle_then_answers_503_when_all_are_busy(service):
    """All connections open and idle: a new one takes the place of the one idle longest. All with
    a request in progress (here: bodies still coming): a 503 with Retry-After, then recovery."""
    server = _serve(service, max_connections=3, read_timeout=5.0)
    try:
        idle = [socket.create_connection(server.server_address, timeout=10) for _ in range(3)]
        wait_until(lambda: len(server._open) == 3)
        assert healthy(server.server_address)
        assert idle[0].recv(1) == b""  # the oldest was dropped for it
        for s in idle:
            s.close()
        wait_until(lambda: not server._open)
        uploads = [post_head(server.server_address, 100) for _ in range(3)]
        wait_until(lambda: len(server._open) == 3 and all(t is None for t in list(server._open.values())))
        conn = http.client.HTTPConnection(*server.server_address, timeout=10)
        conn.request("GET", "/v1/health")
        r = conn.getresponse()
        assert r.status == 503 and int(r.getheader("Retry-After")) >= 1 and "too many" in json.loads(r.read())["error"]
        conn.close()
        for s in uploads:
            s.close()
        wait_until(lambda: not server._open)
        assert healthy(server.server_address)
    finally:
        server.shutdown()
        server.server_close()


def wait_until(cond, timeout: float = 10.0) -> None:
    """Poll `cond()` until it holds (the server's threads run in their own time, slower under
    load); a test fails on its own assertion if it never does."""
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)


def post_head(addr, length, extra: bytes = b"") -> socket.socket:
    """A socket that has sent a POST's head promising `length` bytes of body, and none of it."""
    s = socket.create_connection(addr, timeout=10)
    s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Content-Length: %d\r\n%s\r\n" % (length, extra))
    return s


def reply(sock) -> tuple[int, dict, dict]:
    """Status, headers and JSON body of the reply on `sock`."""
    r = http.client.HTTPResponse(sock)
    r.begin()
    raw = r.read()
    return r.status, dict(r.getheaders()), (json.loads(raw) if raw else None)


class _Failing(GraspService):
    """A service whose run fails inside: the 500 must not carry the exception's text."""

    def __init__(self):
        super().__init__(_cfg(), pipeline=object())

    def run(self, req):
        raise RuntimeError("secret path /home/someone/.ssh/id_rsa")


def test_500_does_not_echo_exception_text(capfd):
    server = _serve(_Failing())
    try:
        status, doc = call(server.server_address, "POST", "/v1/grasps", {"points": cloud_points()})
        assert status == 500 and "secret" not in doc["error"] and "reference" in doc["error"]
        assert "secret" in capfd.readouterr().err  # the server's log keeps the details
        assert healthy(server.server_address)
    finally:
        server.shutdown()
        server.server_close()


# ---- issue 33: admission before the body, deadlines, every method in JSON -------------------

def _trickle(socks: dict, addr, reconnect: bool, dropped: list) -> None:
    """One step for each trickling socket: a byte of its request head (or, after a full head, of
    its body); a socket the server closed is noted in `dropped` (seconds it lasted) and, with
    `reconnect`, replaced, as a slowloris client would."""
    for s, (k, t0) in list(socks.items()):
        try:
            readable, _, _ = select.select([s], [], [], 0)
            gone = bool(readable) and s.recv(4096) == b""
            if not gone:
                s.send(b" " if k == "body" else b"X")
        except OSError:
            gone = True
        if gone:
            dropped.append(time.perf_counter() - t0)
            s.close()
            del socks[s]
            if reconnect:
                _open_trickler(socks, addr, k)


def _open_trickler(socks: dict, addr, kind: str) -> None:
    s = post_head(addr, 1000) if kind == "body" else socket.create_connection(addr, timeout=10)
    if kind == "head":
        s.sendall(b"GET /v1/health HTTP/1.1\\r\\nHost: x\\r\\nX-Slow: ")
    socks[s] = (kind, time.perf_counter())


def _health_s(addr) -> float:
    t = time.perf_counter()
    assert call(addr, "GET", "/v1/health", timeout=5) == (200, {"status": "ok"})
    return time.perf_counter() - t


def test_trickling_heads_and_bodies_are_dropped_at_their_deadlines(service):
    """16 clients each sending a byte every 0.1 s (never silent for the 1 s read timeout): those
    trickling a request head are dropped at the head deadline, those trickling a body at the body
    deadline, and health answers within 1 s throughout."""
    roomy = GraspService(service.cfg, pipeline=service.pipeline, max_waiting=16)  # all 8 uploads admitted
    server = _serve(roomy, read_timeout=1.0, head_timeout=1.5, body_timeout=1.0)
    addr = server.server_address
    socks, dropped = {}, []
    try:
        for i in range(16):
            _open_trickler(socks, addr, "body" if i % 2 else "head")
        worst, t = 0.0, time.perf_counter()
        while socks and time.perf_counter() - t < 8:
            _trickle(socks, addr, False, dropped)
            worst = max(worst, _health_s(addr))
            time.sleep(0.1)
        assert not socks and len(dropped) == 16
        # Deadlines of 1-1.5 s: dropped by 4 s and health never held near them, with room for a
        # loaded test machine (the 1 s figure is measured by scripts/load_service.py, not timed here).
        assert max(dropped) < 4.0 and worst < 3.0, (dropped, worst)
        assert roomy._admitted == 0 and roomy._body_bytes == 0
    finally:
        for s in socks:
            s.close()
        server.shutdown()
        server.server_close()


def test_health_answers_under_as_many_trickling_clients_as_connections(service):
    """max_connections trickling clients that reconnect when dropped (a slowloris attack at the
    connection cap): every health request is answered 200 within 1 s."""
    server = _serve(service, max_connections=16, read_timeout=5.0, head_timeout=5.0, body_timeout=5.0)
    addr = server.server_address
    socks, dropped = {}, []
    try:
        for i in range(16):
            _open_trickler(socks, addr, "body" if i % 4 == 0 else "head")
        wait_until(lambda: len(server._open) >= 12)
        times, t = [], time.perf_counter()
        while time.perf_counter() - t < 2:
            _trickle(socks, addr, True, dropped)
            times.append(_health_s(addr))
            time.sleep(0.05)
        assert len(times) > 5 and max(times) < 3.0, max(times)  # never held for a trickler's 5 s deadline
        assert dropped  # health took the places of tricklers
    finally:
        for s in socks:
            s.close()
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("method, path, status, allow", [
    ("PATCH", "/v1/grasps", 405, "POST"), ("OPTIONS", "/v1/grasps", 405, "POST"),
    ("DELETE", "/v1/grasps", 405, "POST"), ("PUT", "/v1/grasps", 405, "POST"),
    ("GET", "/v1/grasps", 405, "POST"), ("BREW", "/v1/grasps", 405, "POST"),
    ("POST", "/v1/health", 405, "GET, HEAD"), ("OPTIONS", "/openapi.json", 405, "GET, HEAD"),
    ("PATCH", "/v2/nothing", 404, None), ("OPTIONS", "*", 404, None),
])
def test_every_method_is_answered_in_json(addr, method, path, status, allow):
    conn = http.client.HTTPConnection(*addr, timeout=10)
    conn.request(method, path, body=b"{}", headers={"Content-Type": "application/json"})
    r = conn.getresponse()
    doc = json.loads(r.read())
    conn.close()
    assert r.status == status and r.getheader("Content-Type") == "application/json"
    assert r.getheader("Allow") == allow and isinstance(doc["error"], str)
    assert (method in doc["error"]) if status == 405 else (path in doc["error"])
    assert healthy(addr)


def test_a_malformed_request_line_is_answered_in_json(addr):
    s = socket.create_connection(addr, timeout=10)
    s.sendall(b"GET /v1/health HTTP/9.x\r\n\r\n")
    status, headers, doc = reply(s)
    s.close()
    assert status == 400 and headers["Content-Type"] == "application/json" and "version" in doc["error"]


@pytest.mark.parametrize("length, status", [
    ("-1", 400), ("ten", 400), ("+5", 400), ("1e3", 400), ("12 13", 400), ("", 400), ("\u00b2", 400),
    ("9" * 5000, 413), ("33554433", 413),
])
def test_content_length_is_checked_before_the_body(addr, length, status):
    s = socket.create_connection(addr, timeout=10)
    s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
              + length.encode("latin-1") + b"\r\n\r\n")  # and no body: the answer must not wait for one
    got, _, doc = reply(s)
    s.close()
    assert got == status and ("Content-Length" if status == 400 else "33554432") in doc["error"]
    assert healthy(addr)


def test_two_different_content_lengths_and_chunked_bodies_are_refused(addr):
    for extra, status in ((b"Content-Length: 3\r\n", 400), (b"Transfer-Encoding: chunked\r\n", 411)):
        s = post_head(addr, 2, extra)
        got, _, doc = reply(s)
        s.close()
        assert got == status and "Content-Length" in doc["error"]


def test_a_body_over_the_limit_is_answered_413_from_its_head(addr):
    """Only the headers are sent: the 413 comes without the server waiting for the 40 MiB."""
    s = post_head(addr, 40 << 20)
    t = time.perf_counter()
    got, _, doc = reply(s)
    s.close()
    assert got == 413 and "33554432" in doc["error"] and time.perf_counter() - t < 1.0


def test_admission_is_decided_before_the_body_is_read(service):
    """A body budget of 10,000 bytes in flight and one waiting place: an upload holding 8,000
    bytes makes the next 8,000-byte one a 503 with Retry-After from its head alone; uploads still
    sending their bodies (tricklers) hold bytes of the budget but no place in the queue, which
    only requests read and checked take: the third of those is a 503 while a plan runs; health
    and the OpenAPI document answer meanwhile; once the uploads end, the budget is free again."""
    small = GraspService(service.cfg, pipeline=service.pipeline, max_waiting=1, max_body_bytes_in_flight=10_000)
    server = _serve(small, read_timeout=5.0)
    addr = server.server_address
    body = json.dumps({"points": [[round(v, 3) for v in p] for p in cloud_points()[:20]]}).encode()
    assert len(body) < 1000
    try:
        first = post_head(addr, 8000)
        wait_until(lambda: small._body_bytes == 8000)
        second = post_head(addr, 8000)
        got, headers, doc = reply(second)
        second.close()
        assert got == 503 and int(headers["Retry-After"]) >= 1 and "budget of 10000" in doc["error"]
        tricklers = [post_head(addr, 100) for _ in range(3)]  # fit the budget; bodies never sent
        wait_until(lambda: small._body_bytes == 8300)
        assert small._admitted == 0  # no queue place held by a body still coming
        answers: list = []
        with small.lock:  # as if a plan were running
            waiting = [threading.Thread(target=lambda: answers.append(call(addr, "POST", "/v1/grasps", body)))
                       for _ in range(2)]
            for w in waiting:
                w.start()
            wait_until(lambda: small._admitted == 2)  # read and checked: one at the lock, one waiting
            got, doc = call(addr, "POST", "/v1/grasps", body)
            assert got == 503 and "2 requests" in doc["error"]
            t = time.perf_counter()
            assert healthy(addr) and call(addr, "GET", "/openapi.json")[0] == 200
            assert time.perf_counter() - t < 5.0  # answered at all while the lock is held: never behind it
        for w in waiting:
            w.join(60)
        assert len(answers) == 2 and all(status != 503 for status, _ in answers)
        first.close()
        for t in tricklers:
            t.close()
        wait_until(lambda: small._body_bytes == 0 and small._admitted == 0)
        status, doc = call(addr, "POST", "/v1/grasps", b" " * 800)
        assert status == 400 and "JSON" in doc["error"]  # admitted and read this time
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize("points, words", [
    ([["1", "2", "3"]] * 50, "strings"),
    ([[0.1, 0.0, 0.6]] * 49 + [["0.1", 0.0, 0.6]], "strings"),
    ([[0.1, None, 0.6]] * 50, "null"),
    ([[[0.1], 0.0, 0.6]] * 50, "arrays"),
])
def test_points_must_be_json_numbers(addr, points, words):
    status, doc = call(addr, "POST", "/v1/grasps", {"points": points})
    assert status == 422 and "field 'points'" in doc["error"] and words in doc["error"]


@pytest.mark.parametrize("body, where", [
    (b'{"points": [[' + b"1" * 5000 + b', 0, 0.6]]}', "field 'points'"),
    (b'{"points": [[-' + b"9" * 400 + b', 0, 0.6]]}', "field 'points'"),
    (b'{"points": [[0, 0, 0.6]], "workspace": [' + b"1" * 310 + b', 0, 0, 1, 1, 1]}', "field 'workspace'"),
    (b'[' + b"7" * 4301 + b']', "body"),
])
def test_an_integer_no_float_holds_is_400(addr, body, where):
    status, doc = call(addr, "POST", "/v1/grasps", body)
    assert status == 400 and where in doc["error"] and "digits" in doc["error"]
    assert healthy(addr)


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9), st.floats(allow_nan=True),
                      st.text(max_size=8))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c,
                                                                                          max_size=4), max_leaves=16)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(body=st.dictionaries(st.sampled_from(["points", "T_world_camera", "target", "frame", "all", "color_png",
                                             "depth_png", "camera"]), json_value, max_size=5))
def test_fuzz_request_bodies_get_4xx_or_200(service, body):
    try:
        doc = service.handle(body)
    except RequestError as e:
        assert 400 <= e.status < 500 and "\n" not in str(e)
        return
    assert "grasps" in doc
