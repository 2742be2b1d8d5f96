"""The planner service answers valid requests, rejects bad ones with 4xx and keeps serving."""
import base64
import http.client
import json
import socket
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from mrgpd import io
from mrgpd.config import load_config, with_values
from mrgpd.service import MAX_BODY_BYTES, GraspService, make_server
from mrgpd.types import poses_from_json

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


@pytest.fixture(scope="module")
def url():
    cfg = load_config(None, ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=120"])
    # The oracle segmenter reads ground truth from the frame, which a request does not carry:
    # the geometric segmenter stands in for Mask R-CNN here (no class names, label "object").
    cfg = with_values(cfg, {"segmentation.kind": "geometric"})
    server = make_server(GraspService(cfg), "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def request(url, path, body=None, headers=None, method=None):
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    h = {"Content-Type": "application/json"} if data is not None else {}
    h.update(headers or {})
    req = urllib.request.Request(url + path, data=data, headers=h, method=method)
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def scene_body(**extra):
    body = {"color_png": base64.b64encode((FIXTURE / "color.png").read_bytes()).decode(),
            "depth_png": base64.b64encode((FIXTURE / "depth.png").read_bytes()).decode(),
            "camera": json.loads((FIXTURE / "camera.json").read_text())}
    body.update(extra)
    return body


def test_health_and_openapi(url):
    assert request(url, "/v1/health") == (200, {"status": "ok"})
    status, doc = request(url, "/openapi.json")
    assert status == 200 and "/v1/grasps" in doc["paths"]


def test_valid_scene_request(url):
    status, doc = request(url, "/v1/grasps", scene_body(frame="camera"))
    assert status == 200, doc
    assert doc["frame"] == "camera" and len(doc["grasps"]) >= 3
    assert {"instance_id", "label", "position", "quaternion_xyzw", "width", "score"} <= set(doc["grasps"][0])


def test_a_stated_table_height_calibrates_the_depth_unless_withheld(url):
    """The shipped scene's camera.json with the simulator's table height added: the answer says
    what was measured; `table_prior: false` withholds it; a bad value is a 422 naming it."""
    camera = dict(json.loads((FIXTURE / "camera.json").read_text()), table_height=0.0)
    status, doc = request(url, "/v1/grasps", scene_body(camera=camera))
    assert status == 200, doc
    scale = doc["depth_scale"]
    assert scale["applied"] and scale["source"] == "scene" and scale["table_height"] == 0.0
    assert 0.9 < scale["estimate"] < 1.1 and scale["inliers"] > 1000 and scale["residual_m"] < 0.005
    g = doc["grasps"][0]
    assert {"depth_tolerant", "pregrasp", "approach_distance"} <= set(g)
    pre, pos = np.array(g["pregrasp"]["position"]), np.array(g["position"])
    assert np.linalg.norm(pre - pos) == pytest.approx(g["approach_distance"], abs=1e-9)
    status, off = request(url, "/v1/grasps", scene_body(camera=camera, table_prior=False))
    assert status == 200 and off["depth_scale"]["source"] == "none" and not off["depth_scale"]["applied"]
    status, plain = request(url, "/v1/grasps", scene_body())          # no height stated: none used
    assert status == 200 and plain["depth_scale"]["estimate"] is None
    for bad, words in (({"table_prior": "no"}, "table_prior"), ({"camera": dict(camera, table_height="low")},
                                                                   "table_height")):
        status, doc = request(url, "/v1/grasps", scene_body(**bad))
        assert status == 422 and words in error_of(doc)


@pytest.mark.parametrize("body, status, words", [
    (b"{not json", 400, "not valid JSON"),
    ([1, 2, 3], 422, "JSON object"),
    ({"color_png": 5, "depth_png": "", "camera": {}}, 422, "color_png"),
    ({"frame": "moon"}, 422, "frame"),
    ({"points": [[0, 0, "x"]]}, 422, "points"),
    ({"points": [[0, 0]]}, 422, "shape"),
    ("camera_wrong", 422, "fx"),
    ("depth_8bit", 422, "16-bit"),
])
def test_bad_requests_get_4xx_then_service_still_answers(url, body, status, words):
    if body == "camera_wrong":
        b = scene_body()
        del b["camera"]["fx"]
        body = b
    elif body == "depth_8bit":
        body = scene_body(depth_png=scene_body()["color_png"])
    got, doc = request(url, "/v1/grasps", body)
    assert got == status and words in error_of(doc)
    assert request(url, "/v1/health")[0] == 200


def error_of(doc) -> str:
    """The contract's error body: exactly {"error": "<one line>"}."""
    assert isinstance(doc, dict) and set(doc) == {"error"}, doc
    assert isinstance(doc["error"], str) and doc["error"] and "\n" not in doc["error"]
    return doc["error"]


def raw_exchange(url, head: bytes, body: bytes = b"") -> tuple[int, dict]:
    """Send `head` (request line and headers) and `body` over a plain socket, as sent; read the
    reply while the body is still going out (a server may answer before it has read it)."""
    host, port = url.rsplit("/", 1)[-1].split(":")
    sock = socket.create_connection((host, int(port)), timeout=60)
    try:
        sock.sendall(head)

        def send_body():
            try:
                sock.sendall(body)
            except OSError:  # the server closed the connection without reading all of it
                pass

        sender = threading.Thread(target=send_body, daemon=True)
        sender.start()
        reply = http.client.HTTPResponse(sock)
        reply.begin()
        doc = json.loads(reply.read())
        sender.join(timeout=60)
        return reply.status, doc
    finally:
        sock.close()


def test_oversized_and_wrong_type_and_unknown_path(url):
    got, doc = request(url, "/v1/grasps", b"{}", headers={"Content-Type": "text/plain"})
    assert got == 415 and "application/json" in error_of(doc)
    got, doc = request(url, "/v2/nothing")
    assert got == 404 and "/v2/nothing" in error_of(doc)
    got, doc = request(url, "/v2/nothing", b"{}")
    assert got == 404 and "/v2/nothing" in error_of(doc)
    got, doc = request(url, "/v1/grasps", b"{}", method="PUT")
    assert got == 405 and error_of(doc)
    assert request(url, "/v1/health")[0] == 200


def test_a_body_over_the_limit_is_refused_unread_with_413(url):
    body = b"[" + b" " * MAX_BODY_BYTES + b"]"      # real bytes: a valid JSON array 2 bytes over the limit
    head = (f"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    status, doc = raw_exchange(url, head, body)
    assert len(body) == MAX_BODY_BYTES + 2 and status == 413 and "bytes" in error_of(doc)
    assert request(url, "/v1/health")[0] == 200


def test_missing_or_bad_content_length(url):
    status, doc = raw_exchange(url, b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                                    b"Connection: close\r\n\r\n")
    assert status == 411 and "Content-Length" in error_of(doc)
    status, doc = raw_exchange(url, b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                                    b"Content-Length: ten\r\nConnection: close\r\n\r\n")
    assert status == 400 and "Content-Length" in error_of(doc)
    assert request(url, "/v1/health")[0] == 200


# ---- a point cloud through the service ---------------------------------------------------

def fixture_cloud():
    """The shipped view as a camera-frame cloud, deprojected here from depth.png and the
    intrinsics (x = (u - cx) z / fx, y = (v - cy) z / fy), cropped to the table's 40 cm square
    and thinned to every third point; with its T_world_camera and the objects' true positions."""
    frame = io.read_scene(FIXTURE)
    K = frame.intrinsics
    v, u = np.nonzero(frame.depth_m > 0)
    z = frame.depth_m[v, u].astype(np.float64)
    points = np.c_[(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z]
    T = np.asarray(frame.T_world_camera)
    world = points @ T[:3, :3].T + T[:3, 3]
    near = np.all(np.abs(world[:, :2]) < 0.2, axis=1) & (world[:, 2] > -0.02)
    centres = np.array([o.T_world_object[:3, 3] for o in frame.objects])
    return points[near][::3], T, centres


def test_valid_points_request_in_world_and_camera_frames_and_all(url):
    points, T, centres = fixture_cloud()
    status, world = request(url, "/v1/grasps", {"points": points.round(5).tolist(), "T_world_camera": T.tolist()})
    assert status == 200, world
    assert world["frame"] == "world" and np.allclose(world["T_world_camera"], T)
    # The geometric segmenter's objects ("object"), one best grasp per object, each on one of
    # the four true objects and above the table: T_world_camera took them into the world.
    assert 3 <= len(world["objects"]) <= 5 and {o["label"] for o in world["objects"]} == {"object"}
    positions = np.array([g["position"] for g in world["grasps"]])
    assert len(positions) == len({g["instance_id"] for g in world["grasps"]}) >= 3
    nearest = np.linalg.norm(positions[:, None, :2] - centres[None, :, :2], axis=2).min(axis=1)
    assert np.all(nearest < 0.06) and np.all(positions[:, 2] > 0.0), positions
    # The same request, answered in the camera frame and with every candidate.
    status, camera = request(url, "/v1/grasps", {"points": points.round(5).tolist(), "T_world_camera": T.tolist(),
                                                 "frame": "camera", "all": True})
    assert status == 200 and camera["frame"] == "camera"
    cam = np.array([g["position"] for g in camera["grasps"]])
    assert len(cam) > len(positions)
    in_world = cam @ T[:3, :3].T + T[:3, 3]
    approach = T[:3, :3] @ poses_from_json(camera["grasps"])[:, :3, 2].T                          # (3,N) world
    for p in positions:  # each chosen grasp is one of the candidates, seen from the camera, backed
        # off along its approach where the depth-tolerance check needed it (at most the 3 % shift)
        back = np.einsum("ni,in->n", in_world - p, approach)
        off_axis = np.linalg.norm(in_world - p - back[:, None] * approach.T, axis=1)
        assert np.any((off_axis < 1e-6) & (back > -1e-6) & (back < 0.03))
    # A point cloud has no classes: a target is refused.
    status, doc = request(url, "/v1/grasps", {"points": points[:100].tolist(), "target": "mug"})
    assert status == 422 and "target" in error_of(doc)
    status, doc = request(url, "/v1/grasps", {"points": points[:100].tolist(), "T_world_camera": [[1, 0], [0, 1]]})
    assert status == 422 and "T_world_camera" in error_of(doc)


def test_a_full_queue_is_answered_503_with_retry_after_then_serves_again():
    """One request running (here: held at the pipeline lock) and max_waiting=0: the next is a
    503 with a Retry-After in seconds, answered at once; once the first is done, requests are
    served again."""
    import time

    cfg = load_config(None, ["segmentation.kind=geometric", "scoring.kind=antipodal", "candidates.num_samples=60"])
    service = GraspService(cfg, max_waiting=0)
    server = make_server(service, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    body = {"points": (np.random.default_rng(0).uniform(-0.1, 0.1, (300, 3)) + [0, 0, 0.6]).tolist()}
    first: dict = {}
    try:
        with service.lock:  # as if a run were in progress
            worker = threading.Thread(target=lambda: first.update(answer=request(base, "/v1/grasps", body)))
            worker.start()
            for _ in range(600):  # until the first request holds its place in the queue
                if service._admitted == 1:
                    break
                time.sleep(0.01)
            assert service._admitted == 1
            conn = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=30)
            conn.request("POST", "/v1/grasps", json.dumps(body), {"Content-Type": "application/json"})
            busy = conn.getresponse()
            assert busy.status == 503 and int(busy.getheader("Retry-After")) >= 1
            assert "busy: 1 requests running or waiting" in json.loads(busy.read())["error"]
            conn.close()
        worker.join(60)
        assert first["answer"][0] == 200
        assert request(base, "/v1/grasps", body)[0] == 200 and service._admitted == 0
    finally:
        server.shutdown()
        server.server_close()
