"""The planner service (CONTRACTS section 6): HTTP on loopback, OpenAPI at /openapi.json.

`POST /v1/grasps` takes a recorded scene's content (base64 colour PNG, base64 depth PNG,
the camera.json object) or a point cloud (`points`, camera frame, metres), an optional
`target` class (or ordered list) and `frame` ('world' or 'camera'), and answers the
`detect` JSON. `GET /v1/health` answers once the models are loaded. Bad requests get a
4xx with a one-line message; the service keeps serving. Bodies are bounded in size.

Stdlib `http.server` keeps the dependency list short; one lock serialises pipeline
runs (the models are shared, and two cores gain nothing from running two at once).
"""
from __future__ import annotations

import base64
import binascii
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from .config import Config
from .errors import InputError

MAX_BODY_BYTES = 32 * 1024 * 1024
MAX_POINTS = 2_000_000

OPENAPI = {
    "openapi": "3.0.3",
    "info": {"title": "mrgpd planner service", "version": "1",
             "description": "6-DOF parallel-jaw grasps for the objects of one RGB-D view or point cloud."},
    "paths": {
        "/v1/health": {"get": {"summary": "ready when the models are loaded",
                               "responses": {"200": {"description": "ready",
                                                     "content": {"application/json": {"schema": {
                                                         "type": "object", "properties": {
                                                             "status": {"type": "string"}}}}}}}}},
        "/v1/grasps": {"post": {
            "summary": "grasps for one scene (best per target object unless all=true)",
            "requestBody": {"required": True, "content": {"application/json": {"schema": {
                "$ref": "#/components/schemas/GraspRequest"}}}},
            "responses": {"200": {"description": "the detect JSON (CONTRACTS section 5)",
                                  "content": {"application/json": {"schema": {
                                      "$ref": "#/components/schemas/DetectResult"}}}},
                          "400": {"description": "malformed request"},
                          "411": {"description": "Content-Length missing"},
                          "413": {"description": "request too large"},
                          "415": {"description": "not application/json"},
                          "422": {"description": "well-formed but invalid content"}}}},
    },
    "components": {"schemas": {
        "GraspRequest": {"type": "object", "properties": {
            "color_png": {"type": "string", "format": "byte", "description": "base64 8-bit RGB PNG"},
            "depth_png": {"type": "string", "format": "byte",
                          "description": "base64 16-bit depth PNG, depth_scale units per metre"},
            "camera": {"type": "object", "description": "camera.json: width, height, fx, fy, cx, cy, "
                                                        "depth_scale, T_world_camera (4x4)"},
            "points": {"type": "array", "items": {"type": "array", "items": {"type": "number"},
                                                  "minItems": 3, "maxItems": 3},
                       "description": "instead of images: a cloud in the camera frame, metres"},
            "T_world_camera": {"type": "array", "description": "4x4, with `points` (default identity)"},
            "target": {"oneOf": [{"type": "string"}, {"type": "array", "items": {"type": "string"}}]},
            "frame": {"type": "string", "enum": ["world", "camera"], "default": "world"},
            "all": {"type": "boolean", "default": False}}},
        "DetectResult": {"type": "object", "required": ["frame", "T_world_camera", "timing_s", "objects",
                                                         "grasps"]},
    }},
}


