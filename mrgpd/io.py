"""Recorded RGB-D scenes (CONTRACTS section 2) and .pcd/.ply point clouds.

Every reader validates what it reads and raises `InputError` with the file
and field at fault: a missing file, an 8-bit or all-zero depth PNG,
mismatched colour/depth sizes, intrinsics that do not fit the image, a
non-rigid `T_world_camera`, NaNs.
"""
from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .geometry import CameraIntrinsics, is_rigid
from .types import ObjectInfo, RGBDFrame

CLOUD_SUFFIXES = (".pcd", ".ply")


def is_cloud_path(path: str | Path) -> bool:
    return Path(path).suffix.lower() in CLOUD_SUFFIXES


def _read_image(path: Path, flags: int) -> np.ndarray:
    if not path.exists():
        raise InputError(f"{path}: file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(f"{path}: not a readable PNG image")
    return img


def _read_json(path: Path):
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def _matrix(value, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: not a 4x4 matrix of numbers") from None
    if T.shape != (4, 4):
        raise InputError(f"{where}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{where}: contains NaN or infinite values")
    if not is_rigid(T):
        raise InputError(f"{where}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T


def parse_camera(d: dict, source: str) -> tuple[CameraIntrinsics, float, np.ndarray]:
    """camera.json content to (intrinsics, depth_scale, T_world_camera); errors name `source` and the field."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object")
    intr = CameraIntrinsics.from_dict(d, source)
    if "depth_scale" not in d:
        raise InputError(f"{source}: missing field 'depth_scale'")
    try:
        depth_scale = float(d["depth_scale"])
    except (TypeError, ValueError):
        raise InputError(f"{source}: field 'depth_scale' is not a number") from None
    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise InputError(f"{source}: field 'depth_scale' must be positive, got {d['depth_scale']!r}")
    if "T_world_camera" not in d:
        raise InputError(f"{source}: missing field 'T_world_camera'")
    T = _matrix(d["T_world_camera"], f"{source}: field 'T_world_camera'")
    return intr, depth_scale, T


def decode_depth(depth_raw: np.ndarray, depth_scale: float, source: str) -> np.ndarray:
    """A 16-bit depth image to metres (float32), validating its unit and content."""
    if depth_raw.dtype != np.uint16:
        raise InputError(f"{source}: depth must be a 16-bit PNG (depth_scale units per metre), got {depth_raw.dtype}")
    if depth_raw.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth_raw.shape}")
    if not np.any(depth_raw):
        raise InputError(f"{source}: depth image is all zeros (no readings)")
    depth_m = depth_raw.astype(np.float32) / np.float32(depth_scale)
    valid = depth_m[depth_m > 0]
    median = float(np.median(valid))
    # A tabletop camera sees things between a few cm and a few metres; outside that
    # the depth_scale is almost certainly wrong (e.g. metres stored with scale 1000).
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} m with depth_scale {depth_scale:g} is implausible; "
                         "is depth_scale (units per metre) right?")
    return depth_m


def parse_objects(data, source: str) -> list[ObjectInfo]:
    if not isinstance(data, list):
        raise InputError(f"{source}: expected a JSON list of objects")
    objects = []
    for i, o in enumerate(data):
        where = f"{source}: objects[{i}]"
        if not isinstance(o, dict):
            raise InputError(f"{where}: expected an object")
        for key in ("instance_id", "class", "mesh", "scale", "T_world_object"):
            if key not in o:
                raise InputError(f"{where}: missing field '{key}'")
        iid = o["instance_id"]
        if isinstance(iid, bool) or not isinstance(iid, int) or iid <= 0:
            raise InputError(f"{where}: field 'instance_id' must be a positive integer, got {iid!r}")
        try:
            scale = float(o["scale"])
        except (TypeError, ValueError):
            raise InputError(f"{where}: field 'scale' is not a number") from None
        T = _matrix(o["T_world_object"], f"{where}: field 'T_world_object'")
        objects.append(ObjectInfo(iid, str(o["class"]), str(o["mesh"]), scale, T))
    ids = [o.instance_id for o in objects]
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: duplicate instance_id values")
    return objects


def _decode_color(bgr: np.ndarray, source: str) -> np.ndarray:
    if bgr.dtype != np.uint8:
        raise InputError(f"{source}: colour must be 8-bit, got {bgr.dtype}")
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    elif bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def build_frame(bgr: np.ndarray, depth_raw: np.ndarray, camera: dict, names: dict[str, str],
                instances: np.ndarray | None = None, objects: list[ObjectInfo] | None = None,
                name: str = "") -> RGBDFrame:
    """Validate decoded images + camera.json content into an `RGBDFrame`.

    `names` maps 'color', 'depth', 'camera', 'instances', 'scene' to what error messages call them
    (file paths for a scene folder, request fields for the service).
    """
    intr, depth_scale, T_world_camera = parse_camera(camera, names["camera"])
    color = _decode_color(bgr, names["color"])
    depth_m = decode_depth(depth_raw, depth_scale, names["depth"])
    if color.shape[:2] != depth_m.shape:
        raise InputError(f"{names['scene']}: colour is {color.shape[1]}x{color.shape[0]} but depth is "
                         f"{depth_m.shape[1]}x{depth_m.shape[0]}")
    if (intr.width, intr.height) != (depth_m.shape[1], depth_m.shape[0]):
        raise InputError(f"{names['camera']}: width x height {intr.width}x{intr.height} does not match the "
                         f"{depth_m.shape[1]}x{depth_m.shape[0]} images")
    if instances is not None:
        if instances.dtype not in (np.uint16, np.uint8) or instances.ndim != 2:
            raise InputError(f"{names['instances']}: expected a single-channel 16-bit instance-id PNG")
        if instances.shape != depth_m.shape:
            raise InputError(f"{names['instances']}: size {instances.shape[1]}x{instances.shape[0]} differs "
                             "from the depth image")
        instances = instances.astype(np.uint16)
        if objects:
            known = {o.instance_id for o in objects}
            unknown = sorted(set(np.unique(instances).tolist()) - known - {0})
            if unknown:
                raise InputError(f"{names['instances']}: instance ids {unknown} have no entry in objects.json")
    return RGBDFrame(color, depth_m, intr, T_world_camera, instances, objects or [], name=name)


def decode_png(data: bytes, source: str) -> np.ndarray:
    """PNG bytes to an array with its bit depth kept."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{source}: not a readable PNG image")
    return img


def read_scene(path: str | Path) -> RGBDFrame:
    """Read a recorded scene folder (CONTRACTS section 2) into an `RGBDFrame`."""
    root = Path(path)
    if not root.exists():
        raise InputError(f"{root}: scene folder not found")
    if not root.is_dir():
        raise InputError(f"{root}: expected a scene folder (color.png, depth.png, camera.json)")
    cam_path, color_path, depth_path = root / "camera.json", root / "color.png", root / "depth.png"
    inst_path, obj_path = root / "instances.png", root / "objects.json"
    camera = _read_json(cam_path)
    bgr = _read_image(color_path, cv2.IMREAD_UNCHANGED)
    depth_raw = _read_image(depth_path, cv2.IMREAD_UNCHANGED)
    instances = _read_image(inst_path, cv2.IMREAD_UNCHANGED) if inst_path.exists() else None
    objects = parse_objects(_read_json(obj_path), str(obj_path)) if obj_path.exists() else []
    names = {"color": str(color_path), "depth": str(depth_path), "camera": str(cam_path),
             "instances": str(inst_path), "scene": str(root)}
    return build_frame(bgr, depth_raw, camera, names, instances, objects, name=root.name)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename: readers never see half a file."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, unlike mkstemp's 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _encode_png(img: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(f"{path}: could not encode PNG")
    return buf.tobytes()


def write_scene(path: str | Path, frame: RGBDFrame, depth_scale: float = 1000.0) -> Path:
    """Write `frame` as a scene folder (CONTRACTS section 2); each file written atomically."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if frame.color.shape[:2] != frame.depth_m.shape:
        raise InputError(f"{root}: colour {frame.color.shape[:2]} and depth {frame.depth_m.shape} sizes differ")
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    depth_raw = np.clip(np.round(depth * depth_scale), 0, 65535).astype(np.uint16)
    atomic_write_bytes(root / "color.png", _encode_png(np.ascontiguousarray(frame.color[:, :, ::-1]), root / "color.png"))
    atomic_write_bytes(root / "depth.png", _encode_png(depth_raw, root / "depth.png"))
    cam = dict(frame.intrinsics.to_dict(), depth_scale=float(depth_scale),
               T_world_camera=np.asarray(frame.T_world_camera).tolist())
    atomic_write_bytes(root / "camera.json", json.dumps(cam, indent=1).encode())
    if frame.instances is not None:
        atomic_write_bytes(root / "instances.png",
                            _encode_png(np.asarray(frame.instances, dtype=np.uint16), root / "instances.png"))
    if frame.objects:
        atomic_write_bytes(root / "objects.json", json.dumps([o.to_dict() for o in frame.objects], indent=1).encode())
    return root


def list_scenes(dataset: str | Path) -> list[Path]:
    """Scene folders (those holding camera.json) in a dataset folder, sorted by name."""
    root = Path(dataset)
    if not root.is_dir():
        raise InputError(f"{root}: dataset folder not found")
    if (root / "camera.json").exists():
        return [root]
    scenes = sorted(p for p in root.iterdir() if (p / "camera.json").exists())
    if not scenes:
        raise InputError(f"{root}: no scene folders (with camera.json) inside")
    return scenes


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read a .pcd or .ply cloud: points (N,3) float64 metres, colours (N,3) in [0,1] or None,
    normals (N,3) or None. Points with NaN/inf coordinates are dropped (with their colours and
    normals); a cloud with no finite point is an error."""
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    if not p.exists():
        raise InputError(f"{p}: point cloud file not found")
    pcd = o3d.io.read_point_cloud(str(p), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(pcd.points, dtype=np.float64)
    if points.shape[0] == 0:
        raise InputError(f"{p}: no points could be read")
    colors = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() else None
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    keep = np.all(np.isfinite(points), axis=1)
    if normals is not None:
        # A point with a NaN normal keeps its position, but then nobody has normals: re-estimate.
        if not np.all(np.isfinite(normals[keep])):
            normals = None
    if not np.any(keep):
        raise InputError(f"{p}: every point is NaN or infinite")
    points = points[keep]
    colors = colors[keep] if colors is not None else None
    normals = normals[keep] if normals is not None else None
    return points, colors, normals


def write_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                normals: np.ndarray | None = None) -> Path:
    """Write points (N,3) metres, optional colours (N,3) in [0,1] and normals (N,3) as .pcd/.ply."""
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    p.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_point_cloud(str(p), pcd):
        raise InputError(f"{p}: could not write point cloud")
    return p
