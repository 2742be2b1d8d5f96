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
A POST's Content-Length is taken from the in-flight body budget from its headers, before its
body is read, and bodies are parsed one at a time, so memory stays bounded too; its place in
the queue is taken only once its body is in and checked, so clients trickling bodies hold
bytes of that budget for at most their body deadline, never the queue's places. Every read has a deadline (request head, body at a minimum rate),
and a connection still waiting for its request head gives way to a new one when all are
open, so trickling clients cannot lock out /v1/health, which never waits on the pipeline.
"""
from __future__ import annotations

import base64
import binascii
import gc
import io as _io
import json
import math
import socket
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
from .config import Config, parse_workspace, with_values
from .errors import InputError
from .formats import FORMATS
from .geometry import rigid_transform
from .gripper import POSE_KINDS
from .pipeline import GraspPipeline
from .results import output_document
from .support_plane import frame_in_world

MAX_BODY_BYTES = 32 * 1024 * 1024
MAX_BODY_BYTES_IN_FLIGHT = 2 * MAX_BODY_BYTES  # admitted bodies (read, parsed or waiting) at once; more get 503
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
                          "400": {"description": "malformed request (not JSON, a bad Content-Length)"},
                          "405": {"description": "method not allowed (see Allow)"},
                          "411": {"description": "Content-Length missing"},
                          "413": {"description": "request too large"},
                          "415": {"description": "not application/json"},
                          "422": {"description": "well-formed but invalid content"},
                          "503": {"description": "busy (queue or in-flight body budget full: see Retry-After) "
                                                 "or too many connections open"}}}},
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
                       "description": "mrgpd (the detect JSON), moveit (moveit_msgs/Grasp messages), "
                                      "graspnet (rows of 17 numbers), gpd (a gpd_ros/GraspConfigList)"},
            "world_frame_id": {"type": "string", "description": "ROS TF name of the world frame in moveit/gpd "
                                                                "headers (default output.world_frame_id)"},
            "camera_frame_id": {"type": "string", "description": "ROS TF name of the camera's optical frame "
                                                                 "in moveit/gpd headers (default "
                                                                 "output.camera_frame_id)"},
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
    frame_ids: dict | None = None        # {"output.world_frame_id": ..., ...}: the body's ROS frame ids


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
        frame_ids = {f"output.{k}": formats.check_frame_id(body[k], f"field '{k}'")
                     for k in ("world_frame_id", "camera_frame_id") if k in body}
        form = dict(frame_out=frame_out, fmt=fmt, pose=pose, all_grasps=all_grasps, target=target,
                    workspace=parse_workspace(body.get("workspace"), "field 'workspace'"), table_prior=table_prior,
                    frame_ids=frame_ids or None)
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


_HUGE = object()  # json.loads' stand-in for an integer no float holds


def _holds(value, marker) -> bool:
    stack = [value]
    while stack:
        v = stack.pop()
        if v is marker:
            return True
        if isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, dict):
            stack.extend(v.values())
    return False


def _loads(text: str):
    """json.loads, where an integer that no float holds is a 400 naming its field: Python refuses
    over 4,300 digits with a ValueError, and float() of a shorter one raises OverflowError deep
    in a field's check."""
    huge: list[int] = []

    def as_int(digits: str):
        if len(digits) <= 400:
            value = int(digits)
            if abs(value) <= sys.float_info.max:
                return value
        huge.append(len(digits.lstrip("-")))
        return _HUGE

    body = json.loads(text, parse_int=as_int)
    if huge:  # rare: only then look for where it was
        key = next((k for k, v in body.items() if _holds(v, _HUGE)), None) if isinstance(body, dict) else None
        raise RequestError(400, f"{f'field {key!r}' if key is not None else 'body'}: an integer of {huge[0]} "
                                "digits, beyond any number a field takes")
    return body


_FIELD_NAMES = {"color": "field 'color_png'", "depth": "field 'depth_png'", "camera": "field 'camera'",
                "instances": "field 'instances'", "scene": "request"}


