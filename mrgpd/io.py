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


def parse_camera(d: dict, source: str) -> tuple[CameraIntrinsics, float, np.ndarray | None]:
    """camera.json content to (intrinsics, depth_scale, T_world_camera); errors name `source` and the field.
    T_world_camera is None where camera.json has none (the world is then made from the support plane)."""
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
        return intr, depth_scale, None
    T = _matrix(d["T_world_camera"], f"{source}: field 'T_world_camera'")
    return intr, depth_scale, T


def decode_depth(depth_raw: np.ndarray, depth_scale: float, source: str) -> np.ndarray:
    """A 16-bit depth image (depth_scale units per metre), or a float one in metres, to metres
    (float32), validating its unit and content. Float NaN, inf and negative values are no reading (0)."""
    if depth_raw.dtype in (np.float32, np.float64):
        return decode_float_depth(depth_raw, source)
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


def decode_float_depth(depth: np.ndarray, source: str) -> np.ndarray:
    """A float depth image (H,W) or (H,W,1) in metres to float32 metres, 0 = no reading."""
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth.shape}")
    depth_m = np.asarray(depth, dtype=np.float32)
    depth_m = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, np.float32(0.0)).astype(np.float32)
    if not np.any(depth_m):
        raise InputError(f"{source}: depth image has no valid readings")
    median = float(np.median(depth_m[depth_m > 0]))
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} is implausible for metres; float depth must be in metres")
    return depth_m


DEPTH_NAMES = ("depth.png", "depth.npy", "depth.exr")


def read_depth_file(path: str | Path) -> np.ndarray:
    """The raw depth array of a depth file: .png (16-bit, depth_scale units), .npy (float metres,
    or uint16 in depth_scale units; never pickles) or .exr (float metres, through OpenCV's
    OpenEXR codec). Decode it with `decode_depth`."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: file not found")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            a = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise InputError(f"{p}: not a readable .npy array ({e})") from None
        if not isinstance(a, np.ndarray) or a.dtype not in (np.float32, np.float64, np.uint16):
            raise InputError(f"{p}: expected a float32/float64 (metres) or uint16 depth array, got "
                             f"{getattr(a, 'dtype', type(a))}")
        return a
    if suffix == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
        try:
            img = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
        except cv2.error:
            img = None
        if img is None:
            raise InputError(f"{p}: this OpenCV cannot read the .exr (OpenEXR codec off or the file unreadable); "
                             "give depth as a 16-bit .png or a float .npy in metres")
        if img.ndim == 3:
            img = img[:, :, -1] if img.shape[2] != 3 else img[:, :, 0]  # a depth channel, written grey
        return img
    if suffix == ".png":
        return _read_image(p, cv2.IMREAD_UNCHANGED)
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
        try:
            K = np.asarray(m, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"{source}: field 'intrinsic_matrix' is not 9 numbers") from None
        if K.shape != (9,):
            raise InputError(f"{source}: field 'intrinsic_matrix' must hold 9 numbers (3x3, column-major)")
        K = K.reshape(3, 3).T  # Open3D writes it column-major
        out = {"width": d.get("width"), "height": d.get("height"), "fx": K[0, 0], "fy": K[1, 1],
               "cx": K[0, 2], "cy": K[1, 2]}
    elif "ppx" in d or "ppy" in d:
        out = {"width": d.get("width"), "height": d.get("height"), "fx": d.get("fx"), "fy": d.get("fy"),
               "cx": d.get("ppx"), "cy": d.get("ppy")}
        if "depth_scale" in d:
            try:
                mpu = float(d["depth_scale"])
            except (TypeError, ValueError):
                raise InputError(f"{source}: field 'depth_scale' is not a number") from None
            if not np.isfinite(mpu) or mpu <= 0:
                raise InputError(f"{source}: field 'depth_scale' must be positive, got {d['depth_scale']!r}")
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
    return out


def read_rgbd_files(color: str | Path, depth: str | Path, intrinsics: str | Path,
                    depth_scale: float | None = None) -> RGBDFrame:
    """An `RGBDFrame` from a colour image, a depth file (`read_depth_file`) and an intrinsics
    file (`parse_intrinsics`), without a scene folder. `depth_scale`: units per metre of a
    16-bit depth, overriding the intrinsics file's."""
    color, depth, intrinsics = Path(color), Path(depth), Path(intrinsics)
    camera = parse_intrinsics(_read_json(intrinsics), str(intrinsics), depth_scale)
    bgr = _read_image(color, cv2.IMREAD_UNCHANGED)
    depth_raw = read_depth_file(depth)
    names = {"color": str(color), "depth": str(depth), "camera": str(intrinsics), "instances": "", "scene": str(color)}
    return build_frame(bgr, depth_raw, camera, names, name=color.stem)


def read_exclude_mask(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """(H,W) bool of an exclusion-mask PNG (any bit depth; non-zero pixels excluded), checked against `shape`."""
    p = Path(path)
    img = _read_image(p, cv2.IMREAD_UNCHANGED)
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
        from .support_plane import world_frame_from_support

        T_world_camera = world_frame_from_support(depth_m, intr, names["camera"])
    return RGBDFrame(color, depth_m, intr, T_world_camera, instances, objects or [], name=name,
                     world_from_support=world_from_support)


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
    cam_path, color_path, depth_path = root / "camera.json", root / "color.png", scene_depth_path(root)
    inst_path, obj_path = root / "instances.png", root / "objects.json"
    camera = _read_json(cam_path)
    bgr = _read_image(color_path, cv2.IMREAD_UNCHANGED)
    depth_raw = read_depth_file(depth_path)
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
    fields = header.get("FIELDS")
    if not fields:
        raise InputError(f"{p}: PCD header has no FIELDS line")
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
    if n < 0 or min(counts) < 1:
        raise InputError(f"{p}: PCD header has a negative POINTS or a COUNT below 1")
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
                elements.append((t[1], int(t[2]), []))
            elif t[0] == "property":
                if not elements:
                    raise InputError(f"{p}: PLY 'property' line before any 'element'")
                if t[1] == "list":
                    elements[-1][2].append((t[4], None))
                elif t[1] in _PLY_DTYPES:
                    elements[-1][2].append((t[2], _PLY_DTYPES[t[1]]))
                else:
                    raise InputError(f"{p}: PLY property '{t[2]}' has unknown type '{t[1]}'")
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
    if not p.exists():
        raise InputError(f"{p}: point cloud file not found")
    if not p.is_file():
        raise InputError(f"{p}: not a file")
    data = p.read_bytes()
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
