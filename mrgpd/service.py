"""The planner service (docs/FORMATS.md, "Planner service"): HTTP on loopback, OpenAPI at /openapi.json.

`POST /v1/grasps` takes a recorded scene's content (base64 colour PNG, base64 depth PNG,
the camera.json object) or a point cloud (`points`, camera frame, metres), an optional
`target` class (or ordered list) and `frame` ('world' or 'camera'), and answers the
`detect` JSON. `GET /v1/health` answers once the models are loaded. Bad requests get a
4xx with a one-line message; the service keeps serving. Bodies are bounded in size.

Stdlib `http.server` keeps the dependency list short; one lock serialises pipeline
runs (the models are shared, and two cores gain nothing from running two at once). Behind
the running request at most MAX_WAITING wait; more are answered 503 with a Retry-After of the
queue's expected wait, so a client's latency is bounded instead of growing with the load.
"""
from __future__ import annotations

import base64
import binascii
import json
import math
import sys
import threading
import time
import traceback
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from . import formats, io
from .config import Config, parse_workspace
from .errors import InputError
from .formats import FORMATS
from .geometry import rigid_transform
from .gripper import POSE_KINDS
from .pipeline import GraspPipeline
from .results import output_document
from .support_plane import frame_in_world

MAX_BODY_BYTES = 32 * 1024 * 1024
MAX_WAITING = 4            # requests waiting behind the running one; more get 503 with Retry-After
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
            "responses": {"200": {"description": "the detect JSON (docs/FORMATS.md)",
                                  "content": {"application/json": {"schema": {
                                      "$ref": "#/components/schemas/DetectResult"}}}},
                          "400": {"description": "malformed request"},
                          "411": {"description": "Content-Length missing"},
                          "413": {"description": "request too large"},
                          "415": {"description": "not application/json"},
                          "422": {"description": "well-formed but invalid content"},
                          "503": {"description": "busy (queue full: see Retry-After) or too many connections open"}}}},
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
            "frame": {"type": "string", "enum": ["world", "camera"],
                      "description": "default world (camera for format graspnet)"},
            "all": {"type": "boolean", "default": False},
            "table_prior": {"type": "boolean", "default": True,
                            "description": "false: withhold a stated table height (camera's table_height, "
                                           "perception.table_height); depth taken as measured"},
            "pose": {"type": "string", "enum": list(POSE_KINDS),
                     "description": "the hand frame of each pose: grasp (default), flange (moveit's default), "
                                    "tcp, gpd, graspnet"},
            "format": {"type": "string", "enum": list(FORMATS), "default": "mrgpd",
                       "description": "mrgpd (the detect JSON), moveit (moveit_msgs/Grasp-shaped grasps), "
                                      "graspnet (rows of 17 numbers), gpd (GraspConfig-shaped grasps)"},
            "instances": {"type": "string", "format": "byte",
                          "description": "base64 8/16-bit instance-id PNG from your own segmenter (0 = "
                                         "background), used instead of ours"},
            "labels": {"type": "object", "additionalProperties": {"type": "string"},
                       "description": "with `instances`: {instance id: class}"}}},
        "DetectResult": {"type": "object", "required": ["frame", "T_world_camera", "timing_s", "objects",
                                                         "grasps"]},
    }},
}