class GraspService:
    """Holds the pipeline (models loaded once) and answers requests: `handle(body)` checks the
    body (`parse_request`), then `answer` runs the pipeline on it under the lock. The HTTP
    handler takes the steps itself: `body_budget(n)` from the headers, `parse_body` of the text
    read, then `admitted()` and `run` of the request."""

    def __init__(self, cfg: Config, pipeline=None, max_waiting: int = MAX_WAITING,
                 max_body_bytes_in_flight: int = MAX_BODY_BYTES_IN_FLIGHT) -> None:
        self.cfg = cfg
        self.pipeline = pipeline or GraspPipeline(cfg)
        self.lock = threading.Lock()            # one pipeline run at a time
        self.max_waiting = max_waiting
        self.max_body_bytes_in_flight = max_body_bytes_in_flight
        self._admitted = 0                      # requests admitted: reading, parsing, waiting or running
        self._body_bytes = 0                    # their Content-Lengths
        self._admission = threading.Lock()
        self._parse_lock = threading.Lock()     # one body's JSON objects (up to ~20x its bytes) at a time
        self._last_run_s = 1.0                  # how long the last run took: the Retry-After estimate

    def handle(self, body) -> dict:
        return self.answer(parse_request(body, self.cfg.runtime.max_image_pixels))

    def _busy(self, what: str) -> RequestError:
        wait = max(1, math.ceil(max(1, self._admitted) * self._last_run_s))
        return RequestError(503, f"busy: {what}; retry in {wait} s", retry_after_s=wait)

    @contextmanager
    def body_budget(self, body_bytes: int):
        """`body_bytes` of the in-flight body budget, taken from the headers and held until the
        answer (the body, its parse and the request built from it live that long): past the
        budget a 503 with Retry-After, so memory stays bounded whatever the clients send."""
        with self._admission:
            if self._body_bytes + body_bytes > self.max_body_bytes_in_flight:
                raise self._busy(f"{self._body_bytes} bytes of request bodies in flight, {body_bytes} more over "
                                 f"the budget of {self.max_body_bytes_in_flight}")
            self._body_bytes += body_bytes
        try:
            yield
        finally:
            with self._admission:
                self._body_bytes -= body_bytes

    @contextmanager
    def admitted(self):
        """A place in the bounded queue, held until the answer, for a request already read and
        checked: beyond one running and `max_waiting` other requests, a 503 with Retry-After (the
        queue's expected wait), so latency stays bounded."""
        with self._admission:
            if self._admitted > self.max_waiting:
                raise self._busy(f"{self._admitted} requests running or waiting")
            self._admitted += 1
        try:
            yield
        finally:
            with self._admission:
                self._admitted -= 1

    def parse_body(self, text: str) -> GraspRequest:
        """The checked request of a body's text (400: not JSON; 422: a bad field). One body at a
        time: its JSON objects are many times its size, and are gone once this returns."""
        collecting = gc.isenabled()
        with self._parse_lock:
            # JSON makes no cycles: the collector's passes over millions of new lists (a second
            # of a 32 MiB body's parse, holding the GIL that /v1/health needs) find nothing.
            gc.disable()
            try:
                req, error = self._parse_text(text), None
            except RequestError as e:  # a fresh one: the traceback's frames would keep the JSON objects
                req, error = None, RequestError(e.status, str(e), e.retry_after_s)
            finally:
                if collecting:
                    gc.enable()
        if error is not None:
            raise error
        return req

    def _parse_text(self, text: str) -> GraspRequest:
        try:
            body = _loads(text)
        except json.JSONDecodeError:
            raise RequestError(400, "body is not valid JSON") from None
        except RecursionError:
            raise RequestError(400, "body is JSON nested too deeply") from None
        return parse_request(body, self.cfg.runtime.max_image_pixels)

    def answer(self, req: GraspRequest) -> dict:
        """The response document of a checked request; a scene the pipeline refuses is a 422."""
        with self.admitted():
            return self.run(req)

    def run(self, req: GraspRequest) -> dict:
        """`answer` for a request already admitted."""
        try:
            if req.points_camera is not None:
                with self.lock, self._timed():
                    result = self.pipeline.run_cloud(req.points_camera, req.T_world_camera, target=req.target,
                                                     workspace=req.workspace)
                return self._document(result, req.T_world_camera, req)
            max_pixels = self.cfg.runtime.max_image_pixels
            # Decoding under the lock: concurrent requests never hold more than one request's images.
            with self.lock, self._timed():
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

    @contextmanager
    def _timed(self):
        t = time.perf_counter()
        try:
            yield
        finally:
            self._last_run_s = time.perf_counter() - t

    def _document(self, result, T_world_camera, req: GraspRequest) -> dict:
        cfg = with_values(self.cfg, req.frame_ids, "request") if req.frame_ids else self.cfg
        doc = output_document(result, T_world_camera, req.frame_out, req.all_grasps, req.fmt, req.pose,
                              self.pipeline.gripper, cfg)
        if req.fmt == "graspnet":  # the .npy's rows as JSON
            doc = {"format": "graspnet", "frame": req.frame_out, "pose": req.pose,
                   "columns": ["score", "width", "height", "depth"] + [f"rotation_{i}{j}" for i in range(3)
                                                                       for j in range(3)]
                   + ["x", "y", "z", "object_id"], "grasps": np.asarray(doc, dtype=np.float64).tolist()}
        return doc