class RequestError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def _b64(body: dict, key: str) -> bytes:
    value = body.get(key)
    if not isinstance(value, str):
        raise RequestError(422, f"field '{key}': expected a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise RequestError(422, f"field '{key}': not valid base64") from None


class GraspService:
    """Holds the pipeline (models loaded once) and answers parsed requests."""

    def __init__(self, cfg: Config, pipeline=None) -> None:
        from .pipeline import GraspPipeline

        self.cfg = cfg
        self.pipeline = pipeline or GraspPipeline(cfg)
        self.point_pipeline = None
        self.lock = threading.Lock()

    def handle(self, body) -> dict:
        from . import io
        from .commands.common import detect_document

        if not isinstance(body, dict):
            raise RequestError(422, "body: expected a JSON object")
        frame_out = body.get("frame", "world")
        if frame_out not in ("world", "camera"):
            raise RequestError(422, f"field 'frame': expected 'world' or 'camera', got {frame_out!r}")
        target = body.get("target")
        if target is not None and not (isinstance(target, str) or
                                       (isinstance(target, list) and all(isinstance(t, str) for t in target))):
            raise RequestError(422, "field 'target': expected a class name or a list of class names")
        all_grasps = body.get("all", False)
        if not isinstance(all_grasps, bool):
            raise RequestError(422, "field 'all': expected true or false")
        try:
            from .config import parse_workspace
            workspace = parse_workspace(body.get("workspace"), "field 'workspace'")  # world box, m
        except InputError as e:
            raise RequestError(422, str(e)) from None
        try:
            if "points" in body:
                pts = body["points"]
                if not isinstance(pts, list) or len(pts) > MAX_POINTS:
                    raise RequestError(422, f"field 'points': expected a list of at most {MAX_POINTS} [x,y,z]")
                try:
                    points = np.asarray(pts, dtype=np.float64)
                except (TypeError, ValueError):
                    raise RequestError(422, "field 'points': expected numbers [[x,y,z], ...]") from None
                if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
                    raise RequestError(422, f"field 'points': expected shape (N,3), got {points.shape}")
                T = np.asarray(body.get("T_world_camera", np.eye(4).tolist()), dtype=np.float64)
                if T.shape != (4, 4):
                    raise RequestError(422, "field 'T_world_camera': expected a 4x4 matrix")
                with self.lock:
                    result = self.pipeline.run_cloud(points, T, target=target, workspace=workspace)
                return detect_document(result, T, frame_out, all_grasps)
            for key in ("color_png", "depth_png", "camera"):
                if key not in body:
                    raise RequestError(422, f"field '{key}' is missing (or send 'points')")
            if not isinstance(body["camera"], dict):
                raise RequestError(422, "field 'camera': expected the camera.json object")
            bgr = io.decode_png(_b64(body, "color_png"), "field 'color_png'")
            depth_raw = io.decode_png(_b64(body, "depth_png"), "field 'depth_png'")
            names = {"color": "field 'color_png'", "depth": "field 'depth_png'", "camera": "field 'camera'",
                     "instances": "field 'instances_png'", "scene": "request"}
            frame = io.build_frame(bgr, depth_raw, body["camera"], names)
            with self.lock:
                result = self.pipeline.run(frame, target, workspace=workspace)
            return detect_document(result, frame.T_world_camera, frame_out, all_grasps)
        except InputError as e:
            raise RequestError(422, str(e)) from None


def make_handler(service: GraspService):
    class Handler(BaseHTTPRequestHandler):
        server_version = "mrgpd/1"

        def log_message(self, fmt, *args):  # quiet by default; errors still reach the client
            pass

        def _send(self, status: int, doc: dict) -> None:
            data = json.dumps(doc).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self):
            if self.path == "/v1/health":
                self._send(200, {"status": "ok"})
            elif self.path == "/openapi.json":
                self._send(200, OPENAPI)
            else:
                self._send(404, {"error": f"no such path {self.path}"})

        def do_POST(self):
            try:
                if self.path != "/v1/grasps":
                    raise RequestError(404, f"no such path {self.path}")
                ctype = self.headers.get("Content-Type", "")
                if not ctype.startswith("application/json"):
                    raise RequestError(415, "Content-Type must be application/json")
                length = self.headers.get("Content-Length")
                if length is None:
                    raise RequestError(411, "Content-Length is required")
                try:
                    n = int(length)
                except ValueError:
                    raise RequestError(400, "Content-Length is not a number") from None
                if n < 0 or n > MAX_BODY_BYTES:
                    self.close_connection = True  # don't read a body we refuse
                    raise RequestError(413, f"request body over {MAX_BODY_BYTES} bytes")
                raw = self.rfile.read(n)
                try:
                    body = json.loads(raw)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise RequestError(400, "body is not valid JSON") from None
                self._send(200, service.handle(body))
            except RequestError as e:
                self._send(e.status, {"error": str(e)})
            except Exception as e:  # keep serving; report what failed
                self._send(500, {"error": f"internal error: {type(e).__name__}: {e}"})

        def do_PUT(self):
            self._send(405, {"error": "method not allowed"})

        do_DELETE = do_PUT

    return Handler


def make_server(service: GraspService, host: str = "127.0.0.1", port: int = 8080) -> ThreadingHTTPServer:
    return ThreadingHTTPServer((host, port), make_handler(service))
