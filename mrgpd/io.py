"""Recorded RGB-D scenes (docs/FORMATS.md, "Recorded scene") and .pcd/.ply point clouds.

Every reader validates what it reads and raises `InputError` with the file
and field at fault: a missing file, an 8-bit or all-zero depth PNG,
mismatched colour/depth sizes, intrinsics that do not fit the image, a
non-rigid `T_world_camera`, NaNs.
"""
from __future__ import annotations

import errno
import itertools
import json
import os
import stat
import struct
import sys
import uuid
from io import BytesIO
from pathlib import Path

import cv2
import numpy as np

from .config import RuntimeConfig
from .errors import InputError
from .geometry import CameraIntrinsics, finite_number, rigid_transform
from .types import InstanceMasks, ObjectInfo, RGBDFrame

CLOUD_SUFFIXES = (".pcd", ".ply")


def is_cloud_path(path: str | Path) -> bool:
    return Path(path).suffix.lower() in CLOUD_SUFFIXES


# Size limits of the files we read (a camera.json that is /dev/zero, a 10 GB "PNG"): a file over
# its limit is refused before it is read, and reads stop at the limit whatever stat() said.
MAX_JSON_BYTES = 64 * 1024 * 1024
MAX_CLOUD_BYTES = 2 * 1024 ** 3
MAX_MESH_BYTES = 256 * 1024 ** 2  # an object's or the hand's mesh, read by name by trimesh or PyBullet
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _default_max_pixels() -> int:
    return RuntimeConfig.max_image_pixels


def _not_readable(path, what: str, e: OSError) -> InputError:
    """The one-line InputError of an OSError met opening or reading `path`."""
    if isinstance(e, FileNotFoundError):
        return InputError(f"{path}: file not found" + ("" if what == "file" else f" ({what})"))
    if e.errno == errno.ELOOP:
        return InputError(f"{path}: symbolic link loop (the link points back at itself)")
    if e.errno == errno.ENAMETOOLONG:
        return InputError(f"{path}: file name too long")
    if e.errno == errno.ENXIO:  # open() of a socket, or of a FIFO's write end
        return InputError(f"{path}: not a regular file (a socket or pipe), expected a {what}")
    return InputError(f"{path}: cannot read {what} ({e.strerror})")


def _check_mode(st: os.stat_result, path, what: str) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{path}: is a folder, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: not a regular file (a device or pipe), expected a {what}")


def check_file(path: Path, what: str = "file", limit: int | None = None) -> os.stat_result:
    """stat() a file we are about to read, or hand to a library that reads it by name (PyBullet,
    trimesh): missing, a symlink loop, a folder, a device (e.g. /dev/zero) or FIFO, or (with
    `limit`) over `limit` bytes are one-line InputErrors naming the path."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    _check_mode(st, path, what)
    if limit is not None and st.st_size > limit:
        raise InputError(f"{path}: {what} is {st.st_size} bytes, over the {limit}-byte limit")
    return st


def confined_path(path: str | Path, roots, what: str = "file") -> Path:
    """`path` with every symbolic link resolved, refused (one-line InputError) unless it lies
    inside one of the folders `roots` (each resolved too): a link out of them counts as outside."""
    path = Path(path)
    real = Path(os.path.realpath(path))
    for root in [roots] if isinstance(roots, (str, Path)) else roots:
        if real.is_relative_to(os.path.realpath(root)):
            return real
    names = " or ".join(str(r) for r in ([roots] if isinstance(roots, (str, Path)) else roots))
    raise InputError(f"{path}: {what} lies outside {names}")


def read_bytes_limited(path: str | Path, limit: int, what: str = "file", within=None) -> bytes:
    """The bytes of a regular file of at most `limit` bytes: the one place files are opened for
    reading. Refused with a one-line InputError naming the path: missing, a folder, a FIFO,
    device or socket, over `limit` bytes, or (with `within`, a folder or a list of folders) a
    path outside `within`, symbolic links resolved."""
    path = Path(path)
    target = confined_path(path, within, what) if within is not None else path
    check_file(target, what)  # a device is refused before open(), which can act on one (a tape rewinds)
    # O_NONBLOCK: a FIFO swapped in after the stat() opens at once instead of waiting for a writer.
    # O_NOFOLLOW on a confined path, already resolved: a link swapped in since cannot lead out.
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | (os.O_NOFOLLOW if within is not None else 0)
    try:
        fd = os.open(target, flags)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    try:
        st = os.fstat(fd)  # what was opened, not what the path named a moment ago
        _check_mode(st, path, what)
        if st.st_size > limit:
            raise InputError(f"{path}: {what} is {st.st_size} bytes, over the {limit}-byte limit")
        chunks, size = [], 0
        while size <= limit:  # read at most limit + 1 bytes, whatever fstat() said
            chunk = os.read(fd, min(limit + 1 - size, 1 << 24))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as e:
        raise _not_readable(path, what, e) from None
    finally:
        os.close(fd)
    if size > limit:  # grew while we read it
        raise InputError(f"{path}: {what} is over the {limit}-byte limit")
    return b"".join(chunks)


def png_header(data: bytes, source: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, without decoding it."""
    if len(data) < 26 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise InputError(f"{source}: not a PNG image")
    width, height = struct.unpack(">II", data[16:24])
    return width, height, data[24], data[25]


def check_image_budget(data: bytes, source: str, max_pixels: int | None = None) -> tuple[int, int]:
    """Refuse a PNG whose header says more than `max_pixels` (runtime.max_image_pixels) pixels,
    before it is decoded: a small zero-filled PNG can inflate to gigabytes. Returns (width, height)."""
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    width, height, _, _ = png_header(data, source)
    if width == 0 or height == 0:
        raise InputError(f"{source}: PNG header says {width}x{height} pixels")
    if width * height > max_pixels:
        raise InputError(f"{source}: {width}x{height} = {width * height} pixels is over the limit of {max_pixels} "
                         "(runtime.max_image_pixels)")
    return width, height


