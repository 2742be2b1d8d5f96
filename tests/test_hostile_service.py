"""Hostile but fair requests to the planner service (issue 18): each a 4xx with {"error": ...},
no 500 with exception text, no traceback per disconnect, bounded waits, and /v1/health still
answering afterwards. Fuzzed bodies use hypothesis."""
from __future__ import annotations

import base64
import http.client
import json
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
    for s in socks:  # the server drops each after its 1 s read timeout
        assert s.recv(1) == b""
        s.close()
    assert time.perf_counter() - t < 10
    assert healthy(addr)
    err = capfd.readouterr().err
    assert "Traceback" not in err


def test_connection_cap_answers_503_then_recovers(service):
    server = _serve(service, max_connections=3, read_timeout=1.0)
    try:
        idle = [socket.create_connection(server.server_address, timeout=10) for _ in range(3)]
        time.sleep(0.2)
        status, doc = call(server.server_address, "GET", "/v1/health")
        assert status == 503 and "too many" in doc["error"]
        for s in idle:
            s.close()
        time.sleep(1.5)
        assert healthy(server.server_address)
    finally:
        server.shutdown()
        server.server_close()


class _Failing:
    """A service whose handler fails inside: the 500 must not carry the exception's text."""

    def handle(self, body):
        raise RuntimeError("secret path /home/someone/.ssh/id_rsa")


def test_500_does_not_echo_exception_text(capfd):
    server = _serve(_Failing())
    try:
        status, doc = call(server.server_address, "POST", "/v1/grasps", {})
        assert status == 500 and "secret" not in doc["error"] and "reference" in doc["error"]
        assert "secret" in capfd.readouterr().err  # the server's log keeps the details
        assert healthy(server.server_address)
    finally:
        server.shutdown()
        server.server_close()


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