class RequestError(Exception):
    """An answer other than 200: its status, message and (for 503) seconds to wait (Retry-After)."""

    def __init__(self, status: int, message: str, retry_after_s: int | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.retry_after_s = retry_after_s


def _b64(body: dict, key: str) -> bytes:
    value = body.get(key)
    if not isinstance(value, str):
        raise RequestError(422, f"field '{key}': expected a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise RequestError(422, f"field '{key}': not valid base64") from None


@dataclass(frozen=True)
class GraspRequest:
    """A checked POST /v1/grasps body: the answer's form, and either a point cloud or the RGB-D
    scene, its images still PNG bytes (decoded under the service's lock)."""

    frame_out: str                       # world | camera
    fmt: str                             # one of FORMATS
    pose: str                            # one of POSE_KINDS
    all_grasps: bool
    target: str | list[str] | None
    workspace: list[float] | None        # [xmin, ymin, zmin, xmax, ymax, zmax], world frame, m
    points_camera: np.ndarray | None = None   # (N,3) m, with T_world_camera
    T_world_camera: np.ndarray | None = None
    color_png: bytes | None = None
    depth_png: bytes | None = None
    camera: dict | None = None           # the camera.json object
    instances_png: bytes | None = None
    labels: dict | None = None           # {instance id: class} of instances_png
    table_prior: bool = True             # false: no depth calibration against a stated table height


def parse_request(body, max_pixels: int) -> GraspRequest:
    """The request of a decoded JSON `body`, every field checked (images by their PNG headers,
    against `max_pixels`); a bad field is a RequestError(422) naming it."""
    if not isinstance(body, dict):
        raise RequestError(422, "body: expected a JSON object")
    frame_out = body.get("frame")
    if frame_out is not None and frame_out not in ("world", "camera"):
        raise RequestError(422, f"field 'frame': expected 'world' or 'camera', got {frame_out!r}")
    fmt, pose = body.get("format", "mrgpd"), body.get("pose")
    if fmt not in FORMATS:
        raise RequestError(422, f"field 'format': expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if pose is not None and pose not in POSE_KINDS:
        raise RequestError(422, f"field 'pose': expected one of {', '.join(POSE_KINDS)}, got {pose!r}")
    try:
        pose, frame_out = formats.resolve_output(fmt, pose, frame_out)
    except InputError as e:
        raise RequestError(422, f"field 'pose': {e}") from None
    if "labels" in body and "instances" not in body:
        raise RequestError(422, "field 'labels': gives the classes of 'instances'; send that too")
    target = body.get("target")
    if target is not None and not (isinstance(target, str) and target.strip() or
                                   (isinstance(target, list) and target and
                                    all(isinstance(t, str) and t.strip() for t in target))):
        raise RequestError(422, "field 'target': expected a class name or a non-empty list of class names")
    all_grasps, table_prior = body.get("all", False), body.get("table_prior", True)
    if not isinstance(all_grasps, bool):
        raise RequestError(422, "field 'all': expected true or false")
    if not isinstance(table_prior, bool):
        raise RequestError(422, "field 'table_prior': expected true or false")
    try:
        form = dict(frame_out=frame_out, fmt=fmt, pose=pose, all_grasps=all_grasps, target=target,
                    workspace=parse_workspace(body.get("workspace"), "field 'workspace'"), table_prior=table_prior)
        if "points" in body:
            # The checks the CLI and GraspPipeline.run_cloud make, named after the request's fields.
            points = io.finite_points(body["points"], "field 'points'", MAX_POINTS)
            io.check_cloud_scale(points, "field 'points'")
            T = rigid_transform(body.get("T_world_camera", np.eye(4)), "field 'T_world_camera'")
            if "instances" in body:
                raise RequestError(422, "field 'instances': instance masks need an RGB-D scene, not 'points'")
            return GraspRequest(**form, points_camera=points, T_world_camera=T)
        for key in ("color_png", "depth_png", "camera"):
            if key not in body:
                raise RequestError(422, f"field '{key}' is missing (or send 'points')")
        if not isinstance(body["camera"], dict):
            raise RequestError(422, "field 'camera': expected the camera.json object")
        color, depth = _b64(body, "color_png"), _b64(body, "depth_png")
        # Pixel budget from the PNG headers before anything is decoded.
        io.check_image_budget(color, "field 'color_png'", max_pixels)
        io.check_image_budget(depth, "field 'depth_png'", max_pixels)
        _, _, T_camera = io.parse_camera(body["camera"], "field 'camera'")  # a bad camera need not wait for the lock
        io.parse_table_height(body["camera"], "field 'camera'", T_camera is not None)
        instances = labels = None
        if "instances" in body:
            instances = _b64(body, "instances")
            io.check_image_budget(instances, "field 'instances'", max_pixels)
            labels = io.parse_labels(body["labels"], "field 'labels'") if "labels" in body else None
        return GraspRequest(**form, color_png=color, depth_png=depth, camera=body["camera"],
                            instances_png=instances, labels=labels)
    except InputError as e:
        raise RequestError(422, str(e)) from None


_FIELD_NAMES = {"color": "field 'color_png'", "depth": "field 'depth_png'", "camera": "field 'camera'",
                "instances": "field 'instances'", "scene": "request"}


class GraspService:
    """Holds the pipeline (models loaded once) and answers requests: `handle(body)` checks the
    body (`parse_request`), then `answer` runs the pipeline on it under the lock."""

    def __init__(self, cfg: Config, pipeline=None, max_waiting: int = MAX_WAITING) -> None:
        self.cfg = cfg
        self.pipeline = pipeline or GraspPipeline(cfg)
        self.lock = threading.Lock()            # one pipeline run at a time
        self.max_waiting = max_waiting
        self._admitted = 0                      # requests running or waiting for the lock
        self._admission = threading.Lock()
        self._last_run_s = 1.0                  # how long the last answer took: the Retry-After estimate

    def handle(self, body) -> dict:
        return self.answer(parse_request(body, self.cfg.runtime.max_image_pixels))

    @contextmanager
    def _admitted_request(self):
        """A place in the bounded queue: beyond one running and `max_waiting` waiting requests, a
        503 with Retry-After (the queue's expected wait), so latency stays bounded."""
        with self._admission:
            if self._admitted > self.max_waiting:
                wait = max(1, math.ceil(self._admitted * self._last_run_s))
                raise RequestError(503, f"busy: {self._admitted} requests running or waiting; retry in {wait} s",
                                   retry_after_s=wait)
            self._admitted += 1
            place = self._admitted  # 1: runs at once; k: waits for k - 1 runs
        t = time.perf_counter()
        try:
            yield
        finally:
            with self._admission:
                self._admitted -= 1
                self._last_run_s = (time.perf_counter() - t) / place

    def answer(self, req: GraspRequest) -> dict:
        """The response document of a checked request; a scene the pipeline refuses is a 422."""
        with self._admitted_request():
            return self._answer(req)

    def _answer(self, req: GraspRequest) -> dict:
        try:
            if req.points_camera is not None:
                with self.lock:
                    result = self.pipeline.run_cloud(req.points_camera, req.T_world_camera, target=req.target,
                                                     workspace=req.workspace)
                return self._document(result, req.T_world_camera, req)
            max_pixels = self.cfg.runtime.max_image_pixels
            # Decoding under the lock: concurrent requests never hold more than one request's images.
            with self.lock:
                bgr = io.decode_png(req.color_png, "field 'color_png'", max_pixels)
                depth_raw = io.decode_png(req.depth_png, "field 'depth_png'", max_pixels)
                frame = frame_in_world(io.build_frame(bgr, depth_raw, req.camera, _FIELD_NAMES))
                del bgr, depth_raw
                masks = None
                if req.instances_png is not None:
                    masks = io.instance_masks_from_png(io.decode_png(req.instances_png, "field 'instances'",
                                                                     max_pixels),
                                                       req.labels, frame.shape, "field 'instances'")
                result = self.pipeline.run(frame, req.target, masks=masks, workspace=req.workspace,
                                           table_prior=req.table_prior)
            return self._document(result, frame.T_world_camera, req)
        except InputError as e:
            raise RequestError(422, str(e)) from None

    def _document(self, result, T_world_camera, req: GraspRequest) -> dict:
        doc = output_document(result, T_world_camera, req.frame_out, req.all_grasps, req.fmt, req.pose,
                              self.pipeline.gripper, self.cfg)
        if req.fmt == "graspnet":  # the .npy's rows as JSON
            doc = {"format": "graspnet", "frame": req.frame_out, "pose": req.pose,
                   "columns": ["score", "width", "height", "depth"] + [f"rotation_{i}{j}" for i in range(3)
                                                                       for j in range(3)]
                   + ["x", "y", "z", "object_id"], "grasps": np.asarray(doc, dtype=np.float64).tolist()}
        return doc


READ_TIMEOUT_S = 30.0      # a client that sends nothing for this long is dropped (slowloris)
MAX_CONNECTIONS = 64       # connections served at once; more are answered 503 and closed


def make_handler(service: GraspService, read_timeout: float = READ_TIMEOUT_S):
    class Handler(BaseHTTPRequestHandler):
        server_version = "mrgpd/1"
        timeout = read_timeout  # socket timeout of every read and write on the connection

        def log_message(self, fmt, *args):  # quiet by default; errors still reach the client
            pass

        def _send(self, status: int, doc: dict, body: bool = True, retry_after_s: int | None = None) -> None:
            data = json.dumps(doc).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            if retry_after_s is not None:
                self.send_header("Retry-After", str(retry_after_s))
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if body:
                self.wfile.write(data)

        def _get(self, body: bool) -> None:
            if self.path == "/v1/health":
                self._send(200, {"status": "ok"}, body)
            elif self.path == "/openapi.json":
                self._send(200, OPENAPI, body)
            else:
                self._send(404, {"error": f"no such path {self.path}"}, body)

        def do_GET(self):
            self._get(True)

        def do_HEAD(self):
            self._get(False)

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
                if len(raw) < n:  # the client closed the connection half way
                    self.close_connection = True
                    return
                try:
                    body = json.loads(raw)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    raise RequestError(400, "body is not valid JSON") from None
                except RecursionError:
                    raise RequestError(400, "body is JSON nested too deeply") from None
                self._send(200, service.handle(body))
            except RequestError as e:
                self._send(e.status, {"error": str(e)}, retry_after_s=e.retry_after_s)
            except (ConnectionError, TimeoutError):  # the client went away or stalled: nothing to answer
                self.close_connection = True
            except Exception:  # keep serving; the details go to the server's log, not to the client
                ref = uuid.uuid4().hex[:8]
                print(f"mrgpd serve: internal error {ref} on {self.command} {self.path}:\n"
                      f"{traceback.format_exc()}", file=sys.stderr, flush=True)
                self._send(500, {"error": f"internal error (reference {ref} in the server log)"})

        def do_PUT(self):
            self._send(405, {"error": "method not allowed"})

        do_DELETE = do_PUT

    return Handler


class PlannerServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with a bound on the connections served at once and no traceback
    printed when a client disconnects or times out."""

    daemon_threads = True

    def __init__(self, *args, max_connections: int = MAX_CONNECTIONS, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.slots = threading.BoundedSemaphore(max_connections)

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            try:  # answer at once (no thread) and close
                request.settimeout(1.0)
                body = b'{"error": "too many connections open"}'
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                                b"Content-Length: %d\r\nConnection: close\r\n\r\n%s" % (len(body), body))
            except OSError:
                pass
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()

    def handle_error(self, request, client_address):
        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):  # disconnects, resets, read timeouts: routine
            return
        print(f"mrgpd serve: error serving {client_address[0]}: {type(exc).__name__}", file=sys.stderr, flush=True)


def make_server(service: GraspService, host: str = "127.0.0.1", port: int = 8080,
                max_connections: int = MAX_CONNECTIONS, read_timeout: float = READ_TIMEOUT_S) -> ThreadingHTTPServer:
    """The service's HTTP server: a client silent for `read_timeout` seconds is dropped, and at
    most `max_connections` are served at once (more get a 503)."""
    return PlannerServer((host, port), make_handler(service, read_timeout), max_connections=max_connections)