READ_TIMEOUT_S = 30.0      # a client that sends nothing for this long is dropped (slowloris)
HEAD_TIMEOUT_S = 30.0      # the request line and headers must be in this long after the connection opens
BODY_TIMEOUT_S = 30.0      # the body must be in this long after the headers, plus its size at
MIN_BODY_RATE = 1 << 20    # this many bytes per second: a trickled body is dropped, not only a silent one
MAX_CONNECTIONS = 64       # connections open at once; beyond, one still waiting for its head is dropped, or 503
ROUTES = {"/v1/health": ("GET", "HEAD"), "/openapi.json": ("GET", "HEAD"), "/v1/grasps": ("POST",)}


class _DeadlineReader(_io.RawIOBase):
    """A connection's reads, each waiting at most `idle_s` and never past `deadline` (monotonic
    seconds), which the handler sets per phase: a per-byte timeout alone lets a client that
    sends a byte now and then hold the connection for ever."""

    def __init__(self, sock, idle_s: float) -> None:
        self.sock, self.idle_s, self.deadline = sock, idle_s, math.inf

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("deadline passed")
        self.sock.settimeout(min(self.idle_s, left))
        return self.sock.recv_into(b)


def _short(text: str, n: int = 120) -> str:
    return text if len(text) <= n else text[:n] + "..."