def _read_image(path: Path, flags: int, max_pixels: int | None = None) -> np.ndarray:
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    # A PNG is at most a little larger than its raw pixels (8 bytes each at most here).
    data = read_bytes_limited(path, 8 * max_pixels + (1 << 20), "PNG image")
    check_image_budget(data, str(path), max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError(f"{path}: not a readable PNG image")
    return img


def read_json(path: Path, limit: int = MAX_JSON_BYTES):
    """A JSON file's content, read size-bounded; InputError naming the file when it is not JSON."""
    data = read_bytes_limited(path, limit, "JSON file")
    try:
        return json.loads(data)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not valid JSON (not UTF-8 text)") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply") from None
    except ValueError:  # Python's limit on int('123...'), which guards against quadratic parsing
        raise InputError(f"{path}: not valid JSON (an integer of more than {sys.get_int_max_str_digits()} "
                         "digits)") from None


def _matrix(value, where: str) -> np.ndarray:
    return rigid_transform(value, where)


def finite_points(value, where: str, max_points: int | None = None) -> np.ndarray:
    """Points (N,3) as float64 with the NaN/inf rows dropped, from an array or nested lists of
    numbers (bools and strings refused); a one-line InputError naming `where` for a wrong shape,
    more than `max_points` rows, or no finite point. The one check CLI, API and service share."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise InputError(f"{where}: expected numbers [[x,y,z], ...], got an array of {value.dtype}")
    elif not isinstance(value, (list, tuple)):
        raise InputError(f"{where}: expected a list of [x,y,z] points")
    if max_points is not None and len(value) > max_points:
        raise InputError(f"{where}: {len(value)} points, over the limit of {max_points}")
    if not isinstance(value, np.ndarray) and all(isinstance(row, (list, tuple)) for row in value):
        # numpy would read "1" as 1.0 and true as 1.0: only numbers are points.
        other = {t for t in set(map(type, itertools.chain.from_iterable(value)))
                 if t is bool or not issubclass(t, (int, float, np.integer, np.floating))}
        if other:
            names = sorted({str: "strings", bool: "true/false", type(None): "null", list: "arrays",
                            tuple: "arrays", dict: "objects"}.get(t, t.__name__) for t in other)
            raise InputError(f"{where}: expected numbers [[x,y,z], ...], got {', '.join(names)}")
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: expected numbers [[x,y,z], ...]") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{where}: expected shape (N,3) with N >= 1, got {points.shape}")
    keep = np.all(np.isfinite(points), axis=1)
    if not np.any(keep):
        raise InputError(f"{where}: every point is NaN or infinite")
    return points if keep.all() else points[keep]


def check_cloud_scale(points_camera: np.ndarray, where: str) -> None:
    """A camera-frame cloud (N,3) must be in metres: a tabletop camera sees things within 10 m
    (the depth images' plausibility check, for clouds). A cloud in millimetres would otherwise
    give no objects, silently. A coordinate beyond MAX_RANGE_M is corrupt data, not a measurement."""
    far = np.abs(points_camera).max(axis=1)
    if len(far) and far.max() > MAX_RANGE_M:
        i = int(np.argmax(far))
        raise InputError(f"{where}: point {i} at {far[i]:.3g} m from the camera is beyond any depth camera's range "
                         f"({MAX_RANGE_M:g} m); is the cloud corrupt, or not in metres?")
    median = float(np.median(np.linalg.norm(points_camera, axis=1)))
    extent = float(np.linalg.norm(points_camera.max(axis=0) - points_camera.min(axis=0)))
    if median > 10.0:
        raise InputError(f"{where}: median distance from the camera {median:.4g} is implausible in metres; "
                         "is the cloud in millimetres? (points must be in metres, camera frame)")
    if extent < 1e-3 and len(points_camera) > 1:
        raise InputError(f"{where}: the cloud spans {extent:.3g} m; is it in metres? (points must be in "
                         "metres, camera frame)")


# Focal lengths (px) within these multiples of the image's larger side: 0.05 is a 170-degree view,
# 100 a 0.6-degree one; outside, the file's numbers are in another unit or corrupt.
FOCAL_RANGE = (0.05, 100.0)


def check_intrinsics_sense(intr: CameraIntrinsics, source: str) -> None:
    """A one-line InputError naming `source` for focal lengths no camera has (1e300, 1e-300 px)."""
    size = max(intr.width, intr.height)
    for key in ("fx", "fy"):
        f = getattr(intr, key)
        if not FOCAL_RANGE[0] * size <= f <= FOCAL_RANGE[1] * size:
            raise InputError(f"{source}: field '{key}' {f:g} px is implausible for a {intr.width}x{intr.height} "
                             f"image (expected {FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} times {size} px)")


def parse_camera(d: dict, source: str) -> tuple[CameraIntrinsics, float, np.ndarray | None]:
    """camera.json content to (intrinsics, depth_scale, T_world_camera); errors name `source` and the field.
    T_world_camera is None where camera.json has none (the world is then made from the support plane)."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object")
    intr = CameraIntrinsics.from_dict(d, source)
    check_intrinsics_sense(intr, source)
    if "depth_scale" not in d:
        raise InputError(f"{source}: missing field 'depth_scale'")
    depth_scale = finite_number(d["depth_scale"], f"{source}: field 'depth_scale'", positive=True)
    if "T_world_camera" not in d:
        return intr, depth_scale, None
    T = _matrix(d["T_world_camera"], f"{source}: field 'T_world_camera'")
    return intr, depth_scale, T


def parse_table_height(d: dict, source: str, has_extrinsics: bool) -> float | None:
    """camera.json's optional `table_height` (world z of the table top, m), or None. It needs
    T_world_camera: the world it is a height in."""
    if d.get("table_height") is None:
        return None
    if not has_extrinsics:
        raise InputError(f"{source}: field 'table_height' needs 'T_world_camera' (the world frame it is a height in)")
    height = finite_number(d["table_height"], f"{source}: field 'table_height'")
    if abs(height) > 10.0:
        raise InputError(f"{source}: field 'table_height' {height:g} m is no tabletop's height (|z| <= 10 m)")
    return height


