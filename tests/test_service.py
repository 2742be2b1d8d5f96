"""The planner service answers valid requests, rejects bad ones with 4xx and keeps serving."""
import base64
import json
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from mrgpd.config import load_config
from mrgpd.service import MAX_BODY_BYTES, GraspService, make_server

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


@pytest.fixture(scope="module")
def url():
    cfg = load_config(None, ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=120"])
    # The oracle segmenter reads ground truth from the frame, which a request does not carry:
    # the geometric segmenter stands in for Mask R-CNN here (no class names, label "object").
    cfg.segmentation.kind = "geometric"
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
    assert got == status and words in doc["error"]
    assert request(url, "/v1/health")[0] == 200


def test_oversized_and_wrong_type_and_unknown_path(url):
    got, doc = request(url, "/v1/grasps", b"{}", headers={"Content-Length": str(MAX_BODY_BYTES + 1)})
    assert got == 413
    got, _ = request(url, "/v1/grasps", b"{}", headers={"Content-Type": "text/plain"})
    assert got == 415
    assert request(url, "/v2/nothing")[0] == 404
    assert request(url, "/v1/health")[0] == 200