def make_handler(service: GraspService, read_timeout: float = READ_TIMEOUT_S, head_timeout: float = HEAD_TIMEOUT_S,
                 body_timeout: float = BODY_TIMEOUT_S, min_body_rate: float = MIN_BODY_RATE):
    class Handler(BaseHTTPRequestHandler):
        server_version = "mrgpd/1"
        timeout = read_timeout  # socket timeout of every write (and, at most, of every read)

        def log_message(self, fmt, *args):  # quiet by default; errors still reach the client
            pass

        def setup(self) -> None:
            super().setup()
            self.rfile.close()  # replaced: reads against the phase's deadline
            self.reader = _DeadlineReader(self.connection, read_timeout)
            self.rfile = _io.BufferedReader(self.reader)

        def handle_one_request(self) -> None:
            """BaseHTTPRequestHandler's, with a deadline on the request head, and every method
            answered by `_dispatch` (JSON) instead of http.server's HTML 501."""
            self.server.awaiting_head(self.request)
            self.reader.deadline = time.monotonic() + head_timeout
            self.command = self.request_version = self.requestline = ""
            try:
                self.raw_requestline = self.rfile.readline(65537)
                if len(self.raw_requestline) > 65536:
                    self.send_error(414, "request line over 65536 bytes")
                    return
                if not self.raw_requestline.endswith(b"\n"):  # closed (or dropped) before a whole line
                    self.close_connection = True
                    return
                if not self.parse_request():  # its refusals go through send_error: JSON
                    return
                if not self.server.request_started(self.request):  # dropped for a new connection meanwhile
                    self.close_connection = True
                    return
                self._dispatch()
                self.wfile.flush()
            except (ConnectionError, TimeoutError):  # the client went away, stalled or trickled: nothing to answer
                self.close_connection = True

        def send_error(self, code, message=None, explain=None) -> None:
            # http.server's own refusals (bad request line, headers too long or too many) in JSON too,
            # always after a status line (http.server writes none for what it took for HTTP/0.9)
            self.close_connection = True
            self.request_version = "HTTP/1.0"
            self._send(code, {"error": message or self.responses.get(code, ("refused",))[0]})

        def _send(self, status: int, doc: dict, retry_after_s: int | None = None, headers: dict | None = None) -> None:
            data = json.dumps(doc).encode()
            self.connection.settimeout(read_timeout)  # a read may have left it shorter
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            if retry_after_s is not None:
                self.send_header("Retry-After", str(retry_after_s))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(data)

        def _dispatch(self) -> None:
            """Any method on any path: 404 for an unknown path, 405 with Allow for a method the
            path does not take. Health and OpenAPI take no lock and no admission."""
            allowed = ROUTES.get(self.path)
            if allowed is None:
                self.close_connection = True  # a body, if any, is not read
                self._send(404, {"error": f"no such path {_short(self.path)}"})
            elif self.command not in allowed:
                self.close_connection = True
                self._send(405, {"error": f"method {_short(self.command, 20)} not allowed on {self.path}; "
                                          f"allowed: {', '.join(allowed)}"}, headers={"Allow": ", ".join(allowed)})
            elif self.command == "POST":
                self._post()
            else:
                self._send(200, {"status": "ok"} if self.path == "/v1/health" else OPENAPI)

        def _body_length(self) -> int:
            """The checked Content-Length, before anything of the body is read."""
            if not self.headers.get("Content-Type", "").startswith("application/json"):
                raise RequestError(415, "Content-Type must be application/json")
            if "Transfer-Encoding" in self.headers:
                raise RequestError(411, "Content-Length is required (Transfer-Encoding is not accepted)")
            values = self.headers.get_all("Content-Length") or []
            if not values:
                raise RequestError(411, "Content-Length is required")
            length = values[0].strip()
            if len(set(values)) > 1 or not (length.isascii() and length.isdigit()):
                raise RequestError(400, f"Content-Length is invalid: expected one whole number of bytes, got "
                                        f"{_short(', '.join(values), 40)!r}")
            n = int(length) if len(length) <= 18 else MAX_BODY_BYTES + 1  # int() of 4,300 digits raises
            if n > MAX_BODY_BYTES:
                raise RequestError(413, f"request body of {_short(length, 20)} bytes is over the limit of "
                                        f"{MAX_BODY_BYTES} bytes")
            return n

        def _read_text(self, n: int) -> str | None:
            """The body's n bytes as text, read against its deadline; None when the client closed first."""
            self.reader.deadline = time.monotonic() + body_timeout + n / min_body_rate
            raw = bytearray(n)  # no more than the admitted bytes, allocated once
            view, got = memoryview(raw), 0
            while got < n:
                k = self.rfile.readinto(view[got:])
                if not k:
                    return None
                got += k
            view.release()
            try:
                return raw.decode("utf-8")
            except UnicodeDecodeError:
                raise RequestError(400, "body is not valid JSON (not UTF-8)") from None

        def _answer_body(self, n: int) -> dict | None:
            """The answer to a body of n bytes (its budget held); None when the client closed first.
            The queue place is taken once the body is in and checked: a trickler never holds one."""
            text = self._read_text(n)
            if text is None:
                return None
            req = service.parse_body(text)
            del text  # the request holds what the pipeline needs
            with service.admitted():
                return service.run(req)

        def _post(self) -> None:
            try:
                n = self._body_length()
                with service.body_budget(n):  # a 503 here comes before the body is read
                    doc = self._answer_body(n)
                if doc is None:  # the client closed the connection half way
                    self.close_connection = True
                    return
                self._send(200, doc)
            except RequestError as e:
                self.close_connection = True  # the body may be unread
                self._send(e.status, {"error": str(e)}, retry_after_s=e.retry_after_s)
            except (ConnectionError, TimeoutError):  # the client went away or stalled: nothing to answer
                self.close_connection = True
            except Exception:  # keep serving; the details go to the server's log, not to the client
                ref = uuid.uuid4().hex[:8]
                print(f"mrgpd serve: internal error {ref} on {self.command} {self.path}:\n"
                      f"{traceback.format_exc()}", file=sys.stderr, flush=True)
                self._send(500, {"error": f"internal error (reference {ref} in the server log)"})

    return Handler


class PlannerServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with a bound on the connections open at once, and no traceback printed
    when a client disconnects or times out. When all are open, a new connection takes the place
    of the one that has waited longest for its request head (an idle or trickling client): only
    when every connection has a request in progress is the new one answered 503."""

    daemon_threads = True
    request_queue_size = 128  # socketserver's 5 would hold further connections back ~1 s in the kernel

    def __init__(self, *args, max_connections: int = MAX_CONNECTIONS, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.max_connections = max_connections
        self._open: dict = {}  # socket: monotonic time it began waiting for a request head; None: in a request
        self._open_lock = threading.Lock()

    def process_request(self, request, client_address):
        with self._open_lock:
            if len(self._open) >= self.max_connections:
                waiting = [s for s, t in self._open.items() if t is not None]
                if not waiting:
                    self._refuse(request)
                    return
                oldest = min(waiting, key=self._open.__getitem__)
                del self._open[oldest]  # its thread sees the connection end and exits
                try:
                    oldest.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self._open[request] = time.monotonic()
        super().process_request(request, client_address)

    def _refuse(self, request) -> None:
        try:  # answer at once (no thread) and close
            request.settimeout(1.0)
            body = b'{"error": "too many connections open, each with a request in progress"}'
            request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nRetry-After: 1\r\n"
                            b"Content-Length: %d\r\nConnection: close\r\n\r\n%s" % (len(body), body))
        except OSError:
            pass
        self.shutdown_request(request)

    def awaiting_head(self, request) -> None:
        with self._open_lock:
            if self._open.get(request) is None and request in self._open:
                self._open[request] = time.monotonic()

    def request_started(self, request) -> bool:
        """Marks the connection as in a request (no longer to be dropped for a new one); False
        when it was dropped already."""
        with self._open_lock:
            if request not in self._open:
                return False
            self._open[request] = None
            return True

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            with self._open_lock:
                self._open.pop(request, None)

    def handle_error(self, request, client_address):
        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):  # disconnects, resets, read timeouts: routine
            return
        print(f"mrgpd serve: error serving {client_address[0]}: {type(exc).__name__}", file=sys.stderr, flush=True)


def make_server(service: GraspService, host: str = "127.0.0.1", port: int = 8080,
                max_connections: int = MAX_CONNECTIONS, read_timeout: float = READ_TIMEOUT_S,
                head_timeout: float = HEAD_TIMEOUT_S, body_timeout: float = BODY_TIMEOUT_S,
                min_body_rate: float = MIN_BODY_RATE) -> ThreadingHTTPServer:
    """The service's HTTP server: a client silent for `read_timeout` seconds, whose request head
    is not in `head_timeout` after connecting, or whose body is not in `body_timeout` plus its
    size at `min_body_rate` bytes/s, is dropped; at most `max_connections` are open at once."""
    handler = make_handler(service, read_timeout, head_timeout, body_timeout, min_body_rate)
    return PlannerServer((host, port), handler, max_connections=max_connections)