# m: no depth camera measures farther; a depth beyond is no reading (a sensor's "no return" code, or
# corrupt data), and a cloud point beyond an error. Bounded values keep squares finite in float32.
MAX_RANGE_M = 1000.0


def decode_depth(depth_raw: np.ndarray, depth_scale: float, source: str) -> np.ndarray:
    """A 16-bit depth image (depth_scale units per metre), or a float one in metres, to metres
    (float32), validating its unit and content. Float NaN, inf and negative values, and values
    beyond MAX_RANGE_M, are no reading (0)."""
    if depth_raw.dtype in (np.float32, np.float64):
        return decode_float_depth(depth_raw, source)
    if depth_raw.dtype != np.uint16:
        raise InputError(f"{source}: depth must be a 16-bit PNG (depth_scale units per metre), got {depth_raw.dtype}")
    if depth_raw.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth_raw.shape}")
    if not np.any(depth_raw):
        raise InputError(f"{source}: depth image is all zeros (no readings)")
    depth_m = depth_raw.astype(np.float32) / np.float32(depth_scale)
    depth_m[~(depth_m <= MAX_RANGE_M)] = 0.0  # as decode_float_depth: beyond any camera's range is no reading
    valid = depth_m[depth_m > 0]
    median = float(np.median(valid))
    # A tabletop camera sees things between a few cm and a few metres; outside that
    # the depth_scale is almost certainly wrong (e.g. metres stored with scale 1000).
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} m with depth_scale {depth_scale:g} is implausible; "
                         "is depth_scale (units per metre) right?")
    return depth_m


def decode_float_depth(depth: np.ndarray, source: str) -> np.ndarray:
    """A float depth image (H,W) or (H,W,1) in metres to float32 metres, 0 = no reading (NaN, inf,
    values <= 0 or beyond MAX_RANGE_M)."""
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth.shape}")
    with np.errstate(over="ignore"):  # float64 past float32's range turns inf: no reading, as below
        depth_m = np.asarray(depth, dtype=np.float32)
    depth_m = np.where((depth_m > 0) & (depth_m <= MAX_RANGE_M), depth_m, np.float32(0.0)).astype(np.float32)
    if not np.any(depth_m):
        raise InputError(f"{source}: depth image has no valid readings")
    median = float(np.median(depth_m[depth_m > 0]))
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} is implausible for metres; float depth must be in metres")
    return depth_m


DEPTH_NAMES = ("depth.png", "depth.npy", "depth.exr")


def read_depth_file(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """The raw depth array of a depth file: .png (16-bit, depth_scale units), .npy (float metres,
    or uint16 in depth_scale units; never pickles) or .exr (float metres, through OpenCV's
    OpenEXR codec). Decode it with `decode_depth`. At most `max_pixels` pixels (default
    runtime.max_image_pixels): a .png by its header, a .npy or .exr by its size on disk, both
    before decoding."""
    p = Path(path)
    suffix = p.suffix.lower()
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    if suffix in (".npy", ".exr"):
        st = check_file(p, "depth file")
        if st.st_size > 8 * max_pixels + (1 << 16):
            raise InputError(f"{p}: {st.st_size} bytes is more than a depth image of {max_pixels} pixels "
                             "(runtime.max_image_pixels)")
        data = read_bytes_limited(p, 8 * max_pixels + (1 << 16), "depth file")
    if suffix == ".npy":
        try:
            a = np.load(BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{p}: not a readable .npy array ({e})") from None
        if not isinstance(a, np.ndarray) or a.dtype not in (np.float32, np.float64, np.uint16):
            raise InputError(f"{p}: expected a float32/float64 (metres) or uint16 depth array, got "
                             f"{getattr(a, 'dtype', type(a))}")
        return a
    if suffix == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
        except cv2.error:
            img = None
        if img is None:
            raise InputError(f"{p}: this OpenCV cannot read the .exr (OpenEXR codec off or the file unreadable); "
                             "give depth as a 16-bit .png or a float .npy in metres")
        if img.ndim == 3:
            img = img[:, :, -1] if img.shape[2] != 3 else img[:, :, 0]  # a depth channel, written grey
        return img
    if suffix == ".png":
        return _read_image(p, cv2.IMREAD_UNCHANGED, max_pixels)
    raise InputError(f"{p}: depth must be .png (16-bit), .npy or .exr (float metres)")


def parse_intrinsics(d, source: str, depth_scale: float | None = None) -> dict:
    """An intrinsics file's content as camera.json content (width, height, fx, fy, cx, cy,
    depth_scale, T_world_camera where given). Accepted: our camera.json; Open3D's
    PinholeCameraIntrinsic JSON ({"width", "height", "intrinsic_matrix": 9 numbers,
    column-major}); the RealSense style {"fx", "fy", "ppx", "ppy", "width", "height"} (its
    optional "depth_scale" is metres per unit, as librealsense reports it). `depth_scale`
    (units per metre) overrides the file's; without either, 1000 (millimetres)."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object")
    if "intrinsic_matrix" in d:
        m = d["intrinsic_matrix"]
        # 9 numbers, flat as Open3D writes them or 3 rows of 3; numpy would take "540" or true for one
        flat = [v for row in m for v in (row if isinstance(row, (list, tuple)) else [row])] \
            if isinstance(m, (list, tuple)) else None
        if flat is None or len(flat) != 9 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in flat):
            raise InputError(f"{source}: field 'intrinsic_matrix' must hold 9 finite numbers (3x3, column-major)")
        K = np.asarray(flat, dtype=np.float64).reshape(3, 3).T  # Open3D writes it column-major
        check_camera_matrix(K, f"{source}: field 'intrinsic_matrix'")
        out = {"width": d.get("width"), "height": d.get("height"), "fx": K[0, 0], "fy": K[1, 1],
               "cx": K[0, 2], "cy": K[1, 2]}
    elif "ppx" in d or "ppy" in d:
        out = {"width": d.get("width"), "height": d.get("height"), "fx": d.get("fx"), "fy": d.get("fy"),
               "cx": d.get("ppx"), "cy": d.get("ppy")}
        if "depth_scale" in d:
            mpu = finite_number(d["depth_scale"], f"{source}: field 'depth_scale'", positive=True)
            out["depth_scale"] = 1.0 / mpu
    elif "fx" in d and "cx" in d:
        out = dict(d)
    else:
        raise InputError(f"{source}: not a camera.json, an Open3D PinholeCameraIntrinsic JSON (intrinsic_matrix) "
                         "or a RealSense-style intrinsics JSON (fx, fy, ppx, ppy)")
    for key in ("width", "height"):
        if out.get(key) is None:
            raise InputError(f"{source}: missing field '{key}'")
    if depth_scale is not None:
        out["depth_scale"] = float(depth_scale)
    out.setdefault("depth_scale", 1000.0)
    parse_camera(out, source)  # every field checked now, whichever style the file was in
    return out


# The largest skew |K[0,1]| / fx taken as none: CameraIntrinsics has no skew, and this much moves a
# point at the edge of a 1000-px-high image by under half a pixel.
MAX_SKEW = 1e-3


def check_camera_matrix(K: np.ndarray, where: str) -> None:
    """A pinhole camera matrix: zeros below the diagonal, K[2,2] = 1 and a negligible skew (one
    line naming `where` otherwise; a row-major matrix read column-major fails here)."""
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or abs(K[2, 2] - 1.0) > 1e-9:
        raise InputError(f"{where}: not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (column-major); "
                         f"rows {K[1].tolist()} and {K[2].tolist()}")
    if abs(K[0, 1]) > MAX_SKEW * abs(K[0, 0]):
        raise InputError(f"{where}: skew {K[0, 1]:g} is more than {MAX_SKEW:g} of fx {K[0, 0]:g}; "
                         "skewed cameras are not supported")


def read_rgbd_files(color: str | Path, depth: str | Path, intrinsics: str | Path,
                    depth_scale: float | None = None, max_pixels: int | None = None) -> RGBDFrame:
    """An `RGBDFrame` from a colour image, a depth file (`read_depth_file`) and an intrinsics
    file (`parse_intrinsics`), without a scene folder. `depth_scale`: units per metre of a
    16-bit depth, overriding the intrinsics file's."""
    color, depth, intrinsics = Path(color), Path(depth), Path(intrinsics)
    camera = parse_intrinsics(read_json(intrinsics), str(intrinsics), depth_scale)
    bgr = _read_image(color, cv2.IMREAD_UNCHANGED, max_pixels)
    depth_raw = read_depth_file(depth, max_pixels)
    names = {"color": str(color), "depth": str(depth), "camera": str(intrinsics), "instances": "", "scene": str(color)}
    return build_frame(bgr, depth_raw, camera, names, name=color.stem)


def read_exclude_mask(path: str | Path, shape: tuple[int, int], max_pixels: int | None = None) -> np.ndarray:
    """(H,W) bool of an exclusion-mask PNG (any bit depth; non-zero pixels excluded), checked against `shape`."""
    p = Path(path)
    img = _read_image(p, cv2.IMREAD_UNCHANGED, max_pixels)
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.shape != tuple(shape):
        raise InputError(f"{p}: exclusion mask is {img.shape[1]}x{img.shape[0]} but the depth is {shape[1]}x{shape[0]}")
    return img > 0


def scene_depth_path(root: Path) -> Path:
    """The depth file of a scene folder: the first of DEPTH_NAMES there (depth.png if none is)."""
    for name in DEPTH_NAMES:
        if (root / name).exists():
            return root / name
    return root / DEPTH_NAMES[0]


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
        scale = finite_number(o["scale"], f"{where}: field 'scale'", positive=True)
        T = _matrix(o["T_world_object"], f"{where}: field 'T_world_object'")
        source = o.get("source_class")
        if source is not None and not isinstance(source, str):
            raise InputError(f"{where}: field 'source_class' must be a string, got {source!r}")
        objects.append(ObjectInfo(iid, str(o["class"]), str(o["mesh"]), scale, T, source))
    ids = [o.instance_id for o in objects]
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: duplicate instance_id values")
    return objects


# Where objects.json's meshes may lie: relative entries name files in the repository's meshes/
# (as mrgpd.sim.objects.MESHES_DIR; not imported, it loads PyBullet); absolute ones what
# `mrgpd record` writes, pybullet_data's random_urdfs, or files in the dataset's own folder.
MESHES_DIR = Path(__file__).resolve().parent.parent / "meshes"


def mesh_roots(dataset: Path, object_sets=()) -> list[Path]:
    """The folders an objects.json of a scene in `dataset` may name meshes in: the dataset's,
    meshes/, pybullet_data's and, for scenes recorded with other object sets, the folders of the
    sets the user's config names (`object_set_folders`)."""
    import pybullet_data  # lazy: for its path only, and only where a scene names meshes

    return [Path(dataset), MESHES_DIR, Path(pybullet_data.getDataPath()), *object_sets]


def object_set_folders(object_set) -> list[Path]:
    """The folders of the objects.yaml files that config `sim.object_set` names (a path, or a list
    of paths and {file: ...} mappings; relative ones from the repository root, as
    mrgpd.sim.objects reads them): the meshes of scenes recorded with them lie there. Entries
    that are neither are left to mrgpd.sim.objects' own message."""
    entries = object_set if isinstance(object_set, (list, tuple)) else [object_set]
    files = [e.get("file") if isinstance(e, dict) else e for e in entries]
    return [(p if p.is_absolute() else MESHES_DIR.parent / p).parent
            for p in (Path(f) for f in files if isinstance(f, str) and f)]


def check_mesh_paths(objects: list[ObjectInfo], dataset: Path, source: str, object_sets=()) -> None:
    """Refuse (one-line InputError naming `source` and the object) a `mesh` that resolves,
    symbolic links followed, outside `mesh_roots(dataset, object_sets)`, or names something
    other than a regular file: evaluation reads it later. A missing mesh is left to what needs it."""
    if not objects:
        return
    roots = mesh_roots(dataset, object_sets)
    for i, o in enumerate(objects):
        ref = Path(o.mesh)
        path = ref if ref.is_absolute() else MESHES_DIR / ref
        where = f"{source}: objects[{i}]: field 'mesh' {o.mesh!r}"
        try:
            real = Path(os.path.realpath(path))
        except OSError:
            raise InputError(f"{where}: not a usable path") from None
        if not any(real.is_relative_to(os.path.realpath(r)) for r in roots):
            raise InputError(f"{where}: lies outside the dataset folder {dataset}, meshes/, pybullet_data "
                             "and the folders of the configured sim.object_set "
                             "(refused: a scene names meshes only there)")
        if os.path.lexists(real):  # a missing mesh is left to what needs it
            check_file(real, f"mesh ({where})", MAX_MESH_BYTES)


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
    table_height = parse_table_height(camera, names["camera"], T_world_camera is not None)
    color = _decode_color(bgr, names["color"])
    depth_m = decode_depth(depth_raw, depth_scale, names["depth"])
    world_from_support = T_world_camera is None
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
    if world_from_support:
        # Made from the support plane by the pipeline (support_plane.frame_in_world): fitting a
        # plane is perception's work, not a reader's.
        T_world_camera = None
    return RGBDFrame(color, depth_m, intr, T_world_camera, instances, objects or [], name=name,
                     world_from_support=world_from_support, table_height=table_height)


def decode_png(data: bytes, source: str, max_pixels: int | None = None) -> np.ndarray:
    """PNG bytes to an array with its bit depth kept; the pixel budget is checked first."""
    check_image_budget(data, source, max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{source}: not a readable PNG image")
    return img


def read_scene(path: str | Path, max_pixels: int | None = None, object_sets=()) -> RGBDFrame:
    """Read a recorded scene folder (docs/FORMATS.md) into an `RGBDFrame`.

    Each image may hold at most `max_pixels` pixels (default runtime.max_image_pixels), checked
    from its PNG header before it is decoded. `object_sets`: further folders objects.json may
    name meshes in (`object_set_folders(cfg.sim.object_set)`)."""
    root = Path(path)
    if not root.exists():
        raise InputError(f"{root}: scene folder not found")
    if not root.is_dir():
        raise InputError(f"{root}: expected a scene folder (color.png, depth.png, camera.json)")
    cam_path, color_path, depth_path = root / "camera.json", root / "color.png", scene_depth_path(root)
    inst_path, obj_path = root / "instances.png", root / "objects.json"
    camera = read_json(cam_path)
    bgr = _read_image(color_path, cv2.IMREAD_UNCHANGED, max_pixels)
    depth_raw = read_depth_file(depth_path, max_pixels)
    instances = _read_image(inst_path, cv2.IMREAD_UNCHANGED, max_pixels) if inst_path.exists() else None
    objects = parse_objects(read_json(obj_path), str(obj_path)) if obj_path.exists() else []
    check_mesh_paths(objects, root.parent, str(obj_path), object_sets)
    names = {"color": str(color_path), "depth": str(depth_path), "camera": str(cam_path),
             "instances": str(inst_path), "scene": str(root)}
    return build_frame(bgr, depth_raw, camera, names, instances, objects, name=root.name)


def check_replaceable(path: str | Path, what: str = "output", label: str | None = None) -> os.stat_result | None:
    """lstat() an output about to be written: None when nothing is there, its stat when it is a
    regular file; a one-line InputError when it is a symbolic link (writing would replace the
    link, and through it the user meant the target), a folder, a device, FIFO or socket (as root,
    `--json /dev/stdout` would replace the device node), or the name is too long. `label` starts
    the errors of those kinds (default: the path; a CLI check gives its flag too)."""
    path = Path(path)
    name = label or str(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            raise InputError(f"{path}: {what} name too long (at most 255 bytes a name)") from None
        if e.errno == errno.ENOTDIR:
            raise InputError(f"{path}: cannot write the {what}: a parent of it is a file, not a folder") from None
        raise InputError(f"{path}: cannot write the {what} ({e.strerror})") from None
    if stat.S_ISLNK(st.st_mode):
        raise InputError(f"{name}: is a symbolic link; refusing to replace it (give the path it points to)")
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{name}: is a folder; give a file path")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{name}: exists and is not a regular file (a device, FIFO or socket); refusing to "
                         "replace it")
    return st


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename: readers never see half a
    file, and a crash leaves the old one. Only a regular file (or nothing) is replaced: a
    symbolic link, device or FIFO there is a one-line InputError (`check_replaceable`)."""
    path = Path(path)
    check_replaceable(path)
    # The temporary name is bounded: a long output name must not make it over the 255-byte limit.
    tmp = path.parent / f".{path.name[:64]}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        # O_EXCL|O_NOFOLLOW: never through a link or onto a file someone else put there; the
        # umask applies, unlike mkstemp's 0600.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())  # the data is on disk before the rename makes it the file
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> Path:
    """`atomic_write_bytes` of UTF-8 text, making missing parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, text.encode())
    return path


def npz_bytes(compressed: bool = False, **arrays) -> bytes:
    """The bytes of an .npz of plain arrays (no pickles), for `atomic_write_bytes`."""
    buf = BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def append_text(path: str | Path, text: str) -> None:
    """Append `text` to a log file, made when missing: never through a symbolic link
    (O_NOFOLLOW) and only onto a regular file, so a link or FIFO put at a log's place is a
    one-line InputError, not a write into whatever it names."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC,
                     0o666)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"{path}: is a symbolic link; refusing to write the log through it") from None
        raise InputError(f"{path}: cannot write the log ({e.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputError(f"{path}: not a regular file (a device or pipe); refusing to write the log into it")
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def _encode_png(img: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(f"{path}: could not encode PNG")
    return buf.tobytes()


def write_scene(path: str | Path, frame: RGBDFrame, depth_scale: float = 1000.0) -> Path:
    """Write `frame` as a scene folder (docs/FORMATS.md); each file written atomically."""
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
    if frame.table_height is not None:
        cam["table_height"] = float(frame.table_height)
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
    # Hidden folders are scenes still being written (record's .scene_NNNNN.partial).
    scenes = sorted(p for p in root.iterdir() if not p.name.startswith(".") and (p / "camera.json").exists())
    if not scenes:
        raise InputError(f"{root}: no scene folders (with camera.json) inside")
    return scenes


# Masks are (K,H,W) bool: K x H x W bytes is bounded, so that a noisy id image cannot exhaust memory
# (256 instances of a 640x480 image is 79 MB).
MAX_MASK_BYTES = 256 * 640 * 480


def parse_labels(data, source: str) -> dict[int, str]:
    """Class labels of instance ids: {"3": "mug", ...} or an objects.json-style list of
    {"instance_id": 3, "class": "mug", ...}; an InputError naming `source` otherwise."""
    items = []
    if isinstance(data, dict):
        items = list(data.items())
    elif isinstance(data, list):
        for i, o in enumerate(data):
            if not isinstance(o, dict) or "instance_id" not in o or "class" not in o:
                raise InputError(f"{source}: entry {i}: expected an object with 'instance_id' and 'class'")
            items.append((o["instance_id"], o["class"]))
    else:
        raise InputError(f"{source}: expected {{instance id: class}} or a list of {{instance_id, class}}")
    out: dict[int, str] = {}
    for key, label in items:
        try:
            iid = int(key) if not isinstance(key, (bool, float)) else None
        except (TypeError, ValueError):
            iid = None
        if iid is None or iid <= 0 or iid > 65535:
            raise InputError(f"{source}: instance id {key!r} is not an integer in 1..65535")
        if not isinstance(label, str) or not label:
            raise InputError(f"{source}: the class of instance {iid} must be a non-empty string, got {label!r}")
        out[iid] = label
    return out


def instance_masks_from_png(ids: np.ndarray, labels: dict[int, str] | None, shape: tuple[int, int],
                            source: str):
    """An 8- or 16-bit single-channel instance-id image (0 = background) of an image of `shape`
    (H,W) to `InstanceMasks` (scores 1; ids without a label are 'object')."""
    if ids.ndim != 2 or ids.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{source}: expected a single-channel 8- or 16-bit instance-id PNG, got "
                         f"{ids.dtype} {ids.shape}")
    if ids.shape != tuple(shape):
        raise InputError(f"{source}: size {ids.shape[1]}x{ids.shape[0]} differs from the "
                         f"{shape[1]}x{shape[0]} depth image")
    n = int(np.count_nonzero(np.bincount(ids.reshape(-1))[1:]))
    if n * ids.size > MAX_MASK_BYTES:
        raise InputError(f"{source}: {n} instance ids in a {ids.shape[1]}x{ids.shape[0]} image is more than "
                         f"{MAX_MASK_BYTES * 1e-6:.0f} MB of masks (256 instances at 640x480)")
    return InstanceMasks.from_id_image(ids.astype(np.uint16), labels)


def read_instance_masks(path: str | Path, labels_path: str | Path | None, shape: tuple[int, int]):
    """`detect --masks-in instances.png [--labels labels.json]`: another segmenter's masks."""
    p = Path(path)
    ids = _read_image(p, cv2.IMREAD_UNCHANGED)
    labels = parse_labels(read_json(Path(labels_path)), str(labels_path)) if labels_path else None
    return instance_masks_from_png(ids, labels, shape, str(p))


# Point clouds are read and written by our own code, not Open3D: importing open3d costs about
# 340 MiB of resident memory, which the grasp-stage memory budget (< 1 GiB with torch) cannot hold.
_PCD_DTYPES = {("F", 4): "<f4", ("F", 8): "<f8",
               ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
               ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
_PLY_DTYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
               "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
               "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
               "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_NORMAL_NAMES = (("normal_x", "normal_y", "normal_z"), ("nx", "ny", "nz"))
_COLOR_NAMES = (("r", "g", "b"), ("red", "green", "blue"))


def _split_header(data: bytes, last_key: bytes, p: Path, kind: str) -> tuple[list[list[str]], bytes]:
    """Header lines (as token lists, comments dropped) up to and including the one starting with
    `last_key`, and the bytes after it."""
    lines, pos = [], 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{p}: not a {kind} file (no '{last_key.decode()}' header line)")
        line = data[pos:end].strip()
        pos = end + 1
        if not line or line.startswith(b"#") or line.startswith(b"comment") or line.startswith(b"obj_info"):
            continue
        try:
            tokens = line.decode("ascii").split()
        except UnicodeDecodeError:
            raise InputError(f"{p}: not a {kind} file (binary data before the '{last_key.decode()}' line)") from None
        lines.append(tokens)
        if line.split()[0] == last_key:
            return lines, data[pos:]
        if len(lines) > 1000:
            raise InputError(f"{p}: not a {kind} file (no '{last_key.decode()}' header line)")


def _ascii_table(body: bytes, rows: int, cols: int, p: Path) -> np.ndarray:
    """(rows, cols) float64 from whitespace-separated numbers; 'nan'/'inf' allowed."""
    try:
        values = np.array(body.decode("ascii").split()[: rows * cols], dtype=np.float64)
    except (UnicodeDecodeError, ValueError):
        raise InputError(f"{p}: ASCII data holds something that is not a number") from None
    if values.size != rows * cols:
        raise InputError(f"{p}: ASCII data ends early: {values.size} values for {rows} points x {cols} columns")
    return values.reshape(rows, cols)


def _pick(columns: dict, names_sets) -> np.ndarray | None:
    for names in names_sets:
        if all(n in columns for n in names):
            return np.stack([columns[n] for n in names], axis=1)
    return None


def _colors_from_channels(rgb: np.ndarray | None, integer: bool) -> np.ndarray | None:
    """Separate colour channels to [0,1]: integers are 0..255; floats already in [0,1] unless larger."""
    if rgb is None:
        return None
    rgb = rgb.astype(np.float64)
    if integer or (rgb.size and np.nanmax(rgb) > 1.0):
        rgb = rgb / 255.0
    return rgb


def _read_pcd(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PCD v0.7 (and 0.6): FIELDS/SIZE/TYPE/COUNT/WIDTH/HEIGHT/POINTS/DATA, ascii or binary data.
    Reads x y z, normal_x normal_y normal_z, packed rgb/rgba or r g b; other fields are skipped."""
    lines, body = _split_header(data, b"DATA", p, "PCD")
    header = {t[0].upper(): t[1:] for t in lines}
    if len(header) != len(lines):  # a second FIELDS or POINTS line: which one holds is anyone's guess
        twice = sorted({t[0].upper() for t in lines if sum(u[0].upper() == t[0].upper() for u in lines) > 1})
        raise InputError(f"{p}: PCD header repeats the {', '.join(twice)} line")
    fields = header.get("FIELDS")
    if not fields:
        raise InputError(f"{p}: PCD header has no FIELDS line")
    if len(set(fields)) != len(fields):
        raise InputError(f"{p}: PCD FIELDS name a field twice ({' '.join(fields)})")
    nf = len(fields)
    try:
        sizes = [int(s) for s in header.get("SIZE", [])]
        types = [t.upper() for t in header.get("TYPE", [])]
        counts = [int(c) for c in header.get("COUNT", ["1"] * nf)]
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header["POINTS"][0]) if "POINTS" in header else width * height
    except (ValueError, IndexError):
        raise InputError(f"{p}: PCD header has a SIZE/COUNT/WIDTH/HEIGHT/POINTS value that is not an integer") from None
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise InputError(f"{p}: PCD header lists {nf} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE and "
                         f"{len(counts)} COUNT values")
    for name, size, typ in zip(fields, sizes, types):
        if (typ, size) not in _PCD_DTYPES:
            raise InputError(f"{p}: PCD field '{name}' has unsupported TYPE {typ} with SIZE {size}")
    if n < 0 or width < 0 or height < 0 or min(counts) < 1:
        raise InputError(f"{p}: PCD header has a negative POINTS, WIDTH or HEIGHT, or a COUNT below 1")
    if n > len(body):  # each point takes a byte at least: a count no file of this size holds
        raise InputError(f"{p}: PCD header says {n} points, more than its {len(body)} bytes of data can hold")
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "binary_compressed":
        raise InputError(f"{p}: PCD 'DATA binary_compressed' (LZF) is not supported; re-save it as "
                         "'DATA binary' (e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)")
    if mode not in ("ascii", "binary"):
        raise InputError(f"{p}: PCD DATA must be ascii or binary, got {mode!r}")
    if "x" not in fields or "y" not in fields or "z" not in fields:
        raise InputError(f"{p}: PCD FIELDS {' '.join(fields)} lack x, y and z")
    packed = next((f for f in ("rgb", "rgba") if f in fields), None)
    wanted = [f for f in ("x", "y", "z", "normal_x", "normal_y", "normal_z", "r", "g", "b") if f in fields]
    k = {f: fields.index(f) for f in wanted + ([packed] if packed else [])}
    columns: dict[str, np.ndarray] = {}
    if mode == "binary":
        # Each point is one record of sum(SIZE * COUNT) bytes; a field's bytes start after those before it.
        offsets = np.concatenate([[0], np.cumsum(np.multiply(sizes, counts))])
        rec = int(offsets[-1])
        if len(body) < n * rec:
            raise InputError(f"{p}: PCD binary data is truncated: {len(body)} bytes for {n} points of {rec} bytes")
        names = list(k)
        formats = [_PCD_DTYPES[(types[k[f]], sizes[k[f]])] for f in names]
        if packed:
            if sizes[k[packed]] != 4:
                raise InputError(f"{p}: PCD field '{packed}' must have SIZE 4 (packed 8-bit channels)")
            formats[names.index(packed)] = "<u4"  # the float's bits are the packed channels
        table = np.frombuffer(body, dtype=np.dtype({"names": names, "formats": formats,
                                                      "offsets": [int(offsets[k[f]]) for f in names],
                                                      "itemsize": rec}), count=n)
        for f in names:
            columns[f] = table[f]
    else:
        starts = np.concatenate([[0], np.cumsum(counts)])
        table = _ascii_table(body, n, int(starts[-1]), p)
        for f in k:
            columns[f] = table[:, starts[k[f]]]
        if packed:
            v = columns[packed]
            if types[k[packed]] == "F":  # the float's bit pattern, as PCL writes it
                columns[packed] = v.astype(np.float32).view(np.uint32)
            else:
                columns[packed] = (np.nan_to_num(v).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    normals = _pick(columns, _NORMAL_NAMES[:1])
    if packed:
        bits = columns[packed].astype(np.uint32)
        colors = np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=1) / 255.0
    else:
        colors = _colors_from_channels(_pick(columns, _COLOR_NAMES[:1]),
                                       all(types[k[c]] != "F" for c in "rgb" if c in k))
    return points, colors, (normals.astype(np.float64) if normals is not None else None)


def _read_ply(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PLY (ascii, binary little/big endian): the vertex element's x y z, nx ny nz (or
    normal_x ...), red green blue (or r g b). Faces and other elements are ignored."""
    if not data.startswith(b"ply"):
        raise InputError(f"{p}: not a PLY file (does not start with 'ply')")
    lines, body = _split_header(data, b"end_header", p, "PLY")
    fmt = next((t for t in lines if t[0] == "format"), None)
    if fmt is None or len(fmt) < 2 or fmt[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{p}: PLY header has no valid 'format' line")
    mode = fmt[1]
    elements: list[tuple[str, int, list]] = []  # (name, count, [(prop name, dtype or None for lists)])
    for t in lines:
        try:
            if t[0] == "element":
                count = int(t[2])
                if not 0 <= count <= len(body):  # each item takes a byte at least
                    raise InputError(f"{p}: PLY element '{t[1]}' has count {count}: negative, or more items "
                                     f"than its {len(body)} bytes of data can hold")
                if any(e[0] == t[1] for e in elements):
                    raise InputError(f"{p}: PLY header has two '{t[1]}' elements")
                elements.append((t[1], count, []))
            elif t[0] == "property":
                if not elements:
                    raise InputError(f"{p}: PLY 'property' line before any 'element'")
                if t[1] == "list":
                    prop = (t[4], None)
                elif t[1] in _PLY_DTYPES:
                    prop = (t[2], _PLY_DTYPES[t[1]])
                else:
                    raise InputError(f"{p}: PLY property '{t[2]}' has unknown type '{t[1]}'")
                if any(q[0] == prop[0] for q in elements[-1][2]):
                    raise InputError(f"{p}: PLY element '{elements[-1][0]}' has two '{prop[0]}' properties")
                elements[-1][2].append(prop)
        except InputError:  # an InputError is a ValueError: keep its own message
            raise
        except (IndexError, ValueError):
            raise InputError(f"{p}: malformed PLY header line {' '.join(t)!r}") from None
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{p}: PLY file has no 'vertex' element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    pnames = [q[0] for q in props]
    if any(dt is None for _, dt in props):
        raise InputError(f"{p}: PLY vertex element with a list property is not supported")
    if not all(c in pnames for c in "xyz"):
        raise InputError(f"{p}: PLY vertex element lacks x, y and z")
    if mode == "ascii":
        # One line per element item: skip the items of the elements before the vertices.
        skip = sum(e[1] for e in elements[:vi])
        rows = body.split(b"\n", skip + n)
        block = b"\n".join(rows[skip: skip + n])
        table = _ascii_table(block, n, len(props), p)
        columns = {name: table[:, j] for j, name in enumerate(pnames)}
    else:
        end = "<" if mode == "binary_little_endian" else ">"
        skip = 0
        for name, count, eprops in elements[:vi]:
            if any(dt is None for _, dt in eprops):
                raise InputError(f"{p}: PLY element '{name}' with a list property before the vertices is not supported")
            skip += count * sum(np.dtype(dt).itemsize for _, dt in eprops)
        dtype = np.dtype([(name, end + dt) for name, dt in props])
        if len(body) < skip + n * dtype.itemsize:
            raise InputError(f"{p}: PLY binary data is truncated")
        table = np.frombuffer(body, dtype=dtype, count=n, offset=skip)
        columns = {name: table[name] for name in pnames}
    dtypes = dict(props)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    normals = _pick(columns, _NORMAL_NAMES[::-1])
    rgb_names = next((c for c in _COLOR_NAMES[::-1] if all(n_ in columns for n_ in c)), None)
    colors = None
    if rgb_names is not None:
        colors = _colors_from_channels(_pick(columns, [rgb_names]),
                                       all(not dtypes[c].startswith("f") for c in rgb_names))
    return points, colors, (normals.astype(np.float64) if normals is not None else None)


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read a .pcd or .ply cloud: points (N,3) float64 metres, colours (N,3) in [0,1] or None,
    normals (N,3) or None. Points with NaN/inf coordinates are dropped (with their colours and
    normals); a cloud with no finite point is an error.

    PCD: v0.7/0.6 headers, DATA ascii or binary (not binary_compressed), fields x y z, optional
    normal_x normal_y normal_z, packed rgb/rgba or separate r g b; other fields are skipped.
    PLY: ascii or binary, the vertex element's x y z, nx ny nz, red green blue.
    """
    p = Path(path)
    if p.suffix.lower() not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    data = read_bytes_limited(p, MAX_CLOUD_BYTES, "point cloud file")
    points, colors, normals = (_read_pcd if p.suffix.lower() == ".pcd" else _read_ply)(p, data)
    if points.shape[0] == 0:
        raise InputError(f"{p}: no points could be read")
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


def _cloud_array(a, name: str, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, 3):
        raise InputError(f"{name}: expected shape ({n},3), got {a.shape}")
    return a


def write_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                normals: np.ndarray | None = None) -> Path:
    """Write points (N,3) metres, optional colours (N,3) in [0,1] and normals (N,3) as .pcd/.ply.

    PCD: binary, fields x y z [rgb] [normal_x normal_y normal_z] as float32 (rgb packed, PCL's
    convention), which PCL (and GPD) load as PointXYZ/PointXYZRGBNormal. PLY: binary little
    endian, double x y z [nx ny nz], uchar red green blue. Written atomically.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points: expected shape (N,3), got {points.shape}")
    n = len(points)
    rgb8 = None
    if colors is not None:
        rgb8 = np.clip(np.round(np.nan_to_num(_cloud_array(colors, "colors", n)) * 255.0), 0, 255).astype(np.uint8)
    if normals is not None:
        normals = _cloud_array(normals, "normals", n)
    if suffix == ".pcd":
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        fields += [("rgb", "<u4")] if rgb8 is not None else []
        fields += [("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")] if normals is not None else []
        rec = np.empty(n, dtype=np.dtype(fields))
        for j, c in enumerate("xyz"):
            rec[c] = points[:, j]
        if rgb8 is not None:
            rec["rgb"] = (rgb8[:, 0].astype(np.uint32) << 16) | (rgb8[:, 1].astype(np.uint32) << 8) | rgb8[:, 2]
        if normals is not None:
            for j, c in enumerate(("normal_x", "normal_y", "normal_z")):
                rec[c] = normals[:, j]
        k = len(fields)
        header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
                  f"FIELDS {' '.join(f for f, _ in fields)}\nSIZE {' '.join(['4'] * k)}\n"
                  f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\n"
                  f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    else:
        fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")] if normals is not None else []
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if rgb8 is not None else []
        rec = np.empty(n, dtype=np.dtype(fields))
        for j, c in enumerate("xyz"):
            rec[c] = points[:, j]
        if normals is not None:
            for j, c in enumerate(("nx", "ny", "nz")):
                rec[c] = normals[:, j]
        if rgb8 is not None:
            for j, c in enumerate(("red", "green", "blue")):
                rec[c] = rgb8[:, j]
        ply_type = {"<f8": "double", "u1": "uchar"}
        header = ("ply\nformat binary_little_endian 1.0\ncomment written by mrgpd\n"
                  f"element vertex {n}\n"
                  + "".join(f"property {ply_type[t]} {f}\n" for f, t in fields) + "end_header\n")
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(p, header.encode("ascii") + rec.tobytes())
    return p
